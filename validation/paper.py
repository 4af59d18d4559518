"""The paper's finite-deformation story, side by side with ours.

1. **The load pad** (:func:`validation.cases.choose_pad`): the narrowest pad whose material
   stays sound (smallest principal stretch >= 0.8) at Case 2's load; every beam model below
   carries its load through it, the small design included.
2. **The small design** (HMPS IESO, V_r 0.2, lambda 0.05, top load): its judged failure load,
   its HMPS snap and FEM limit (the paper's Fig. 5: 12 910x), and **where the paper's factor
   comes from** (:mod:`validation.protocol`): the design analysed (a) with the paper's protocol,
   (b) on its symmetric branch, (c) judged, (d) by FEM-TL, (e) with the paper's particle volumes.
3. **Case 1 / Case 2** (the paper's Fig. 4, 6): CA-IESO from the small design at 1.394x and
   2.324x its failure load (the paper's 18 000 / 12 910 and 30 000 / 12 910), lambda =
   lambda_CA = 0.01, every design judged, the best certified by HMPS and FEM-TL (a run whose
   first start ends with no carrying design at the target goes on from its second start, the
   load-to-support corridors: the first start's smallest carrying design is an info row); the
   literal 18 000x / 30 000x as info rows.
4. **Fig. 7**: the Case 1 design under Case 2's load (the paper: it snaps).
5. **3D** (``full-3d``, ``half-3d``; ``full-3d-case1`` / ``full-3d-case2``: the full block's Case 1
/ Case 2 alone): the corner block designed from the full domain at the paper's
   10 000x (Case 1) and 30 000x (Case 2), times ``scale^2`` on a smaller block
   (:func:`block_load_scale`: the same stress), through the pad the same rule picks for Case 2;
   the small-deformation design's failure load; the Case 1 design's failure load against the
   paper's 36 700x / 10 000x = 3.67 (Fig. 12).

The bottom-loaded small design (docs/formulation.md §6's default edge) is a tension V that does
not snap
(measured: no HMPS snap up to 30 000x, no FEM limit point) and is reported alongside: the paper's
design snaps, so its members are in compression, as the top-loaded arch's are.

**On an executor** (``hmps-validate paper --workers N``; :mod:`validation.executor`): the study's
runs depend on earlier ones, so :func:`plan` gives them in waves, each wave what the finished
folders allow now; the study then runs with ``resume`` and only reads them back (the serial
report, to the bit).  The dependencies: the beam's cases need the pad rule's choice (its small
designs are runs, one width after another) and the chosen small design's failure ``F``; Fig. 7
and the figures need the cases; the block's cases need only the block's pad (no run: the 3D
pad is measured at the paper's load).  So:

1. the bottom-loaded small design; the beam's first pad width's small design; the block's
   small design and both block cases (its pad measured in the planning process);
2. (while the pad rule refuses a width) the next width's small design;
3. the beam's Case 1 and Case 2 runs and the protocol section (a :class:`CallJob`: it needs
   only the small design and ``F``, and is the study's longest part after the runs).

The judged failure loads, certificates of Fig. 7, the snap-through comparisons and the figures
stay in the study (seconds to minutes each, after the waves).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from voxel import io, untrusted
from voxel.config import load_text
from voxel.model import VoxelModel

from optimize import runfolder as rf
from optimize.driver import CAIESO, run_in_folder
from optimize.stops import from_full_budget

from . import protocol
from .cases import (
    CASE1,
    CASE2,
    MIN_STRETCH,
    PAPER_CASE1,
    PAPER_CASE2,
    PAPER_SMALL_SNAP,
    SMALL,
    VOLUME,
    block_load_scale,
    case_text,
    choose_pad,
    failure_load,
    model_text,
    pad_stretch,
    small_design_job,
    small_design_of,
)
from .checks import StudyResult, at_least, at_most, certified_run, info
from .executor import CallJob, PendingRun, RunJob
from .snapthrough import compare

log = logging.getLogger(__name__)

#: The paper's numbers: the small beam design's snap (Fig. 5), the beam's cases, and the 3D
#: Case 1 design's snap (Fig. 12) at 10 000x / 30 000x of 25 N.
PAPER = {
    "beam_small_snap": PAPER_SMALL_SNAP,
    "beam_case1": PAPER_CASE1,
    "beam_case2": PAPER_CASE2,
    "block_case1": 10000.0,
    "block_case2": 30000.0,
    "block_case1_snap": 36700.0,
}
#: Per scale: the beam's scale and CA-IESO budget per case, the protocol's ladder (fractions of
#: the paper's 12 910x, see :data:`validation.protocol.LADDER`) and whether (e) runs; the
#: block's scale and CA-IESO budget.
SCALES: dict[str, dict[str, Any]] = {
    # smoke: the CI budget.  Case 1's first stable design at the target comes at step ~20 and
    # its best by step 38 (docs/optimize.md); Case 2's: see benchmarks/RESULTS.md
    "smoke": {
        "beam": 0.25,
        "steps": {"case1": 40, "case2": 40},
        "ladder": (0.25, 0.35, 0.5, 0.75),
        "uniform": False,
        "block": None,
    },
    "full": {
        "beam": 1.0,
        "steps": {"case1": 112, "case2": 112},
        "ladder": protocol.LADDER,
        "uniform": True,
        "block": 1.0,
        "block_steps": 50,
        "figure_tag": "_full",
    },
    "full-2d": {
        "beam": 1.0,
        "steps": {"case1": 112, "case2": 112},
        "ladder": protocol.LADDER,
        "uniform": True,
        "block": None,
    },
    # figure_tag: the block figures' file-name suffix, so that another scale's figures merged into
    # the same report folder do not overwrite these
    "full-3d": {"beam": None, "block": 1.0, "block_steps": 50, "figure_tag": "_full"},
    # the 3D block at half scale (48 x 15 x 48): sized for 2 cores
    "half-3d": {"beam": None, "block": 0.5, "block_steps": 50},
    # the full block's Case 1 alone: what 2 cores run in 3 hours at full scale (its run
    # 60-80 min, the study's certificates after it); Case 2 takes ~1.7x Case 1 at half scale
    "full-3d-case1": {
        "beam": None,
        "block": 1.0,
        "block_steps": 50,
        "block_cases": ("case1",),
        "figure_tag": "_full",
    },
    # ... and its Case 2 alone (30 000x: the first start to its stop, then the second start)
    "full-3d-case2": {
        "beam": None,
        "block": 1.0,
        "block_steps": 50,
        "block_cases": ("case2",),
        "figure_tag": "_full",
    },
}


#: The command a run folder of the study records.
COMMAND = ("hmps-validate", "paper")


def _job(
    text: str,
    folder: Path,
    initial: np.ndarray | None = None,
    stop_when: Any = None,
    label: str = "",
) -> RunJob:
    """One run of the study as the plan and the study both make it."""
    return RunJob(
        load_text(text, f"<paper {folder.name}>"),
        folder,
        COMMAND,
        initial,
        stop_when,
        label=label or folder.name,
    )


def _run(job: RunJob, resume: bool = False) -> CAIESO:
    return run_in_folder(
        job.config,
        job.folder,
        job.initial,
        list(job.command),
        resume=resume,
        stop_when=job.stop_when,
    )


def _bottom_job(s: float, base: Path) -> RunJob:
    """The bottom-loaded small design's run (the tension V)."""
    return _job(
        model_text("clamped_beam", s, 0, edge="bottom") + _small_run(),
        base / "beam-small-bottom",
        label="beam small design, bottom load",
    )


