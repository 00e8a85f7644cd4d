"""The README and docs/ stay true to the code: the set-up and test commands, the command table,
the minimal team file, and every relative link and anchor. No process is started."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from deploy.cli import main

from .conftest import ROOT

README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))


def _code_blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", text, re.S | re.M)


def test_readme_is_short():
    assert len(README.read_text().splitlines()) <= 250


def test_setup_commands_and_ci_run_the_readmes_test_command():
    blocks = [b.strip() for b in _code_blocks(README.read_text(), "sh")]
    setup = ("python3 -m pip install -e '.[dev]' && "
             "miucb up deploy/teams/paper-two-robots-faithful.yaml")
    assert setup in blocks
    assert "python3 -m pytest -q" in blocks
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.startswith("#")]
    assert ci[-1].strip() == "python3 -m pytest -q"


def _subcommands(capsys) -> list[str]:
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    block = out.split("positional arguments:", 1)[1].split("options:", 1)[0]
    return re.findall(r"^    (\w[\w-]*)", block, re.M)


def test_command_table_has_every_subcommand(capsys):
    names = _subcommands(capsys)
    assert "simulate" in names and "up" in names
    table = [line for line in README.read_text().splitlines() if line.startswith("| `miucb ")]
    listed = [line.split("`miucb ", 1)[1].split()[0].rstrip("`") for line in table]
    assert sorted(listed) == sorted(names)


def test_minimal_team_file_runs(tmp_path, capsys):
    """The minimal file in docs/team-files.md loads with every section checked and plays (cut
    to two steps here; the doc shows the whole mission's output)."""
    doc = (ROOT / "docs" / "team-files.md").read_text()
    text = _code_blocks(doc, "yaml")[0]
    assert "steps: 30" in text
    team = tmp_path / "minimal.yaml"
    team.write_text(text.replace("steps: 30", "steps: 2"))
    assert main(["simulate", str(team), "--seed", "1", "--quiet"]) == 0
    assert "mission minimal seed 1 objective mi_ucb: 2 steps" in capsys.readouterr().out


def test_map_image_example_loads(tmp_path, capsys, monkeypatch):
    """docs/team-files.md's map_server example (a free yard) makes the grid it says, and a
    missing key gives the error it shows."""
    import numpy as np
    import yaml
    from PIL import Image

    from miucb_world.kernel.scenario import load_scenario

    doc = (ROOT / "docs" / "team-files.md").read_text()
    section = doc.split("## Maps from images", 1)[1].split("\n## ", 1)[0]
    map_yaml, team_part = _code_blocks(section, "yaml")[:2]
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "yard.yaml").write_text(map_yaml)
    Image.fromarray(np.full((300, 400), 254, np.uint8)).save(tmp_path / "maps" / "yard.pgm")
    minimal = yaml.safe_load(_code_blocks(doc, "yaml")[0])
    team = {**minimal, **yaml.safe_load(team_part)}
    team["robots"][1]["start"] = [17.0, 12.0]  # inside the yard's 20 m x 15 m
    (tmp_path / "team.yaml").write_text(yaml.safe_dump(team))
    sc = load_scenario(tmp_path / "team.yaml")
    assert "40 x 30 grid" in team_part and sc.map.size == (40, 30)
    assert sc.map.blocked_mask().sum() == 8  # the yard is free: only the rectangle [0, 0, 4, 2]
    shown = re.search(r"^```\n(miucb: .*)\n```", section, re.M)[1]
    (tmp_path / "maps" / "yard.yaml").write_text(map_yaml.replace("resolution: 0.05", ""))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["simulate", "team.yaml"])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip() == shown


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading."""
    s = heading.strip().lower().replace("`", "")
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.S | re.M)
    return {_slug(h) for h in re.findall(r"^#+ (.*)$", text, re.M)}


@pytest.mark.parametrize("page", [README, *DOCS], ids=lambda p: p.name)
def test_relative_links_resolve(page):
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"^[a-z]+:", target):
            continue
        file, _, anchor = target.partition("#")
        dest = (page.parent / file).resolve() if file else page
        assert dest.exists(), f"{page.name}: link to missing {target}"
        if anchor and dest.suffix == ".md":
            assert anchor in _anchors(dest), f"{page.name}: no heading for {target}"


def test_shell_examples_use_real_subcommands(capsys):
    names = set(_subcommands(capsys))
    for page in [README, *DOCS]:
        for block in _code_blocks(page.read_text(), "sh"):
            for line in block.splitlines():
                words = shlex.split(line, comments=True) if line.strip() else []
                for i, w in enumerate(words):
                    if w == "miucb" and i + 1 < len(words):
                        assert words[i + 1] in names, f"{page.name}: {line}"
