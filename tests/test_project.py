"""The project's promises about itself: the README's quick start and CI run the same command."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _quick_start_commands() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    return [line for block in re.findall(r"```sh\n(.*?)```", section, re.S) for line in block.strip().splitlines()]


def test_quick_start_is_exactly_two_commands() -> None:
    cmds = _quick_start_commands()
    assert len(cmds) == 2, cmds
    assert cmds[0] == "python3 -m pip install . && hmps-topopt run"
    assert cmds[1] == 'python3 -m pip install ".[test]" && python3 -m pytest -m "not slow"'


def test_ci_runs_the_readme_test_command() -> None:
    # .ci/run extracts the command between the markers; run that extraction here.
    out = subprocess.run(
        ["bash", "-c", "sed -n '/<!-- test-command -->/,/<!-- \\/test-command -->/p' README.md | grep -v -e '<!--' -e '```'"],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout.strip()
    assert out == _quick_start_commands()[1]
    assert "README.md" in (ROOT / ".ci" / "run").read_text()