def _beam_case_job(
    cfg: dict[str, Any], base: Path, case: str, width: int, alpha: float, small: VoxelModel
) -> RunJob:
    """A beam case's run: CA-IESO from the small design at ``alpha`` (load factor)."""
    return _job(
        case_text("clamped_beam", cfg["beam"], width, alpha, cfg["steps"][case]),
        base / f"beam-{case}",
        initial=small.solid,
        label=f"beam {case} at {alpha:.5g}x",
    )


def _block_case_job(cfg: dict[str, Any], base: Path, case: str, width: int) -> tuple[RunJob, float]:
    """A block case's run (IESO from the full domain, then CA-IESO, the from-full budget) and its
    load factor."""
    alpha = block_load_scale(cfg["block"]) * PAPER[f"block_{case}"]
    job = _job(
        case_text("corner_block", cfg["block"], width, alpha, cfg["block_steps"]),
        base / f"block-{case}",
        stop_when=from_full_budget(cfg["block_steps"]),
        label=f"block {case} at {alpha:.0f}x",
    )
    return job, alpha


def _block_pad(cfg: dict[str, Any], base: Path, resume: bool):  # noqa: ANN202
    """The block's pad, for Case 2's load (the 3D cases are the paper's own factors at full scale:
    the solid block with a 4 x 4 pad carries 10 000x at a stretch of 0.94, docs/fem.md)."""
    f = block_load_scale(cfg["block"])
    return choose_pad(
        "corner_block",
        cfg["block"],
        base / "block-pad",
        load=f * PAPER["block_case2"],
        widths=(4, 6, 8, 10, 12),
        resume=resume,
        judge=False,
    )


