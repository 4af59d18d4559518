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
    venv = "python3 -m venv .venv && . .venv/bin/activate && "  # Debian's system Python refuses pip install outside a venv
    assert cmds[0] == venv + "python3 -m pip install . && hmps-topopt run"
    assert cmds[1] == venv + 'python3 -m pip install ".[test]" && python3 -m pytest -m "not slow"'


def test_ci_runs_the_readme_test_command() -> None:
    # .ci/run extracts the command between the markers; run that extraction here.
    out = subprocess.run(
        ["bash", "-c", "sed -n '/<!-- test-command -->/,/<!-- \\/test-command -->/p' README.md | grep -v -e '<!--' -e '```'"],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout.strip()
    assert out == _quick_start_commands()[1]
    assert "README.md" in (ROOT / ".ci" / "run").read_text()


#: Each package and the packages it may import (the README's layout: each layer imports only
#: those before it; hmps and fem_reference never import each other).
LAYERS = {
    "voxel": set(),
    "numerics": {"voxel"},
    "hmps": {"voxel", "numerics"},
    "fem_reference": {"voxel", "numerics"},
    "optimize": {"voxel", "numerics", "hmps", "fem_reference"},
    "validation": {"voxel", "numerics", "hmps", "fem_reference", "optimize"},
}


def test_each_layer_imports_only_the_layers_before_it() -> None:
    import ast

    bad = []
    for pkg, allowed in LAYERS.items():
        for path in sorted((ROOT / pkg).glob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
                for name in names:
                    top = name.split(".")[0]
                    if top in LAYERS and top != pkg and top not in allowed:
                        bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, bad
