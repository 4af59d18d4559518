"""The paper's method 2: finite-deformation CA-IESO from given initial shapes (Fig. 13-17).

For each of four starts of the corner block (the small-deformation design, and the pre-cut models
1-3 of :mod:`voxel.shapes`: ``shell``, ``legs``, ``frustum``) and each of three load factors, one
finite-deformation CA-IESO run with every design judged on its load path; the best design of each
run is certified by HMPS and FEM-TL (the run's own certificate).

* **Loads**: the pad is the one the paper-reproduction rule picks for the paper's largest load,
  60 000x times ``scale^2`` on a smaller block (the same stress,
  :func:`validation.cases.block_load_scale`; :func:`validation.cases.choose_pad`: the narrowest pad
  whose material stays sound, smallest principal stretch >= 0.8 on the solid block).  The small
  design is made with that pad and judged (its failure load ``F_s``).  The runs' loads then follow
  the scale's ``loads`` rule:

  - ``"paper"``: the paper's 10 000x, 30 000x and 60 000x (times ``scale^2``);
  - ``"small"`` (:data:`SMALL_RULE`): the paper's loads as the same fractions of ``F_s`` as they are
    of the paper's largest, ``F_s x (1/6, 1/2, 1)`` (rounded to 3 digits).  The paper says that from
    its small design the form does not change below 60 000x, so 60 000x is where its small design
    stops carrying its load as it is; ``F_s`` is where ours does.  The half-scale study takes this
    rule: at the paper's loads no start reaches the target (measured: at 15 000x on the half block,
    8.1 ``F_s``, the legs start's judged failure rose from 3 683x to 7 177x while the rule grew it
    from
    7.5 % to 11.2 % of the design voxels in 15 steps of ~55 s, which puts the first carrying design
    near 20 %, four times the target, and each such run at its 109-step budget, ~1.7 h:
    benchmarks/RESULTS.md).
* **Runs**: the block's CA-IESO settings of the paper study (V_r 0.05, lambda = lambda_CA = 0.05,
  r_b 3, ``steps`` CA-IESO steps after the target), the stability rule, and **no second start**
  (``second_start = "none"``): the study asks what each start leads to, so a start from which no
  design at the target carries the load reports that instead of a design from the corridors.
* **Results**: per load, the IoU matrix of the best designs over the design voxels (and of each
  start against its own best: how far the run moved), pictures of the starts and the results side
  by side, a table of compliances, margins and run times, and the paper's statements as info rows.

Scales: ``smoke`` (CI: a 18 x 6 x 18 block, the largest load, a few steps), ``half-3d`` (the
committed
study, 48 x 15 x 48), ``full-3d`` (the largest load at full scale, each run stopped after 1 h of
steps, the issue's bound on a full-scale run: what a run has not reached by then is reported so).
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from voxel import io, untrusted
from voxel.config import load_text
from voxel.model import DESIGN, VoxelModel

from optimize.driver import CAIESO, design_hash, run_in_folder
from optimize.stops import budget_stopped, from_full_budget, within

from .cases import (
    CA_RUN,
    MIN_STRETCH,
    RATE,
    VOLUME,
    block_load_scale,
    choose_pad,
    failure_load,
    model_text,
    small_design_of,
)
from .checks import StudyResult, at_least, certified_run, info
from .topology import design_iou

log = logging.getLogger(__name__)

#: The starts, in the paper's order: its Fig. 14 (the small design), then models 1-3 (Fig. 13).
STARTS = ("small", "shell", "legs", "frustum")
#: The pre-cut models among them.
MODELS = STARTS[1:]
#: The paper's load factors of method 2 (of 25 N on the full block).
PAPER_LOADS = (10000.0, 30000.0, 60000.0)
#: The ``"small"`` load rule's fractions of the small design's failure load: the paper's loads over
#: its largest.
SMALL_RULE = tuple(a / PAPER_LOADS[-1] for a in PAPER_LOADS)
#: Per scale: the block's scale, the CA-IESO budget after the target, the load rule, which of the
#: paper's loads are run (indices into PAPER_LOADS), the CA-IESO rate where not the paper's, and a
#: run's time budget where it has one (``budget_s``: its steps' summed time; the run stops after the
#: step that spends it, and its best so far, if any, is certified).
SCALES: dict[str, dict[str, Any]] = {
    # CI: 18 x 6 x 18, the largest load, lambda = lambda_CA = 0.2 (10 IESO steps from the
    # frustum where the paper's 0.05 takes 41) and 2 CA-IESO steps (< 2 min)
    "smoke": {"block": 0.2, "steps": 2, "loads": "small", "which": (2,), "rate": 0.2},
    "half-3d": {"block": 0.5, "steps": 50, "loads": "small", "which": (0, 1, 2)},
    # full scale: the largest-load row is wanted only "when one run takes <= 1 h", so each run
    # has 1 h (3 600 s) of steps; what a run does not reach in it is reported as such
    "full-3d": {"block": 1.0, "steps": 50, "loads": "small", "which": (2,), "budget_s": 3600.0},
}


def start_config(
    scale: float,
    width: int,
    alpha: float,
    steps: int,
    start: str,
    rate: float = RATE["corner_block"],
) -> str:
    """The configuration text of one run: the paper study's block case (CA-IESO ``rate``), no
    second start, and ``[optimizer] initial`` for a pre-cut model (the small design is given as
    an array)."""
    text = model_text("corner_block", scale, width) + CA_RUN.format(
        alpha=float(alpha), volume=VOLUME["corner_block"], rate=rate, steps=steps, rule="stability"
    )
    return text + 'second_start = "none"\n' + (f'initial = "{start}"\n' if start != "small" else "")


def run_one(
    scale: float,
    width: int,
    alpha: float,
    steps: int,
    start: str,
    folder: Path,
    small: VoxelModel | None,
    resume: bool = True,
    rate: float = RATE["corner_block"],
    budget_s: float | None = None,
) -> CAIESO:
    """One run of the study into ``folder`` (reused with ``resume`` when it holds the same run):
    what :func:`initial_shapes_study` runs, and what a script may run ahead of it, side by side.
    ``budget_s``: the run's time budget [s] (:func:`within`)."""
    j = job_of(scale, width, alpha, steps, start, folder, small, rate, budget_s)
    return run_in_folder(
        j.config,
        Path(folder),
        j.initial,
        list(j.command),
        resume=resume,
        stop_when=j.stop_when,
        start_line=j.start_line,
    )


