"""Run the validation studies and write ``report.md`` and ``results.json``."""

from __future__ import annotations

import datetime
import os
import platform
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from voxel import io, untrusted

from .calculix import calculix_study
from .cantilever import large_deflection_study, linear_study
from .checks import StudyResult
from .initial_shapes import initial_shapes_study
from .initial_shapes import plan as initial_shapes_plan
from .paper import SCALES as PAPER_SCALES
from .paper import paper_study
from .paper import plan as paper_plan
from .snapthrough import snapthrough_study
from .topology import plan as topology_plan
from .topology import topology_study

#: Studies with 3D content: the only ones ``full-3d`` runs (the cantilever and the arches are
#: the same at ``full-2d`` and ``full``).
THREE_D = ("topology", "paper", "initial-shapes")
#: ... and the only ones ``half-3d`` (the 3D block at half scale, sized for 2 cores) has;
#: the scales of one block case alone (``full-3d-case1`` / ``full-3d-case2``) have the paper study
#: only.
HALF_3D = ("topology", "paper", "initial-shapes")
#: The paper study's scales that run some of the block's cases alone (its ``block_cases``).
ONE_CASE = tuple(k for k, c in PAPER_SCALES.items() if "block_cases" in c)
#: The scales each study has not (a plane study, or one part of the 3D block): skipped there.
NOT_AT = {
    "initial-shapes": ("full-2d",) + ONE_CASE,
    "calculix": ("full-2d", "full-3d", "half-3d") + ONE_CASE,
}
#: Each study as ``f(scale, out, resume)``; only the CA-IESO studies have run folders to resume.
STUDIES: dict[str, list[Callable[[str, Path, bool], StudyResult]]] = {
    "cantilever": [
        lambda scale, out, resume: linear_study(scale),
        lambda scale, out, resume: large_deflection_study(scale, out),
    ],
    "topology": [topology_study],
    "snapthrough": [lambda scale, out, resume: snapthrough_study(scale, out)],
    "paper": [paper_study],
    # method 2: its scales are smoke, half-3d and full-3d (at full: the largest load at full scale)
    "initial-shapes": [
        lambda scale, out, resume: initial_shapes_study(
            "full-3d" if scale == "full" else scale, out, resume
        )
    ],
    # the FEM reference against CalculiX on the exported decks (its scales: smoke and full)
    "calculix": [lambda scale, out, resume: calculix_study(scale, out)],
}


#: Studies with CA-IESO runs to farm out, as ``plan(scale, out) -> [job]``
#: (:mod:`validation.executor`):
#: with an executor the plan is run ahead in waves (asked again after each until it gives nothing
#: unfinished: the paper study's runs depend on earlier ones), then the study reads them back.
PLANS: dict[str, Callable[[str, Path], list]] = {
    "topology": topology_plan,
    "initial-shapes": lambda scale, out: initial_shapes_plan(
        "full-3d" if scale == "full" else scale, out
    ),
    "paper": paper_plan,
}


def run_studies(
    names: list[str],
    scale: str,
    out: Path,
    progress: Callable[[str], None] = lambda s: None,
    resume: bool = False,
    executor: Any = None,
) -> list[StudyResult]:
    """Run the named studies (``all`` = every one) at ``scale``, figures into ``out`` (``resume``:
    reuse their CA-IESO run folders;
    ``executor``: a :class:`validation.executor.Executor` that runs a study's plan ahead of it, the
    study then resuming)."""
    out.mkdir(parents=True, exist_ok=True)
    chosen = list(STUDIES) if "all" in names else names
    skipped = [n for n in chosen if scale in NOT_AT.get(n, ())]
    if skipped:
        progress(f"scale {scale}: skipping {', '.join(skipped)} (no case at this scale)")
    chosen = [n for n in chosen if scale not in NOT_AT.get(n, ())]
    if scale in ("full-3d", "half-3d") + ONE_CASE:
        has = THREE_D if scale == "full-3d" else (HALF_3D if scale == "half-3d" else ("paper",))
        skipped = [n for n in chosen if n not in has]
        if skipped:
            progress(
                f"scale {scale}: skipping {', '.join(skipped)} (no case at this scale; run them "
                "at full-2d or full-3d)"
            )
        chosen = [n for n in chosen if n in has]
    results = []
    for name in chosen:
        for study in STUDIES[name]:
            progress(f"running {name} ...")
            ahead = executor is not None and name in PLANS
            if ahead:
                executor.run_plan(lambda name=name: PLANS[name](scale, out))
            r = study(scale, out, resume or ahead)
            r.scale, r.date = scale, _now()
            results.append(r)
            progress(
                f"  {r.name}: {len(r.checks)} checks, {len(r.failed)} failed, {r.seconds:.0f} s"
            )
    return results


