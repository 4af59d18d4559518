"""The project's promises about itself: the README's quick start and CI run the same command."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _quick_start_commands() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    return [
        line
        for block in re.findall(r"```sh\n(.*?)```", section, re.S)
        for line in block.strip().splitlines()
    ]


def test_quick_start_is_exactly_two_commands() -> None:
    cmds = _quick_start_commands()
    assert len(cmds) == 2, cmds
    # Debian's system Python refuses pip install outside a venv
    venv = "python3 -m venv .venv && . .venv/bin/activate && "
    assert cmds[0] == venv + "python3 -m pip install . && hmps-topopt run"
    assert cmds[1] == venv + 'python3 -m pip install ".[test]" && python3 -m pytest -m "not slow"'


def test_ci_runs_the_readme_test_command() -> None:
    # .ci/run extracts the command between the markers; run that extraction here.
    out = subprocess.run(
        [
            "bash",
            "-c",
            "sed -n '/<!-- test-command -->/,/<!-- \\/test-command -->/p' README.md | grep -v -e "
            "'<!--' -e '```'",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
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
                names = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else [node.module or ""]
                    if isinstance(node, ast.ImportFrom) and node.level == 0
                    else []
                )
                for name in names:
                    top = name.split(".")[0]
                    if top in LAYERS and top != pkg and top not in allowed:
                        bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, bad


def _module_imports() -> dict[str, set[str]]:
    """Each module of the packages and the modules of the packages it imports anywhere in its
    file (at the top, inside a function, or for type checking only)."""
    import ast

    files = {
        f"{pkg}.{path.stem}": path
        for pkg in LAYERS
        for path in sorted((ROOT / pkg).glob("*.py"))
        if path.stem != "__init__"
    }
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        pkg = mod.split(".")[0]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = (
                    node.module or ""
                    if node.level == 0
                    else ".".join(filter(None, (pkg, node.module)))
                )
                deps.add(base)
                deps.update(f"{base}.{a.name}" for a in node.names)  # from . import box
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
        graph[mod] = {d for d in deps if d in files and d != mod}
    return graph


def test_no_module_imports_one_that_imports_it_back() -> None:
    # an import circle between files, even through a lazy or a type-checking import, is a knot
    # a reader must untie to know what a file owns: each strongly connected set of more than
    # one module is reported (Tarjan's algorithm)
    graph = _module_imports()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = stack[stack.index(v) :]
            del stack[stack.index(v) :]
            if len(part) > 1:
                circles.append(sorted(part))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not circles, circles
    # the walk saw the packages' files (a typo in LAYERS would pass vacuously)
    assert len(graph) > 60