def job_of(
    scale: float,
    width: int,
    alpha: float,
    steps: int,
    start: str,
    folder: Path,
    small: VoxelModel | None,
    rate: float = RATE["corner_block"],
    budget_s: float | None = None,
):  # noqa: ANN201
    """The :class:`validation.executor.RunJob` of :func:`run_one` (its configuration, start and
    budget)."""
    from .executor import RunJob

    cfg = load_text(
        start_config(scale, width, alpha, steps, start, rate),
        f"<initial-shapes {start} {alpha:g}x>",
    )
    if start == "small" and small is None:
        raise ValueError("the small-design start needs the small design")
    given = small.solid if start == "small" else None
    line = (
        f"the small-deformation design ({small.design_solid_count} design voxels)"
        if start == "small"
        else ""
    )
    return RunJob(
        cfg,
        Path(folder),
        ("hmps-validate", "initial-shapes"),
        given,
        within(budget_s, from_full_budget(steps)),
        line,
        label=f"{start} {alpha:g}x",
    )


def plan(scale: str = "smoke", out: Path | None = None) -> list:
    """The study's runs at ``scale`` after its set-up (the pad and the small design, run here:
    every start needs them), independent of one another (:mod:`validation.executor`)."""
    if out is None:
        return []
    base = Path(out) / "initial-shapes"
    st = setup(scale, base, True)
    return [
        job_of(
            st["scale"],
            st["pad"].width,
            alpha,
            st["steps"],
            start,
            folder_of(base, start, alpha),
            st["small"],
            st["rate"],
            st["budget_s"],
        )
        for alpha in st["loads"]
        for start in STARTS
    ]