def _now() -> str:
    return datetime.datetime.now().isoformat(timespec="seconds")


def _fmt(x: float) -> str:
    return f"{x:.6g}"


#: A figure a report names: a plain file name in the report's folder (no folder part, no leading
#: dot), an image.  A results file naming ``../../x`` is refused: a merge copies figures by name.
FIGURE_NAME = re.compile(r"[A-Za-z0-9_+-][A-Za-z0-9_.+-]*\.(png|svg|pdf|jpg)")


def _num_or_null(v: Any) -> bool:  # noqa: ANN401
    return v is None or untrusted.is_number(v, finite=False)


def check_results(payload: Any, path: Path) -> None:  # noqa: ANN401
    """Refuse a ``results.json`` that is not what :func:`write_report` writes: its studies' names,
    scales, dates, seconds, figures (each a :data:`FIGURE_NAME`), checks (their fields and types),
    data and text lines.

    Raises
    ------
    voxel.untrusted.FileRefused
        Naming the first study and field at fault.
    """
    need = lambda ok, what: untrusted.require(
        ok, path, f"not a results file of hmps-validate: {what}"
    )  # noqa: E731
    need(isinstance(payload, dict), f"its top level is a {type(payload).__name__}")
    for key in ("scale", "date"):
        need(isinstance(payload.get(key, ""), str), f"its {key!r} is not a string")
    studies = payload.get("studies", [])
    need(isinstance(studies, list), "'studies' is not a list")
    for i, r in enumerate(studies, 1):
        need(isinstance(r, dict) and isinstance(r.get("name"), str), f"study #{i} has no name")
        where = f"study {r['name']!r:.40}"
        for key, test in (
            ("scale", lambda v: isinstance(v, str)),
            ("date", lambda v: isinstance(v, str)),
            ("seconds", lambda v: _num_or_null(v) and v is not None),
            ("figures", lambda v: isinstance(v, list)),
            ("checks", lambda v: isinstance(v, list)),
            ("data", lambda v: isinstance(v, dict)),
            ("text", lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v)),
        ):
            need(key not in r or test(r[key]), f"{where}: {key!r} is of the wrong type")
        need("checks" in r, f"{where}: no 'checks'")
        for f in r.get("figures", []):
            need(
                isinstance(f, str) and FIGURE_NAME.fullmatch(f) is not None,
                f"{where}: the figure {f!r:.60} is not a file name in the report's folder",
            )
        for c in r["checks"]:
            need(
                isinstance(c, dict)
                and all(isinstance(c.get(k), str) for k in ("study", "quantity", "kind", "why"))
                and all(k in c and _num_or_null(c[k]) for k in ("ours", "reference", "tolerance"))
                and c["kind"] in ("rel", "min", "max", "info")
                and (
                    c["kind"] == "info" or c["tolerance"] is not None
                ),  # a verdict needs its tolerance
                f"{where}: a check {c!r:.80}",
            )