def plan(scale: str = "smoke", out: Path | None = None) -> list:
    """The study's next wave of runs at ``scale`` (:mod:`validation.executor`, waves): what can
    run now, given what is finished under ``out/paper`` (the module docstring lists the waves).

    Returns
    -------
    list of RunJob and CallJob
        The runs the finished folders allow (finished ones included: the executor skips them);
        the protocol section while ``protocol.json`` does not hold it.  Empty without ``out``.
    """
    if out is None:
        return []
    cfg = SCALES[scale]
    base = Path(out) / "paper"
    jobs: list = []
    if cfg.get("beam") is not None:
        s = cfg["beam"]
        jobs.append(_bottom_job(s, base))
        try:
            pad = choose_pad("clamped_beam", s, base / "pad", ratio=CASE2, ahead=True)
        except PendingRun as p:  # the rule needs this small design next
            jobs.append(p.job)
        else:
            small = small_design_of(pad, base / "pad", ahead=True)
            F = pad.small_failure
            jobs += [
                _beam_case_job(cfg, base, case, pad.width, ratio * F, small)
                for case, ratio in (("case1", CASE1), ("case2", CASE2))
            ]
            if _saved_protocol(small, s, cfg, F, base / "protocol.json") is None:
                jobs.append(
                    CallJob(
                        _protocol,
                        (small, s, cfg, F, base / "protocol.json", True),
                        base / "protocol.json",
                        label="the protocol section (a)-(e)",
                    )
                )
    if cfg.get("block") is not None:
        pad = _block_pad(cfg, base, True)
        jobs.append(
            small_design_job(
                "corner_block",
                cfg["block"],
                pad.width,
                base / "block-pad" / f"small-pad{pad.width}",
            )
        )
        jobs += [
            _block_case_job(cfg, base, case, pad.width)[0]
            for case in cfg.get("block_cases", ("case1", "case2"))
        ]
    return jobs


def paper_study(scale: str = "smoke", out: Path | None = None, resume: bool = False) -> StudyResult:
    """Reproduce the paper's finite-deformation statements at ``scale`` (``resume``: reuse the
    run folders and pad choices of the same runs under ``out/paper``)."""
    t0 = time.perf_counter()
    res = StudyResult("paper")
    cfg = SCALES[scale]
    base = Path(out) / "paper" if out is not None else Path(tempfile.mkdtemp(prefix="paper-"))
    if cfg.get("beam") is not None:
        _beam(cfg, base, res, out, resume)
    if cfg.get("block") is not None:
        _block(cfg, base, res, out, resume)
    res.seconds = time.perf_counter() - t0
    return res


# -- the beam ---------------------------------------------------------------------------------
def _beam_pad(cfg: dict[str, Any], base: Path, res: StudyResult, resume: bool):  # noqa: ANN202
    """The beam's load pad for Case 2's load, with the pad rule's checks (the chosen and the
    refused widths)."""
    s = cfg["beam"]
    t = time.perf_counter()
    pad = choose_pad("clamped_beam", s, base / "pad", ratio=CASE2, resume=resume)
    res.data["pad"] = pad.as_dict() | {"seconds": time.perf_counter() - t}
    res.checks.append(
        at_least(
            res.name,
            f"pad rule: smallest principal stretch around the load pad ({pad.width} voxels) of "
            f"the solid beam at Case 2's {pad.load:.5g}x",
            pad.stretch,
            MIN_STRETCH,
            "the material under the load stays on its stiffening side (SVK peaks at 1/sqrt 3 = "
            "0.577); docs/conventions.md",
        )
    )
    for tr in pad.tried[:-1]:
        res.checks.append(
            info(
                res.name,
                f"pad rule: pad {tr['width']} refused: smallest stretch at {tr['load']:.5g}x (det "
                f"F {tr['jacobian']:.3f})",
                tr["stretch"],
                MIN_STRETCH,
                "below the rule's floor",
            )
        )
    return pad