def setup(scale: str, base: Path, resume: bool = True) -> dict[str, Any]:
    """The study's pad (chosen at its largest load), small design and load factors at ``scale``."""
    cfg = SCALES[scale]
    s = cfg["block"]
    f = block_load_scale(s)
    paper = [f * PAPER_LOADS[k] for k in cfg["which"]]
    pad = choose_pad(
        "corner_block",
        s,
        base / "block-pad",
        load=f * PAPER_LOADS[-1],
        widths=(4, 6, 8, 10, 12),
        resume=resume,
        judge=False,
    )
    small = small_design_of(pad, base / "block-pad")
    failure = small_failure(
        small, f * PAPER_LOADS[0], base / "block-pad" / "small-failure.json", resume
    )
    if cfg["loads"] == "paper":
        loads = paper
    else:
        # 3 digits: a resumed study's loads, whatever the float noise
        loads = [float(f"{failure['failure'] * SMALL_RULE[k]:.3g}") for k in cfg["which"]]
    return {
        "scale": s,
        "load_scale": f,
        "loads": loads,
        "paper_loads": paper,
        "rule": cfg["loads"],
        "pad": pad,
        "small": small,
        "small_failure": failure,
        "steps": cfg["steps"],
        "rate": cfg.get("rate", RATE["corner_block"]),
        "budget_s": cfg.get("budget_s"),
    }


def small_failure(
    small: VoxelModel, guess: float, path: Path, resume: bool = True
) -> dict[str, Any]:
    """The small design's judged failure load (:func:`validation.cases.failure_load`), saved to
    ``path`` and, with ``resume``, read back from it for the same design."""
    import json

    key = design_hash(small.solid)
    if resume and path.exists():
        try:
            saved = untrusted.json_object(path, "study cache", allow_nan=True)
            if saved.get("design") == key:
                return saved
        except (OSError, ValueError):
            log.warning("%s: unreadable; the small design is judged again", path)
    t = time.perf_counter()
    v = failure_load(small, guess)
    out = {
        "design": key,
        "failure": v.failure_factor,
        "kind": v.kind,
        "seconds": time.perf_counter() - t,
        "design_voxels": small.design_solid_count,
    }
    io.atomic_write_text(path, json.dumps(out, indent=1))
    return out


def folder_of(base: Path, start: str, alpha: float) -> Path:
    return base / f"{start}-{alpha:.0f}x"


def iou(a: np.ndarray, b: np.ndarray, design: np.ndarray) -> float:
    """Intersection over union of two designs' solid design voxels
    (:func:`validation.topology.design_iou`)."""
    return design_iou(a & design, b & design)[0]


def _setup_checks(res: StudyResult, st: dict[str, Any], where: str) -> None:
    """Record the pad rule and the small design's failure load (``st``: :func:`setup`'s)."""
    pad, f = st["pad"], st["load_scale"]
    res.data["pad"] = pad.as_dict() | {"load_scale": f}
    res.checks.append(
        at_least(
            res.name,
            f"pad rule: smallest principal stretch around the {pad.width} x {pad.width} pad of "
            f"the solid block at the paper's largest load, {pad.load:.0f}x",
            pad.stretch,
            MIN_STRETCH,
            "the paper-reproduction rule, at this study's largest load",
        )
    )
    sf = st["small_failure"]
    res.data["small"] = sf
    res.data["loads"] = {"rule": st["rule"], "loads": st["loads"], "paper_loads": st["paper_loads"]}
    rule = (
        "the paper's loads"
        if st["rule"] == "paper"
        else (
            "the small design's failure x (1/6, 1/2, 1): the paper's loads as fractions of its "
            "largest, where its small design's form stops holding"
        )
    )
    res.checks.append(
        info(
            res.name,
            f"{where} small-deformation design (the small-design start): judged failure load "
            f"factor ({sf['kind']}); the runs' loads ({rule}): "
            + ", ".join(f"{a:.0f}x" for a in st["loads"])
            + "; the paper's at this scale: "
            + ", ".join(f"{a:.0f}x" for a in st["paper_loads"]),
            sf["failure"],
            st["paper_loads"][-1],
            "beside the paper's largest load at this scale",
        )
    )


def _run_all(
    st: dict[str, Any], base: Path, resume: bool
) -> tuple[dict[tuple[str, float], CAIESO], dict[str, np.ndarray]]:
    """Every (start, load) run, then each start's design (solid mask, ``(nx, ny, nz)`` bool)."""
    s, pad, small = st["scale"], st["pad"], st["small"]
    runs: dict[tuple[str, float], CAIESO] = {}
    for alpha in st["loads"]:
        for start in STARTS:
            runs[(start, alpha)] = run_one(
                s,
                pad.width,
                alpha,
                st["steps"],
                start,
                folder_of(base, start, alpha),
                small,
                resume=resume,
                rate=st["rate"],
                budget_s=st["budget_s"],
            )
    starts = {
        start: (
            small.solid
            if start == "small"
            else io.load_design(folder_of(base, start, st["loads"][0]) / "initial.npz").solid
        )
        for start in STARTS
    }
    return runs, starts


