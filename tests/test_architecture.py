"""The packages' import rules (docs/architecture.md, "Packages and their import rules"): the
import-linter contracts in pyproject.toml hold, and the message models load without zenoh."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from importlinter.cli import lint_imports

import miucb_world

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = ROOT / "pyproject.toml"


def _contract(contract_id: str) -> dict:
    contracts = tomllib.loads(PYPROJECT.read_text())["tool"]["importlinter"]["contracts"]
    return next(c for c in contracts if c["id"] == contract_id)


def test_the_contracts_see_this_tree():
    # grimp finds the packages through sys.path: make sure it is this tree it reads, not
    # another installed copy
    assert Path(miucb_world.__file__).resolve().is_relative_to(ROOT)


def test_the_import_contracts_hold():
    assert lint_imports(config_filename=str(PYPROJECT), no_cache=True, no_logo=True) == 0


def test_the_agent_contract_names_every_module_outside_the_kernel():
    """A module added to miucb_world is ground truth until it is put in the kernel: the agent
    contract must forbid it too (a forbidden contract cannot say "all but the kernel")."""
    outside = {f"miucb_world.{m.name}" for m in pkgutil.iter_modules(miucb_world.__path__)
               if m.name != "kernel"}
    assert outside <= set(_contract("agent")["forbidden_modules"])


def test_nothing_imports_the_command_line():
    """`deploy.cli` is the `miucb` entry point only: what other modules need of a command (the
    team file, the argument types) lives in its own module, so no import circle runs through
    the command line (grimp: import-linter's graph; no contract can say "all of deploy but")."""
    import grimp

    graph = grimp.build_graph("deploy", "miucb_agent", "miucb_world", cache_dir=None)
    assert graph.find_modules_that_directly_import("deploy.cli") == set()


def test_no_import_circles():
    """No two modules import each other, directly or through others (lazy imports in a
    function count: grimp reads them too)."""
    import grimp

    graph = grimp.build_graph("deploy", "miucb_agent", "miucb_world", cache_dir=None)
    circles = []
    for m in sorted(graph.modules):
        for other in graph.find_modules_that_directly_import(m):
            if graph.chain_exists(importer=m, imported=other):
                circles.append((m, other))
    assert circles == []


OWN_OR_STDLIB = ("self", "cls", "os", "sys", "argparse")  # os._exit, argparse's action class


def test_deploy_uses_no_private_name_of_the_agent_or_the_world():
    """The tools (benches included) use the planner and the world through their public names:
    no `from miucb_agent... import _name`, no `obj._name` outside `self`."""
    import ast

    found = []
    for path in sorted((ROOT / "deploy").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                    ("miucb_agent", "miucb_world")):
                found += [(path.name, a.name) for a in node.names if a.name.startswith("_")]
            owner = node.value.id if isinstance(node, ast.Attribute) and isinstance(
                node.value, ast.Name) else None
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") \
                    and not node.attr.startswith("__") and owner not in OWN_OR_STDLIB:
                found.append((path.name, node.attr))
    assert found == []


def test_each_deploy_package_says_what_it_holds():
    import deploy

    for m in pkgutil.iter_modules(deploy.__path__):
        if m.ispkg:
            doc = (ROOT / "deploy" / m.name / "__init__.py").read_text()
            assert doc.startswith('"""') and len(doc) > 120, m.name


_BLOCK_ZENOH = """
import sys

class NoZenoh:
    def find_spec(self, name, path=None, target=None):
        if name == "zenoh" or name.startswith("zenoh."):
            raise ImportError("zenoh is blocked in this test")
        return None

sys.meta_path.insert(0, NoZenoh())
import miucb_agent.protocol
import miucb_world.kernel.bus, miucb_world.kernel.checks, miucb_world.kernel.keys
import miucb_world.kernel.security, miucb_world.kernel.wire
assert "zenoh" not in sys.modules
try:
    import miucb_world.kernel.zenoh_bus
except ImportError:
    print("blocked")
"""


@pytest.mark.processes
def test_the_message_models_import_with_zenoh_blocked():
    r = subprocess.run([sys.executable, "-c", _BLOCK_ZENOH], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "blocked"  # the finder did refuse zenoh where it is needed
