"""The initial-shape study (method 2) as a sweep of ``hmps-topopt sweep`` (issue 27, run by hand).

    python benchmarks/initial_shapes_sweep.py --write-sweep benchmarks/initial_shapes_half.toml
    --scale half-3d --study DIR
    hmps-topopt sweep benchmarks/initial_shapes_half.toml -o SWEEP --workers 2
    python benchmarks/initial_shapes_sweep.py --from-sweep SWEEP --sweep
    benchmarks/initial_shapes_half.toml [--against DIR]

``--write-sweep`` takes the study's set-up at ``--scale`` (``validation.initial_shapes.setup``:
the load pad, the small-deformation design and its judged failure, from ``DIR/initial-shapes``
or made there) and writes the grid of its runs, starts x loads, as a sweep file: the base is the
study's run configuration (written beside the file), the points give ``solver.load_factor`` and
``optimizer.initial`` (a pre-cut model's name, or the small design copied beside the file), and
the ends the study gives its runs by code are the base's ``[optimizer] stop_unreached`` and
``time_budget_s`` (``optimize.stops``).  ``--from-sweep`` prints the study's table from the
sweep's point folders (no analysis: each finished run is reloaded), and ``--against DIR`` also
compares each point with the study's own run in ``DIR/initial-shapes``: the best step and C, to
the bit where the runs are the same.  Run folders do not outlive a session's machine, so
``--against-report docs/validation/results.json`` compares each point with the committed
report's data of the study instead (the same start and load: steps, best step, C, designs at
the target, the margins), and the small design's hash with the report's.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

from voxel import DESIGN, io
from voxel.config import dumps, load_text

from optimize import runfolder as rf
from optimize import sweep as sw
from optimize.certify import Certificate
from optimize.driver import design_hash, run_in_folder, same_run, start_solid

from validation.checks import StudyResult, certified_run
from validation.initial_shapes import SCALES, SMALL_RULE, STARTS, folder_of, job_of, setup, table

log = logging.getLogger("initial_shapes_sweep")


def write_sweep(path: Path, scale: str, study: Path) -> list[dict]:
    """Write the sweep file of the study's grid at ``scale`` and its base and small design beside
    it.

    Parameters
    ----------
    path : Path
        The sweep file; its base ``path.with_suffix('')/base.toml`` and the small design
        ``.../small.npz`` go beside it.
    scale : str
        A scale of :data:`validation.initial_shapes.SCALES`.
    study : Path
        The study's output folder (``-o`` of ``hmps-validate initial-shapes``): its set-up is
        read from (or made in) ``study/initial-shapes``.

    Returns
    -------
    list of dict
        The points written: start, load factor, the study's folder of the same run.
    """
    base_dir = Path(study) / "initial-shapes"
    st = setup(scale, base_dir, True)
    side = path.with_suffix("")
    side.mkdir(parents=True, exist_ok=True)
    small = side / "small.npz"
    shutil.copyfile(base_dir / "block-pad" / f"small-pad{st['pad'].width}" / "best.npz", small)
    # the base: the study's configuration of its first pre-cut run, without the load and the start
    # only its config is used
    first = job_of(
        st["scale"],
        st["pad"].width,
        st["loads"][0],
        st["steps"],
        STARTS[1],
        base_dir / "not-run",
        st["small"],
        st["rate"],
        st["budget_s"],
    )
    text = dumps(first.config)
    lines = [
        ln
        for ln in text.splitlines()
        if not ln.replace(" ", "").startswith(
            ("initial=", "load_factor=", "stop_unreached=", "time_budget_s=")
        )
    ]
    out = []
    for ln in lines:
        out.append(ln)
        if ln.strip() == "[optimizer]":
            out += ["stop_unreached = true", f"time_budget_s = {float(st['budget_s'] or 0.0)!r}"]
    (side / "base.toml").write_text("\n".join(out) + "\n")
    # a point's path is read from its base configuration's folder (the side folder), not the sweep
    # file's
    points = [
        {
            "start": start,
            "load": alpha,
            "initial": "small.npz" if start == "small" else start,
            "study_folder": str(folder_of(base_dir, start, alpha)),
        }
        for alpha in st["loads"]
        for start in STARTS
    ]
    # longest first (the study's own runs' step and certificate times, where it has them), so that
    # workers end together
    points.sort(key=lambda q: -_run_seconds(Path(q["study_folder"])))
    head = [
        "# The initial-shape study (method 2, validation.initial_shapes) at scale "
        + scale
        + " as a sweep of hmps-topopt sweep;",
        f"# written by: python benchmarks/initial_shapes_sweep.py --write-sweep {path} --scale "
        f"{scale} --study {study}",
        "#",
        f"# The corner block at scale {st['scale']:g}, pad {st['pad'].width} x {st['pad'].width}; "
        "loads = the small design's judged failure",
        f"# ({st['small_failure']['failure']!r}) x "
        f"({', '.join(f'{SMALL_RULE[k]:.3g}' for k in SCALES[scale]['which'])}) to 3 digits, as "
        "the study; four starts: the small design",
        "# (copied beside this file) and the pre-cut models.  The study's by-code ends are the "
        "base's",
        "# [optimizer] stop_unreached and time_budget_s.  The points are listed longest first (the",
        "# study's runs' step and certificate times), so that the workers end together.",
        "",
        f'base = "{side.name}/base.toml"',
        "",
    ]
    body = []
    for q in points:
        body += [
            "[[point]]",
            f'"solver.load_factor" = {q["load"]!r}',
            f'"optimizer.initial" = "{q["initial"]}"',
            "",
        ]
    path.write_text("\n".join(head + body))
    return points


def _run_seconds(folder: Path) -> float:
    """A run folder's summed step times [s] (``history.csv``: analysis, update, output) and its
    certificate's (``certificate.json``); 0 without them.  The certificate counts: at full scale
    the small design's took 2 608 s after its 3 635 s of steps, the longest point by far."""
    path = folder / "history.csv"
    steps = (
        sum(
            float(r["analysis_s"]) + float(r["update_s"]) + float(r["output_s"])
            for r in rf.read_history(path)
        )
        if path.exists()
        else 0.0
    )
    cert = folder / "certificate.json"
    try:
        seconds = Certificate.load(cert).seconds if cert.exists() else {}
    except (OSError, ValueError, TypeError):  # unreadable, not JSON, or not a certificate's fields
        seconds = {}
    return steps + sum(float(v) for v in seconds.values())