def _load_label(st: dict[str, Any], alpha: float) -> str:
    """The load ``alpha`` as the report names it: beside the paper's load or the failure load."""
    s, f, sf = st["scale"], st["load_scale"], st["small_failure"]
    return f"{alpha:.0f}x" + (
        f" (the paper's {alpha / f:.0f}x x {s:g}^2)"
        if f != 1.0 and st["rule"] == "paper"
        else f" ({alpha / sf['failure']:.3g} of the small design's failure)"
        if st["rule"] != "paper"
        else ""
    )


def _judge_starts(
    res: StudyResult,
    st: dict[str, Any],
    where: str,
    label: str,
    alpha: float,
    runs: dict[tuple[str, float], CAIESO],
    starts: dict[str, np.ndarray],
    design: np.ndarray,
) -> dict[str, np.ndarray]:
    """Certify each start's run at ``alpha`` (named ``label``); the best designs (solid masks,
    ``(nx, ny, nz)`` bool) of the runs that have one, by start."""
    best: dict[str, np.ndarray] = {}
    for start in STARTS:
        run = runs[(start, alpha)]
        key = f"{start}@{alpha:.0f}"
        cut = st["budget_s"] is not None and budget_stopped(run)
        certified_run(
            res,
            f"{where} from {start} at {label}",
            run,
            alpha,
            key,  # the hour ended first: what it reached is measured, no verdict on the method
            cut_short=(
                "the run stopped at its 1-h budget before a design at the target carried the "
                "load: a measurement of the cost, not a verdict"
            )
            if cut
            else "",
        )
        if cut:
            res.data[key]["stop"] = run.stop_reason
            res.checks.append(
                info(
                    res.name,
                    f"{where} from {start} at {label}: stopped at its time budget, step "
                    f"{run.step} ({run.stop_reason})",
                    sum(run.times.values()),
                    st["budget_s"],
                    "the full-scale row, where one run takes <= 1 h",
                )
            )
        res.data[key]["start_design_voxels"] = int(np.count_nonzero(starts[start] & design))
        if run.best is not None:
            best[start] = io.load_design(run.run / "best.npz").solid
            res.data[key]["iou_with_start"] = iou(best[start], starts[start], design)
        res.data["runs"][key] = str(run.run)
    return best


def _agreement_at(
    res: StudyResult,
    label: str,
    alpha: float,
    best: dict[str, np.ndarray],
    design: np.ndarray,
) -> float | None:
    """The IoU matrix of the best designs at ``alpha`` and its checks; the smallest IoU among
    models 1-3 (None with fewer than two of them)."""
    names = list(best)
    matrix = [[iou(best[a], best[b], design) for b in names] for a in names]
    res.data[f"iou@{alpha:.0f}"] = {"starts": names, "matrix": matrix}
    if "small" in best:
        res.checks.append(
            info(
                res.name,
                f"{label}: IoU of the small-design start's best with the small design (the "
                "paper: from the small design the form does not change below 60 000x)",
                res.data[f"small@{alpha:.0f}"]["iou_with_start"],
                1.0,
                "1 = unchanged",
            )
        )
    pre = [n for n in MODELS if n in best]
    if len(pre) < 2:
        return None
    smallest = min(
        matrix[names.index(a)][names.index(b)] for i, a in enumerate(pre) for b in pre[i + 1 :]
    )
    res.checks.append(
        info(
            res.name,
            f"{label}: smallest IoU among the best designs from models 1-3 "
            f"({', '.join(pre)}) (the paper: similar forms at each load)",
            smallest,
            1.0,
            "1 = the same design",
        )
    )
    return smallest


