"""docs/protocol.md documents every message and every field the code sends."""

from __future__ import annotations

import re

import pytest

from miucb_agent import fault_rules, protocol
from miucb_world import progress
from miucb_world.kernel import wire

from .conftest import ROOT

DOC = (ROOT / "docs" / "protocol.md").read_text()
MODELS = [wire.StepRequest, wire.StepReply, wire.Clock, wire.Status, protocol.PlanMsg,
          protocol.ReadingMsg, protocol.ConfirmationMsg, protocol.StateMsg, protocol.BeliefMsg,
          fault_rules.FaultCommand, fault_rules.FaultAck, progress.Progress]


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.__name__)
def test_every_field_is_documented(model):
    section = re.search(rf"### `{model.__name__}`(.*?)(?=\n### |\n## |\Z)", DOC, re.S)
    assert section, f"no section for {model.__name__}"
    for field in model.model_fields:
        assert f"`{field}`" in section.group(1), f"{model.__name__}.{field} is undocumented"


def test_documented_schema_version_is_the_codes():
    assert f"schema version {wire.SCHEMA_VERSION}" in DOC