def _beam_small(
    cfg: dict[str, Any],
    base: Path,
    res: StudyResult,
    out: Path | None,
    resume: bool,
    pad,  # noqa: ANN001
    where: str,
) -> tuple[VoxelModel, float]:
    """The small design and its judged failure load factor ``F``; the snap comparisons of the
    bottom-loaded design and of the small design."""
    s = cfg["beam"]
    small = small_design_of(pad, base / "pad")
    F = pad.small_failure
    res.checks.append(
        info(
            res.name,
            f"{where} small design: judged failure load factor ({pad.small_failure_kind}) vs the "
            "paper's snap",
            F,
            PAPER["beam_small_snap"],
            "the paper's Fig. 5; where the factor of 3 comes from: the protocol rows below",
        )
    )
    # the bottom-loaded design, a tension V: does it snap in the paper's range?
    bottom = _run(_bottom_job(s, base), resume=resume)
    mb = bottom.model.with_solid(io.load_design(bottom.run / "best.npz").solid)
    res.data["beam_small_bottom"] = compare(
        mb,
        "beam_small_design_bottom_load",
        res,
        out,
        start=1000.0 * s,
        max_factor=PAPER["beam_case2"],
    )
    # the top-loaded small design: HMPS snap (imperfect) against the FEM limit of the branch taken
    res.data["beam_small"] = compare(
        small, "beam_small_design_top_load", res, out, start=0.25 * F, max_factor=3.0 * F
    )
    return small, F


def _beam_protocol(
    cfg: dict[str, Any],
    base: Path,
    res: StudyResult,
    resume: bool,
    small: VoxelModel,
    F: float,
    where: str,
) -> None:
    """Where the paper's 12 910x comes from: the protocol section, its table and checks."""
    s = cfg["beam"]
    acc = _protocol(small, s, cfg, F, base / "protocol.json", resume)
    res.data["protocol"] = acc
    res.text += (
        [f"### Where the paper's 12 910x comes from ({where}, the small design)", ""]
        + protocol.table(acc)
        + [""]
    )
    for k, v in acc["summary"].items():
        if v["failure"] is not None:
            res.checks.append(
                info(
                    res.name,
                    f"protocol {k}: failure load factor vs the paper's 12 910x"
                    + ("" if s == 1.0 else f" x {s:g}^1.1"),
                    v["failure"],
                    acc["paper_scaled"],
                    "near: within 10 %"
                    if v["near"]
                    else (
                        "the paper's own protocol and volumes land nearest; "
                        "docs/validation/README.md"
                    ),
                )
            )


def _beam_literal(res: StudyResult, s: float, pad, F: float) -> None:  # noqa: ANN001
    """The literal factors: what the pad's material does at the paper's own loads (full scale
    only)."""
    for key, lit in (("case1", PAPER["beam_case1"]), ("case2", PAPER["beam_case2"])):
        if s == 1.0:
            st, det, _ = pad_stretch(
                load_text(model_text("clamped_beam", s, pad.width), "<pad>").build_model(), lit
            )
            res.checks.append(
                info(
                    res.name,
                    f"literal {key} {lit:.0f}x = {lit / F:.3f}x our small design's failure (the "
                    f"paper's {lit / PAPER_SMALL_SNAP:.3f}x): smallest stretch around the pad of "
                    f"the solid beam (det F {det:.3f})",
                    st,
                    MIN_STRETCH,
                    "the literal factor on our model: the ratio is what carries over",
                )
            )


def _beam_cases(
    cfg: dict[str, Any],
    base: Path,
    res: StudyResult,
    resume: bool,
    pad,  # noqa: ANN001
    small: VoxelModel,
    F: float,
    where: str,
) -> dict[str, tuple[CAIESO, float]]:
    """Case 1 and Case 2: CA-IESO from the small design, judged, certified; their runs and load
    factors by case."""
    runs = {}
    for case, ratio in (("case1", CASE1), ("case2", CASE2)):
        alpha = ratio * F
        run = _run(_beam_case_job(cfg, base, case, pad.width, alpha, small), resume=resume)
        runs[case] = (run, alpha)
        certified_run(
            res,
            f"{where} {case} ({ratio:.3f}x = {alpha:.5g}x), CA-IESO {cfg['steps'][case]} steps",
            run,
            alpha,
            f"beam_{case}",
        )
        if run.best is not None:
            d = run.model.with_solid(io.load_design(run.run / "best.npz").solid)
            st, det, _ = pad_stretch(d, alpha)
            res.data[f"beam_{case}"] |= {"pad_stretch": st, "pad_det_F": det}
            res.checks.append(
                info(
                    res.name,
                    f"{case} best design at its load: smallest stretch around the pad (det F "
                    f"{det:.3f})",
                    st,
                    MIN_STRETCH,
                    "the pad rule measured on the solid beam; here on the design",
                )
            )
    return runs