def _top_agreement(
    res: StudyResult,
    top: float,
    top_best: dict[str, np.ndarray],
    min_pre: dict[float, float],
    runs: dict[tuple[str, float], CAIESO],
    design: np.ndarray,
) -> None:
    """At the largest load ``top``: models 1-3 agree within a run's own spread, and the
    small-design start's best beside theirs."""
    pre = [n for n in MODELS if n in top_best]
    if len(pre) < 2:
        return
    floor = _self_agreement([runs[(n, top)] for n in pre], design)
    res.data["top_agreement"] = {"min_iou": min_pre[top], "self_floor": floor}
    res.checks.append(
        at_least(
            res.name,
            f"largest load {top:.0f}x: the designs from models 1-3 agree: smallest pairwise IoU",
            min_pre[top],
            floor,
            "the tolerance: a run's own spread, the median IoU of its best with its other "
            "carrying designs at the target (lowest of the three runs)",
        )
    )
    if "small" in top_best:
        res.checks.append(
            info(
                res.name,
                f"largest load {top:.0f}x: IoU of the small-design start's best with each "
                "model's (smallest) (the paper: the 60 000x forms agree with the small "
                "design's)",
                min(iou(top_best["small"], top_best[n], design) for n in pre),
                1.0,
                "1 = the same design",
            )
        )


def initial_shapes_study(
    scale: str = "smoke", out: Path | None = None, resume: bool = False
) -> StudyResult:
    """Method 2 at ``scale`` (module docstring); ``resume``: reuse the run folders under
    ``out/initial-shapes``."""
    t0 = time.perf_counter()
    res = StudyResult("initial-shapes")
    base = (
        Path(out) / "initial-shapes"
        if out is not None
        else Path(tempfile.mkdtemp(prefix="initial-shapes-"))
    )
    st = setup(scale, base, resume)
    s, pad, small = st["scale"], st["pad"], st["small"]
    where = f"corner block (scale {s:g}, pad {pad.width})"
    _setup_checks(res, st, where)
    design = small.kind == DESIGN
    runs, starts = _run_all(st, base, resume)
    res.data["runs"] = {}
    bests: dict[float, dict[str, np.ndarray]] = {}
    min_pre: dict[float, float] = {}  # per load: the smallest IoU among the models' best designs
    for alpha in st["loads"]:
        label = _load_label(st, alpha)
        best = bests[alpha] = _judge_starts(res, st, where, label, alpha, runs, starts, design)
        smallest = _agreement_at(res, label, alpha, best, design)
        if smallest is not None:
            min_pre[alpha] = smallest
        if out is not None:
            res.figures.append(
                side_by_side(
                    Path(out) / f"initial_shapes_{alpha:.0f}x{_tag(scale)}.png",
                    starts,
                    best,
                    runs,
                    alpha,
                    f"{where}, {label}",
                ).name
            )
    top = max(st["loads"])
    _top_agreement(res, top, bests[top], min_pre, runs, design)
    if out is not None:
        res.figures.append(
            starts_png(
                Path(out) / f"initial_shapes_starts{_tag(scale)}.png",
                starts,
                f"the four starts, {where}",
            ).name
        )
    res.text += [f"### Method 2 runs ({where})", ""] + table(res.data, st["loads"]) + [""]
    res.seconds = time.perf_counter() - t0
    return res