def _reload(folder: Path):  # noqa: ANN202
    """A finished point's run, reloaded from its folder as the sweep left it (its configuration's
    own start; nothing is rerun: a folder that is not the same finished run gives None)."""
    cfg_path = folder / "config.resolved.toml"
    if not (folder / "report.md").exists() or not cfg_path.exists():
        return None
    cfg = load_text(cfg_path.read_text(), str(cfg_path))
    initial, _ = start_solid(cfg)
    if not same_run(cfg, folder, initial):
        return None
    # finished: reloaded, its certificate read back
    run = run_in_folder(cfg, folder, initial, ["initial_shapes_sweep"], resume=True)
    return run if run.finished else None


def from_sweep(
    out: Path, sweep_file: Path, against: Path | None = None, report: Path | None = None
) -> str:
    """The study's Markdown table from a sweep folder (and, with ``against``, each point beside
    the study's own run of the same start and load; with ``report``, beside the committed
    report's data of that run, :func:`against_report`)."""
    sweep = sw.load_sweep(sweep_file)
    res = StudyResult("initial-shapes")
    loads: list[float] = []
    lines = []
    for p in sweep.points:
        alpha = float(p.values["solver.load_factor"])
        init = str(p.values["optimizer.initial"])
        start = "small" if init.endswith(".npz") else init
        loads += [alpha] if alpha not in loads else []
        folder = Path(out) / "points" / p.name
        run = _reload(folder)
        if run is None:
            lines.append(f"- {start} at {alpha:.0f}x: not finished ({folder})")
            continue
        key = f"{start}@{alpha:.0f}"
        certified_run(res, f"{start} at {alpha:.0f}x", run, alpha, key)
        if (folder / "initial.npz").exists():  # the start as the run read it (the study's column)
            res.data[key]["start_design_voxels"] = int(
                (io.load_design(folder / "initial.npz").solid & (run.model.kind == DESIGN)).sum()
            )
        if against is not None:
            theirs = folder_of(Path(against) / "initial-shapes", start, alpha)
            if (theirs / "best.npz").exists() and run.best is not None:
                same = (
                    io.load_design(theirs / "best.npz").solid
                    == io.load_design(folder / "best.npz").solid
                ).all()
                ckpt = _study_best(theirs)
                lines.append(
                    f"- {start} at {alpha:.0f}x: sweep best step {run.best['step']}, C "
                    f"{run.best['compliance']!r}; study's {ckpt}; "
                    f"designs {'identical' if same else 'differ'}"
                )
            else:
                lines.append(
                    f"- {start} at {alpha:.0f}x: the study's run {theirs} has no best design "
                    f"(sweep: {run.best and run.best['step']})"
                )
    if report is not None:
        small = next(
            (
                Path(out) / "points" / p.name / "initial.npz"
                for p in sweep.points
                if str(p.values["optimizer.initial"]).endswith(".npz")
            ),
            None,
        )
        lines += against_report(res.data, Path(report), small)
    return "\n".join(table(res.data, loads) + ([""] + lines if lines else []))