def _beam_fig7(
    base: Path, res: StudyResult, out: Path | None, runs: dict[str, tuple[CAIESO, float]]
) -> None:
    """Fig. 7: the Case 1 design under Case 2's load (the paper: it snaps)."""
    r1, a1 = runs["case1"]
    a2 = runs["case2"][1]
    if r1.best is not None:
        from optimize.certify import certify

        d1 = r1.model.with_solid(io.load_design(r1.run / "best.npz").solid)
        c = certify(
            d1,
            a2,
            name="case 1 design at case 2's load",
            out=base / "beam-case1-at-case2",
            max_ratio=1.0,
        )
        res.data["fig7"] = {
            "load_factor": a2,
            "margin": c.margin,
            "margin_hmps": c.margin_hmps,
            "margin_fem": c.margin_fem,
            "case1_margin_x_alpha": (r1.certificate.margin * a1) if r1.certificate else None,
        }
        res.checks.append(
            at_most(
                res.name,
                f"Fig. 7: the case 1 design under case 2's {a2:.5g}x: certified failure / that "
                "load (the paper: it snaps)",
                c.margin,
                1.0,
                "a design evolved at 1.394x fails before 2.324x: the two loads need two designs",
            )
        )
        if out is not None:
            shutil.copyfile(
                base / "beam-case1-at-case2" / "certificate.png",
                Path(out) / "paper_fig7_case1_at_case2.png",
            )
            res.figures.append("paper_fig7_case1_at_case2.png")


def _beam_figures(res: StudyResult, out: Path, runs: dict[str, tuple[CAIESO, float]]) -> None:
    """Fig. 4 (the evolution along Case 1) and Fig. 6 (the designs, deformed)."""
    r1, a1 = runs["case1"]
    if r1.targets:
        res.figures.append(
            _strip(
                r1,
                Path(out) / "paper_fig4_evolution_case1.png",
                f"Fig. 4: evolution along case 1 ({a1:.5g}x)",
            ).name
        )
    done = {k: v for k, v in runs.items() if v[0].best is not None}
    if done:
        res.figures.append(_deformed(done, Path(out) / "paper_fig6_designs_deformed.png").name)


def _beam(
    cfg: dict[str, Any], base: Path, res: StudyResult, out: Path | None, resume: bool
) -> None:
    """The beam's part of the study: the pad, the small design, the protocol section, the
    literal factors, Cases 1 and 2 and their figures."""
    pad = _beam_pad(cfg, base, res, resume)
    s = cfg["beam"]
    where = f"beam (scale {s:g}, top load, pad {pad.width})"
    small, F = _beam_small(cfg, base, res, out, resume, pad, where)
    # where the paper's 12 910x comes from
    _beam_protocol(cfg, base, res, resume, small, F, where)
    # the literal factors: what the pad's material does at the paper's own loads
    _beam_literal(res, s, pad, F)
    # Case 1 and Case 2: CA-IESO from the small design, judged, certified
    runs = _beam_cases(cfg, base, res, resume, pad, small, F, where)
    # Fig. 7: the Case 1 design under Case 2's load (the paper: it snaps)
    _beam_fig7(base, res, out, runs)
    if out is not None:
        _beam_figures(res, out, runs)


def _protocol(
    small: VoxelModel, s: float, cfg: dict[str, Any], F: float, path: Path, resume: bool
) -> dict[str, Any]:
    """:func:`validation.protocol.account` of the small design, kept in ``path`` (with ``resume`` a
    record there of the same design, ladder and (e) is reused: the paper protocol's 10 000-step
    solves are the study's longest part after the CA-IESO runs)."""

    if resume:
        saved = _saved_protocol(small, s, cfg, F, path)
        if saved is not None:
            return saved
    key = _protocol_key(small, s, cfg, F)
    t = time.perf_counter()
    acc = protocol.account(small, s, fractions=cfg["ladder"], uniform=cfg["uniform"], judged=F)
    acc["seconds"] = time.perf_counter() - t
    io.atomic_write_json(path, {"key": key, "account": acc})
    return acc


def _protocol_key(small: VoxelModel, s: float, cfg: dict[str, Any], F: float) -> dict[str, Any]:
    """What a saved protocol section was computed from (the design, scale, ladder, (e), ``F``)."""
    from optimize.driver import design_hash

    return {
        "design": design_hash(small.solid),
        "scale": s,
        "ladder": list(cfg["ladder"]),
        "uniform": cfg["uniform"],
        "judged": F,
    }