def table(data: dict[str, Any], loads: list[float]) -> list[str]:
    """The study's Markdown table: per load and start, the best design's compliance, margins, and
    the run's steps, time and judging share; then each load's IoU matrix."""

    def num(x: Any, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    rows = [
        "| load | start | start voxels | best step | C [J] | margin HMPS | margin FEM-TL | steps "
        "| run [s] | judging | certificate [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for alpha in loads:
        for start in STARTS:
            d = data.get(f"{start}@{alpha:.0f}", {})
            share = d["judgement_s"] / d["run_s"] if d.get("run_s") else None
            rows.append(
                f"| {alpha:.0f}x | {start} | {d.get('start_design_voxels', '-')} | "
                f"{num(d.get('best_step'), 'd')} | {num(d.get('compliance'), '.4g')} | "
                f"{num(d.get('margin_hmps'), '.3f')} | {num(d.get('margin_fem'), '.3f')} | "
                f"{d.get('steps', '-')} | {num(d.get('run_s'), '.0f')} | {num(share, '.0%')} | "
                f"{num(d.get('certificate_s'), '.0f')} |"
            )
    for alpha in loads:
        m = data.get(f"iou@{alpha:.0f}")
        if not m or not m["starts"]:
            continue
        rows += [
            "",
            f"IoU of the best designs at {alpha:.0f}x (design voxels):",
            "",
            "| | " + " | ".join(m["starts"]) + " |",
            "|---" * (len(m["starts"]) + 1) + "|",
        ]
        rows += [
            f"| {a} | " + " | ".join(f"{v:.2f}" for v in row) + " |"
            for a, row in zip(m["starts"], m["matrix"])
        ]
    return rows


def _tag(scale: str) -> str:
    return {"half-3d": "", "full-3d": "_full"}.get(scale, f"_{scale}")


def _self_agreement(runs: list[CAIESO], design: np.ndarray) -> float:
    """The lowest, over ``runs``, of the median IoU between a run's best design and its other
    designs at the target that carry the load (how much a run's own designs differ)."""
    out = []
    for run in runs:
        b = io.load_design(run.run / "best.npz").solid
        vals = [
            iou(b, io.load_design(run.run / t["file"]).solid, design)
            for t in run.targets
            if t.get("stable") and t["step"] != run.best["step"]
        ]
        if vals:
            out.append(float(np.median(vals)))
    return min(out) if out else 1.0


def starts_png(path: Path, starts: dict[str, np.ndarray], title: str) -> Path:
    """The starts, each seen from the front (along z) and from above (along y)."""
    from optimize.pictures import plt, save_png, show_depth

    fig, axes = plt.subplots(2, len(starts), figsize=(2.6 * len(starts), 4.2), squeeze=False)
    for k, (name, solid) in enumerate(starts.items()):
        for row, along in ((0, 2), (1, 1)):
            ax = axes[row][k]
            show_depth(ax, solid, along)
            ax.set_axis_off()
        axes[0][k].set_title(name, fontsize=8)
    fig.suptitle(title + " (top: front view; bottom: from above; nearer voxels darker)", fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def side_by_side(
    path: Path,
    starts: dict[str, np.ndarray],
    best: dict[str, np.ndarray],
    runs: dict[tuple[str, float], CAIESO],
    alpha: float,
    title: str,
) -> Path:
    """Per start: the start and its best design at ``alpha`` (front view and from above)."""
    from optimize.pictures import plt, save_png, show_depth

    fig, axes = plt.subplots(4, len(starts), figsize=(2.6 * len(starts), 8.0), squeeze=False)
    for k, name in enumerate(starts):
        run = runs[(name, alpha)]
        for row, (solid, along) in enumerate(
            ((starts[name], 2), (starts[name], 1), (best.get(name), 2), (best.get(name), 1))
        ):
            ax = axes[row][k]
            ax.set_axis_off()
            if solid is not None:
                show_depth(ax, solid, along)
        axes[0][k].set_title(f"start: {name}", fontsize=8)
        what = (
            f"best: step {run.best['step']}, C {run.best['compliance']:.4g} J"
            if run.best is not None
            else (
                f"the 1-h budget ended at step {run.step}: none at the target yet"
                if budget_stopped(run)
                else "no design at the target carries it"
            )
        )
        if run.certificate is not None:
            what += f"\nmargin {run.certificate.margin:.3g}"
        axes[2][k].set_title(what, fontsize=7)
    fig.suptitle(
        title + " (rows: start front, start from above, best front, best from above)", fontsize=9
    )
    fig.tight_layout()
    return save_png(fig, path)


def shapes_png(path: Path, scale: float = 1.0, width: int = 6) -> Path:
    """The corner block's three pre-cut models at ``scale`` with a ``width`` pad
    (docs/conventions.md's picture)."""
    from voxel.shapes import BLOCK_SHAPES

    m = load_text(
        f'[model]\nproblem = "corner_block"\nscale = {scale:g}\nload_width = {width}\n',
        "<pre-cut shapes>",
    ).build_model()
    design = m.kind == DESIGN

    def share(f: Callable[[VoxelModel], np.ndarray]) -> float:  # per cent of the design voxels
        return 100.0 * np.count_nonzero(f(m) & design) / np.count_nonzero(design)

    starts = {
        f"{name} ({share(f):.1f} % of the design voxels)": f(m) for name, f in BLOCK_SHAPES.items()
    }
    return starts_png(Path(path), starts, f"the pre-cut models 1-3 of {m.name}")


# python -m validation.initial_shapes PNG: docs/conventions.md's picture of the shapes
if __name__ == "__main__":
    import sys

    print(shapes_png(Path(sys.argv[1] if len(sys.argv) > 1 else "precut_shapes.png")))