#: The per-run columns compared with the committed report: (data key, relative tolerance or
#: None for equality).  C is compared to 1e-6 relative: the half-scale sweep's C matched the
#: study's runs to 5e-9 (the code and thread counts changed since those runs), so 1e-6 says
#: "the same design's compliance" without asking for the same bits.
REPORT_COLUMNS: tuple[tuple[str, float | None], ...] = (
    ("steps", None),
    ("best_step", None),
    ("compliance", 1e-6),
    ("designs_at_target", None),
    ("stable_at_target", None),
    ("margin_hmps", None),
    ("margin_fem", None),
)


def against_report(data: dict, report: Path, small: Path | None = None) -> list[str]:
    """Each run of ``data`` beside the committed report's run of the same start and load.

    Parameters
    ----------
    data : dict
        The study's data as :func:`from_sweep` gathers it (keys ``start@load``).
    report : Path
        A report's ``results.json`` (``hmps-validate``); its ``initial-shapes`` study holding
        the same keys is the one compared with.
    small : Path or None
        The small design the sweep started from; its hash is compared with the report's.

    Returns
    -------
    list of str
        Markdown lines: one per run, each column that differs named with both values.
    """
    studies = [
        s for s in json.loads(Path(report).read_text())["studies"] if s["name"] == "initial-shapes"
    ]
    keys = [k for k in data if "@" in k and not k.startswith("iou@")]
    theirs = next((s for s in studies if all(k in s["data"] for k in keys)), None)
    if theirs is None:
        return [f"- {report}: no initial-shapes study with the runs {', '.join(keys)}"]
    td = theirs["data"]
    lines = [
        f"- against the report {report} (its study of {theirs.get('date', '?')}, scale "
        f"{theirs.get('scale', '?')}):"
    ]
    if small is not None and small.exists():
        h = design_hash(io.load_design(small).solid)
        lines.append(
            f"  - small design {h}: "
            f"{'the same as' if h == td['small']['design'] else 'differs from'} the report's "
            f"{td['small']['design']}"
        )
    for k in keys:
        diffs = []
        for col, rtol in REPORT_COLUMNS:
            a, b = data[k].get(col), td[k].get(col)
            same = (
                a == b if (rtol is None or a is None or b is None) else abs(a - b) <= rtol * abs(b)
            )
            if not same:
                diffs.append(f"{col} {a!r} (report {b!r})")
        lines.append(
            f"  - {k}: "
            + (
                "the same " + ", ".join(c for c, _ in REPORT_COLUMNS)
                if not diffs
                else "; ".join(diffs)
            )
        )
    return lines


def _study_best(folder: Path) -> str:
    """The best step and C of a study's run folder (its best design's metadata)."""
    meta = io.load_design(folder / "best.npz").meta
    return f"best step {meta.get('step')}, C {meta.get('compliance')!r}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write-sweep", type=Path, help="write the study's grid as this sweep file")
    p.add_argument("--scale", choices=sorted(SCALES), default="half-3d")
    p.add_argument(
        "--study",
        type=Path,
        help="the study's output folder (its set-up; with --against, its runs)",
    )
    p.add_argument(
        "--from-sweep",
        type=Path,
        help="a sweep folder of the written file: print the study's table",
    )
    p.add_argument("--sweep", type=Path, help="the sweep file --from-sweep reads")
    p.add_argument(
        "--against", type=Path, help="the study's output folder to compare each point with"
    )
    p.add_argument(
        "--against-report",
        type=Path,
        help="a report's results.json: compare each point with its study's data",
    )
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.write_sweep:
        if args.study is None:
            raise SystemExit("--write-sweep needs --study DIR (the study's set-up)")
        pts = write_sweep(args.write_sweep, args.scale, args.study)
        print(f"wrote {args.write_sweep}: {len(pts)} points")
    if args.from_sweep:
        if args.sweep is None:
            raise SystemExit("--from-sweep needs --sweep FILE")
        print(from_sweep(args.from_sweep, args.sweep, args.against, args.against_report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