def _saved_protocol(
    small: VoxelModel, s: float, cfg: dict[str, Any], F: float, path: Path
) -> dict[str, Any] | None:
    """The protocol section kept in ``path`` for this design and settings, or None."""

    if not path.exists():
        return None
    try:
        saved = untrusted.json_object(path, "study cache", allow_nan=True)
    except (OSError, ValueError):
        log.warning("%s: unreadable; the protocol section runs again", path)
        return None
    return saved.get("account") if saved.get("key") == _protocol_key(small, s, cfg, F) else None


def _small_run() -> str:
    """The small-deformation stage's run tables (HMPS IESO at 1x, the paper's V_r 0.2, lambda
    0.05)."""
    return SMALL.format(volume=VOLUME["clamped_beam"])


# -- the block ---------------------------------------------------------------------------------
def _block_setup(cfg: dict[str, Any], base: Path, res: StudyResult, resume: bool):  # noqa: ANN202
    """The block's pad (with the pad rule's check) and its small design's judged failure load;
    the pad and the report's name of the model."""
    s = cfg["block"]
    f = block_load_scale(s)
    t = time.perf_counter()
    pad = _block_pad(cfg, base, resume)
    res.data["block_pad"] = pad.as_dict() | {"seconds": time.perf_counter() - t, "load_scale": f}
    where = f"corner block (scale {s:g}, pad {pad.width})"
    res.checks.append(
        at_least(
            res.name,
            f"3D pad rule: smallest principal stretch around the {pad.width} x {pad.width} pad of "
            f"the solid block at Case 2's {f * PAPER['block_case2']:.0f}x",
            pad.stretch,
            MIN_STRETCH,
            "the same rule as the beam's, at the paper's largest 3D load",
        )
    )
    small = small_design_of(pad, base / "block-pad")
    t = time.perf_counter()
    v = failure_load(small, f * PAPER["block_case1"])
    res.data["block_small"] = {
        "failure": v.failure_factor,
        "kind": v.kind,
        "seconds": time.perf_counter() - t,
    }
    res.checks.append(
        info(
            res.name,
            f"{where} small-deformation design: judged failure load factor ({v.kind})",
            v.failure_factor,
            f * PAPER["block_case1"],
            "the paper gives none; beside its Case 1 load",
        )
    )
    return pad, where


def _block_design_figure(
    res: StudyResult,
    out: Path,
    run: CAIESO,
    case: str,
    alpha: float,
    where: str,
    tag: str,
    done: dict[str, tuple[VoxelModel, float]],
) -> None:
    """Fig. 11's picture of ``case``'s best design (or, where no design at the target carries
    the load, the smallest that does), added to ``done`` for the deformed picture."""
    from optimize.pictures import design_png

    if run.best is not None:
        solid, what_ = (
            io.load_design(run.run / "best.npz").solid,
            f"C = {run.best['compliance']:.4g} J",
        )
    # no design at the target carries it: the smallest that does
    elif res.data[f"block_{case}"].get("smallest_stable_step") is not None:
        k = res.data[f"block_{case}"]["smallest_stable_step"]
        solid, what_ = (
            _solid_of_step(run, k),
            f"no design at the target carries it; the smallest that does (step {k}, V "
            f"{res.data[f'block_{case}']['smallest_stable_volume']:.4f})",
        )
    else:
        solid = None
    if solid is not None:
        res.figures.append(
            design_png(
                Path(out) / f"paper_fig11_block_{case}{tag}.png",
                solid,
                None,
                f"Fig. 11: {where}, {case} at {alpha:.0f}x, {what_}",
            ).name
        )
        done[f"{case}" + ("" if run.best is not None else " (smallest stable)")] = (
            run.model.with_solid(solid),
            alpha,
        )


def _block_case1_failure(res: StudyResult, run: CAIESO, alpha: float, where: str) -> None:
    """Fig. 12: where the Case 1 design fails, beside its design load ``alpha``."""
    d = run.model.with_solid(io.load_design(run.run / "best.npz").solid)
    t = time.perf_counter()
    f1 = failure_load(d, 2.0 * alpha)
    res.data["block_case1"] |= {
        "failure": f1.failure_factor,
        "failure_kind": f1.kind,
        "failure_s": time.perf_counter() - t,
    }
    res.checks.append(
        info(
            res.name,
            f"{where} case 1 design: judged failure / its design load (the paper's Fig. "
            "12: 36 700x / 10 000x = 3.67)",
            f1.failure_factor / alpha,
            PAPER["block_case1_snap"] / PAPER["block_case1"],
            "the paper: 3D designs carry far more than their design load",
        )
    )