def load_results(path: Path) -> list[StudyResult]:
    """The studies of a ``results.json`` (empty if there is none), its schema checked first
    (:func:`check_results`).

    Raises
    ------
    voxel.untrusted.FileRefused
        Not a regular file, not JSON, nested too deep, or not a results file.
    """
    if not Path(path).exists():
        return []
    payload = untrusted.read_json(path, "results file of hmps-validate")
    check_results(payload, Path(path))
    studies = [StudyResult.from_record(r) for r in payload.get("studies", [])]
    for r in studies:  # reports written before studies carried their own scale and date
        r.scale = r.scale or payload.get("scale", "")
        r.date = r.date or payload.get("date", "")
    return studies


def merge(old: list[StudyResult], new: list[StudyResult]) -> list[StudyResult]:
    """``old`` with each study that ``new`` reran (same name and scale) replaced, then the rest of
    ``new``."""
    fresh = {(r.name, r.scale): r for r in new}
    kept = [fresh.pop((r.name, r.scale), r) for r in old]
    return kept + [r for r in new if (r.name, r.scale) in fresh]


def merge_folders(sources: list[Path], out: Path, progress: Callable[[str], None] = print) -> int:
    """Merge the studies of each ``source/results.json`` into ``out``'s report, running nothing.

    A study of a source replaces the one of the same name and scale in ``out/results.json``
    (later sources win); its figures are copied from the source folder into ``out``.  This is
    how a report made elsewhere (a long 3D run in a scratch folder beside its run folders) joins
    the committed one without its run folders.  Returns the exit status of a run (1 if a check
    of the merged report fails).

    Raises
    ------
    ValueError
        A source without a ``results.json``, or a figure it names that is not there.
    """
    import shutil

    out = Path(out)
    results = load_results(out / "results.json")
    for src in (Path(x) for x in sources):
        if not (src / "results.json").exists():
            raise ValueError(f"{src}: no results.json to merge (run hmps-validate -o {src} first)")
        # every figure name a plain file name (FIGURE_NAME)
        new = load_results(src / "results.json")
        for r in new:
            for name in r.figures:
                if not (src / name).exists():
                    raise ValueError(
                        f"{src}: the figure {name} of study {r.name} ({r.scale}) is missing"
                    )
                # a figure that is a link (or a link's target) outside the source folder is not
                # copied:
                # a merge reads only what is in the folders it was handed
                inside = (src / name).resolve().parent == src.resolve()
                untrusted.require(
                    inside and (src / name).is_file(),
                    src / name,
                    f"the figure of study {r.name} is not a file in {src}",
                )
        out.mkdir(parents=True, exist_ok=True)
        for r in new:
            for name in r.figures:
                target = out / name
                if target.is_symlink():  # never write through a link in the report's folder
                    target.unlink()
                if (src / name).resolve() != target.resolve():
                    shutil.copyfile(src / name, target)
            progress(f"merged {r.name} ({r.scale} scale, {r.date}) from {src}")
        results = merge(results, new)
    return _write_and_status(
        results, _label(results, results[0].scale if results else ""), out, None, progress
    )


