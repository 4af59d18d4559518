"""docs/formulation.md is the formulation the code cites: every section reference resolves to
one of its sections, no reference points at the old file outside the repository, and every
function it names imports."""

from __future__ import annotations

import importlib
import os
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "formulation.md"
#: The project's packages: a backticked dotted name starting with one of them is a function,
#: class, method or constant the formulation says implements an equation.
PACKAGES = ("voxel", "numerics", "hmps", "fem_reference", "optimize", "validation")
#: Files whose section references are checked.
SUFFIXES = (".py", ".md", ".toml")
#: Folders never scanned: build outputs and environments (hidden folders are skipped as well).
SKIP_DIRS = {"build", "dist", "__pycache__", "node_modules", "venv"}
#: The release history quotes what was, so its old references are not broken ones.
HISTORY = {ROOT / "CHANGELOG.md"}
#: The old, external formulation file's name (spelt in two parts, so that this file does not
#: contain it).
EXTERNAL = re.compile("FORMUL" + "ATION")
#: The house's longest line.
MAX_LINE = 100

SECTION_REF = re.compile(r"§\s?(\d+(?:\.\d+)*)")
HEADING = re.compile(r"^#{2,6}\s+(\d+(?:\.\d+)*)\.?\s", re.M)
EQUATION = re.compile(r"^\*\*\((\d+)\.(\d+)\)\*\*(.*)$", re.M)
DOTTED = re.compile(r"(?:{})(?:\.[A-Za-z_]\w*)+".format("|".join(PACKAGES)))


def _skipped(folder: str) -> bool:
    return folder.startswith(".") or folder in SKIP_DIRS or folder.endswith(".egg-info")


def _sources() -> list[Path]:
    """The repository's .py, .md and .toml files, build outputs and the history left out."""
    out = []
    for folder, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if not _skipped(d)]
        out += [Path(folder) / f for f in files if f.endswith(SUFFIXES)]
    return sorted(p for p in out if p not in HISTORY)


def _lines(path: Path) -> list[tuple[str, str]]:
    """``(path:line, text)`` of every line of a file."""
    text = path.read_text(encoding="utf-8", errors="replace")
    where = path.relative_to(ROOT)
    return [(f"{where}:{i}", line) for i, line in enumerate(text.splitlines(), 1)]


def sections(text: str) -> set[str]:
    """The section numbers of a formulation text: '2' for '## 2. HMPS', '2.3' for '### 2.3 ...'."""
    return set(HEADING.findall(text))


def unresolved_references(text: str, known: set[str]) -> list[str]:
    """The section references ('§N', '§N.M') of ``text`` that are not in ``known``."""
    return [m for m in SECTION_REF.findall(text) if m not in known]


def dotted_names(text: str) -> list[str]:
    """Backticked names of the project's modules and their members, in order, each once."""
    names = [s for s in re.findall(r"`([^`\n]+)`", text) if DOTTED.fullmatch(s)]
    return list(dict.fromkeys(names))


def resolves(name: str) -> bool:
    """Whether ``name`` is a module, or a module and a chain of attributes in it."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        module_name = ".".join(parts[:k])
        try:
            obj = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and module_name.startswith(exc.name):
                continue  # this prefix is no module: try a shorter one
            raise  # a module that exists failed to import: that is an error of its own
        for attr in parts[k:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def test_the_formulation_has_the_seven_sections_the_code_cites() -> None:
    known = sections(DOC.read_text(encoding="utf-8"))
    assert {str(n) for n in range(1, 8)} <= known, sorted(known)
    assert len(known) > 40, sorted(known)  # and numbered subsections


def test_every_section_reference_resolves() -> None:
    known = sections(DOC.read_text(encoding="utf-8"))
    bad = [
        f"{where}: §{ref}"
        for path in _sources()
        for where, line in _lines(path)
        for ref in unresolved_references(line, known)
    ]
    assert not bad, "section references docs/formulation.md does not have:\n" + "\n".join(bad)


def test_no_reference_points_at_the_external_file() -> None:
    bad = [
        f"{where}: {line.strip()}"
        for path in _sources()
        for where, line in _lines(path)
        if EXTERNAL.search(line)
    ]
    why = "references outside the repository (cite docs/formulation.md):\n"
    assert not bad, why + "\n".join(bad)


def test_every_function_the_formulation_names_imports() -> None:
    names = dotted_names(DOC.read_text(encoding="utf-8"))
    assert len(names) > 80, names  # the check below has something to check
    bad = [n for n in names if not resolves(n)]
    assert not bad, "names in docs/formulation.md that do not import: " + ", ".join(bad)


def test_every_equation_is_numbered_in_order_and_names_its_function() -> None:
    text = DOC.read_text(encoding="utf-8")
    lines = text.splitlines()
    seen: dict[int, int] = {}
    bad = []
    for m in EQUATION.finditer(text):
        sec, k = int(m.group(1)), int(m.group(2))
        if k != seen.get(sec, 0) + 1:
            bad.append(f"({sec}.{k}) follows ({sec}.{seen.get(sec, 0)})")
        seen[sec] = k
        line_no = text.count("\n", 0, m.start())
        label = m.group(3) + " " + (lines[line_no + 1] if line_no + 1 < len(lines) else "")
        if not dotted_names(label):
            bad.append(f"({sec}.{k}) names no function")
    assert set(seen) == set(range(1, 8)), sorted(seen)
    assert not bad, bad


def test_the_formulation_keeps_to_100_characters_a_line() -> None:
    long = [where for where, line in _lines(DOC) if len(line) > MAX_LINE]
    assert not long, f"lines over {MAX_LINE} characters: {long}"


def test_the_checks_can_fail() -> None:
    # the helpers above reject what they must: a section the text lacks, a name that is not there
    known = sections("## 2. HMPS\n\n### 2.3 Weights\n")
    assert known == {"2", "2.3"}
    sign = "\u00a7"  # escaped, so that this file's own scan does not see these references
    text = f"see {sign}2, {sign}2.3 and {sign}2.4; {sign}9"
    assert unresolved_references(text, known) == ["2.4", "9"]
    assert resolves("hmps.kernels.stress_pass") and resolves("hmps.solver.HMPSBackend.solve")
    assert not resolves("hmps.kernels.no_such_pass") and not resolves("hmps.no_such_module.f")
    names = dotted_names("`hmps.kernels.stress_pass` `r_e = 2.1` `docs/hmps.md` `hmps`")
    assert names == ["hmps.kernels.stress_pass"]