def _block(
    cfg: dict[str, Any], base: Path, res: StudyResult, out: Path | None, resume: bool
) -> None:
    """The corner block's part of the study: the pad, the small design's failure load, the
    cases this scale runs (certified) and their figures."""
    s = cfg["block"]
    f = block_load_scale(s)
    pad, where = _block_setup(cfg, base, res, resume)
    done: dict[str, tuple[VoxelModel, float]] = {}
    tag = cfg.get("figure_tag", "")
    cases = cfg.get("block_cases", ("case1", "case2"))
    for case in ("case1", "case2"):
        if case not in cases:
            runs = " and ".join(c.replace("case", "Case ") for c in cases)
            res.data[f"block_{case}"] = {
                "not_run": f"this scale runs {runs} only (scale full-3d runs both)"
            }
    for case in cases:
        job, alpha = _block_case_job(cfg, base, case, pad.width)
        run = _run(job, resume=resume)
        label = f"{alpha:.0f}x" + (
            f" (the paper's {PAPER[f'block_{case}']:.0f}x x {s:g}^2)" if f != 1.0 else ""
        )
        certified_run(
            res,
            f"{where} {case} at {label} (IESO from the full domain, {cfg['block_steps']} CA-IESO "
            "steps)",
            run,
            alpha,
            f"block_{case}",
        )
        if out is not None:
            _block_design_figure(res, out, run, case, alpha, where, tag, done)
        if out is not None and case == "case1":
            res.figures.append(
                _strip3d(
                    run,
                    Path(out) / f"paper_fig10_block_evolution_case1{tag}.png",
                    f"Fig. 10: {where}, case 1 at {alpha:.0f}x",
                ).name
            )
        if case == "case1" and run.best is not None:  # Fig. 12: where the Case 1 design fails
            _block_case1_failure(res, run, alpha, where)
    if out is not None and done:
        # a scale with Case 2 alone names its picture apart (the Case 1 scale's is in the same
        # report)
        part = "" if "case1" in cases else "_" + "_".join(cases)
        res.figures.append(
            _deformed3d(done, Path(out) / f"paper_fig11_block_deformed{part}{tag}.png").name
        )


# -- figures ------------------------------------------------------------------------------------
def _strip(run: CAIESO, path: Path, title: str, n: int = 5) -> Path:
    """A few designs at the target along ``run`` (the first, evenly spaced ones, the best)."""
    from optimize.pictures import plt, save_png

    targets = run.targets
    pick = sorted(
        {targets[round(k * (len(targets) - 1) / max(n - 2, 1))]["step"] for k in range(n - 1)}
        | ({run.best["step"]} if run.best else set())
    )
    by_step = {t["step"]: t for t in targets}
    fig, axes = plt.subplots(1, len(pick), figsize=(2.6 * len(pick), 1.4), squeeze=False)
    for ax, step in zip(axes[0], pick):
        t = by_step[step]
        solid = io.load_design(run.run / t["file"]).solid
        ax.imshow(
            np.where(solid.any(axis=2), 1.0, np.nan).T,
            origin="lower",
            cmap="Greys",
            vmin=0.0,
            vmax=1.0,
            interpolation="nearest",
        )
        mark = " best" if run.best and step == run.best["step"] else ""
        ax.set_title(
            f"step {step}{mark}, "
            + ("stable" if t.get("stable") else f"fails {t.get('failure_load_factor') or 0:.4g}x"),
            fontsize=7,
        )
        ax.set_axis_off()
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def _deformed(runs: dict[str, tuple[CAIESO, float]], path: Path) -> Path:
    """Each best design and its HMPS equilibrium at its load, drawn at true scale (Fig. 6)."""
    from matplotlib.collections import PolyCollection

    from hmps import HMPSBackend

    from optimize.pictures import plt, save_png

    fig, axes = plt.subplots(len(runs), 2, figsize=(10, 2.2 * len(runs)), squeeze=False)
    for row, (case, (run, alpha)) in zip(axes, runs.items()):
        m = run.model.with_solid(io.load_design(run.run / "best.npz").solid)
        r = HMPSBackend().solve(m, load_factor=alpha)
        for ax, scale_u, label in (
            (row[0], 0.0, "design"),
            (row[1], 1.0, f"deformed at {alpha:.5g}x (true scale)"),
        ):
            ax.add_collection(
                PolyCollection(_quads(m, r.u * scale_u), facecolor="0.35", edgecolor="none")
            )
            ax.autoscale_view()
            ax.set_aspect("equal")
            ax.set_axis_off()
            ax.set_title(f"{case}: {label}", fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)