def _study_lines(r: StudyResult, scale: str, when: str) -> list[str]:
    """One study's section of ``report.md``: its heading, its table of checks, its text and
    figures."""
    lines = [
        f"## {r.name} ({r.scale or scale} scale, {r.date or when}, {r.seconds:.0f} s)",
        "",
        "| quantity | ours | reference | rel. diff | tolerance | result | why |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in r.checks:
        tol = (
            "-"
            if c.tolerance is None
            else (
                f"{c.tolerance:g}"
                if c.kind == "rel"
                else f"{'<=' if c.kind == 'max' else '>='} {c.tolerance:g}"
            )
        )
        verdict = "info" if c.passed is None else ("pass" if c.passed else "**FAIL**")
        lines.append(
            f"| {c.quantity} | {_fmt(c.ours)} | {_fmt(c.reference)} | {c.rel_diff:+.2%} | "
            f"{tol} | {verdict} | {c.why} |"
        )
    lines.append("")
    if r.text:
        lines += r.text + [""]
    for f in r.figures:
        lines += [f"![{f}]({f})", ""]
    return lines


def write_report(
    results: list[StudyResult], scale: str, out: Path, wall: float | None
) -> tuple[Path, Path]:
    """``report.md`` (a table per study, the figures) and ``results.json`` with the same numbers.

    ``scale`` labels the whole report; each study's heading gives its own scale, date and time.
    """
    when = _now()
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}"
    )
    n_fail = sum(len(r.failed) for r in results)
    n_checks = sum(1 for r in results for c in r.checks if c.passed is not None)
    total = sum(r.seconds for r in results)
    lines = [
        f"# hmps-topopt validation report ({scale} scale)",
        "",
        f"{when}; {machine}; "
        + (
            f"wall time of the last run {wall:.0f} s"
            if wall is not None
            else "merged from reports written elsewhere (`--merge`)"
        )
        + f", of all the studies below {total:.0f} s.",
        f"**{n_checks - n_fail} of {n_checks} checks pass**"
        + (f"; {n_fail} fail (findings, listed as such)." if n_fail else "."),
        "Rows marked *info* compare with the paper's own numbers, which depend on details the "
        "paper does not give.",
        "",
    ]
    for r in results:
        lines += _study_lines(r, scale, when)
    md = out / "report.md"
    io.atomic_write_text(md, "\n".join(lines))
    payload = {
        "scale": scale,
        "date": when,
        "machine": machine,
        "wall_s": wall,
        "studies": [
            {
                "name": r.name,
                "scale": r.scale,
                "date": r.date,
                "seconds": r.seconds,
                "figures": r.figures,
                "checks": [c.record() for c in r.checks],
                "data": r.data,
                "text": r.text,
            }
            for r in results
        ],
    }
    js = out / "results.json"
    io.atomic_write_json(js, payload)
    return md, js


def _label(results: list[StudyResult], scale: str) -> str:
    scales = {r.scale for r in results if r.scale}
    if scales == {"full-2d", "full-3d"} or scales == {"full", "full-2d", "full-3d"}:
        return "full"  # full-2d and full-3d together are the full scale
    return " + ".join(sorted(scales)) if len(scales) > 1 else scale


def main_report(
    names: list[str],
    scale: str,
    out: Path,
    progress: Callable[[str], None] = print,
    previous: list[StudyResult] | None = None,
    resume: bool = False,
    executor: Any = None,
) -> int:
    """Run, write, and return the exit status (1 if a check failed).

    ``previous``: studies to merge into (those rerun are replaced; :func:`load_results` of
    ``out/results.json`` for ``--keep``), so one study can be redone, or the 3D studies
    added to a full-2d report.
    ``resume``: CA-IESO runs continue from (or reuse) checkpoints of the same runs in ``out``.
    ``executor``: see :func:`run_studies`.
    """
    t = time.perf_counter()
    results = run_studies(names, scale, out, progress, resume, executor)
    if previous is not None:
        results = merge(previous, results)
    return _write_and_status(
        results, _label(results, scale), out, time.perf_counter() - t, progress
    )


def _write_and_status(
    results: list[StudyResult],
    label: str,
    out: Path,
    wall: float | None,
    progress: Callable[[str], None],
) -> int:
    """:func:`write_report`, then each failing check as a progress line; the exit status (1 if one
    failed)."""
    md, js = write_report(results, label, out, wall)
    failed = [c for r in results for c in r.failed]
    progress(f"wrote {md} and {js}: {len(failed)} failed check(s)")
    for c in failed:
        progress(
            f"  FAIL {c.study}: {c.quantity}: ours {c.ours:.6g}, reference {c.reference:.6g} "
            f"({c.rel_diff:+.2%})"
        )
    return 1 if failed else 0