def _solid_of_step(run: CAIESO, step: int) -> np.ndarray:
    """The design of ``step`` of a run (:func:`optimize.runfolder.design_of_step`)."""
    return rf.design_of_step(run.run, step, run.model)


def _strip3d(run: CAIESO, path: Path, title: str, n: int = 6) -> Path:
    """The 3D run's removal process (the paper's Fig. 10): designs evenly spaced from the full
    domain to the first at the target, and the best, each seen from the front (along z) and
    from above (along y), nearer voxels darker."""
    from optimize.pictures import plt, save_png, show_depth

    rows = rf.read_history(run.run / "history.csv")
    first = next((int(r["step"]) for r in rows if r["at_target"] == "True"), int(rows[-1]["step"]))
    pick = sorted(
        {round(k * first / max(n - 2, 1)) for k in range(n - 1)}
        | ({int(run.best["step"])} if run.best else set())
    )
    by = {int(r["step"]): r for r in rows}
    fig, axes = plt.subplots(2, len(pick), figsize=(2.3 * len(pick), 4.4), squeeze=False)
    for k, step in enumerate(pick):
        solid = _solid_of_step(run, step)
        r = by[step]
        for row, along in ((0, 2), (1, 1)):
            ax = axes[row][k]
            show_depth(ax, solid, along)
            ax.set_axis_off()
        mark = " best" if run.best and step == run.best["step"] else ""
        state = (
            "stable"
            if r.get("stable") == "True"
            else f"fails {float(r.get('failure_load_factor') or 0):.5g}x"
        )
        axes[0][k].set_title(
            f"step {step}{mark}, V {float(r['volume_ratio']):.3f}\n{state}", fontsize=7
        )
    fig.suptitle(title + " (top row: front view; bottom: from above)", fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def _deformed3d(designs: dict[str, tuple[VoxelModel, float]], path: Path) -> Path:
    """Each 3D design and its HMPS equilibrium at its load (the paper's Fig. 11): the voxel
    centres seen from the front, undeformed and displaced at true scale, coloured by depth."""
    from hmps import HMPSBackend

    from optimize.pictures import plt, save_png

    fig, axes = plt.subplots(len(designs), 2, figsize=(9, 3.6 * len(designs)), squeeze=False)
    for row, (case, (m, alpha)) in zip(axes, designs.items()):
        r = HMPSBackend().solve(m, load_factor=alpha)
        ix, iy, iz = np.nonzero(m.solid)
        corners = [(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)]
        # each voxel's mean corner displacement [m]
        u = np.mean([r.u[ix + a, iy + b, iz + c] for a, b, c in corners], axis=0)
        centre = (np.stack([ix, iy, iz], axis=1) + 0.5) * m.l0
        sag = -float(u[:, 1].min()) * 1e3
        for ax, scale_u, label in (
            (row[0], 0.0, "design"),
            (row[1], 1.0, f"deformed at {alpha:.5g}x (true scale; largest sag {sag:.2f} mm)"),
        ):
            x = 1e3 * (centre + scale_u * u)
            order = np.argsort(-x[:, 2])  # far voxels first, near ones drawn over them
            # a marker of about one voxel (1 mm is ~7 points on these axes)
            pts = ax.scatter(
                x[order, 0],
                x[order, 1],
                c=x[order, 2],
                cmap="viridis",
                s=14.0,
                marker="s",
                linewidths=0,
            )
            fig.colorbar(pts, ax=ax, shrink=0.7, label="z [mm] (depth)")
            ax.set_aspect("equal")
            ax.set_xlabel("x [mm]")
            ax.set_ylabel("y [mm]")
            ax.set_title(f"{case}: {label}", fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)


def _quads(model: VoxelModel, u: np.ndarray) -> np.ndarray:
    """The solid voxels of a plane model's front face (z = 0) as quads of displaced nodes [mm], (n,
    4, 2)."""
    ix, iy = np.nonzero(model.solid[:, :, 0])
    x = (
        np.stack(
            np.meshgrid(
                np.arange(model.shape[0] + 1), np.arange(model.shape[1] + 1), indexing="ij"
            ),
            axis=-1,
        )
        * model.l0
        + u[:, :, 0, :2]
    )
    corners = [(0, 0), (1, 0), (1, 1), (0, 1)]
    return 1e3 * np.stack([x[ix + a, iy + b] for a, b in corners], axis=1)
