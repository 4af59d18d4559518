"""The paper's finite-deformation cases, defined by its own ratios, and the load-pad rule.

The paper designs its clamped beam at 18 000x (Case 1) and 30 000x (Case 2) of 15 N, where its
small-deformation design snaps at 12 910x.  Our small design fails at ~4 300x (full scale),
and the knife-edge load crushes the St Venant-Kirchhoff voxels under it at ~6 100x whatever
the design, so the literal factors cannot be carried by any design on this model
(docs/optimize.md, "The point load's ceiling").  The verdicts are therefore on *analogue*
cases, the paper's ratios applied to our small design's judged failure load:

* Case 1: ``CASE1 = 18 000 / 12 910 = 1.394`` x the small design's failure;
* Case 2: ``CASE2 = 30 000 / 12 910 = 2.324`` x.

**The load-pad rule** (docs/conventions.md, "The paper's cases and the load pad"): the load
goes in through the narrowest pad (``load_width``, even, 0 = the paper's point load) whose
material stays sound at the largest load, i.e. the smallest principal stretch of the solid
model's voxels around the pad at Case 2's load (of the small design made *with that pad*) is
at least ``MIN_STRETCH`` = 0.8.  The solid model is where the pad is measured because the
crush is local: the solid quarter beam and the 1.6x design, point-loaded, both crush at
~6 000-6 200x (docs/optimize.md); the stretch in the certified design at its load is reported
beside it.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.ndimage

from voxel import io, untrusted
from voxel.config import load_text
from voxel.model import VoxelModel, voxels_touching

from optimize.driver import run_in_folder
from optimize.stability import PathVerdict, judge_path, min_jacobian, min_stretch

log = logging.getLogger(__name__)

#: The paper's load factors (of 15 N on the beam, 25 N on the block).
PAPER_SMALL_SNAP = 12910.0
PAPER_CASE1 = 18000.0
PAPER_CASE2 = 30000.0
#: The analogue cases: the paper's design loads over its small design's snap load.
CASE1 = PAPER_CASE1 / PAPER_SMALL_SNAP  # 1.394
CASE2 = PAPER_CASE2 / PAPER_SMALL_SNAP  # 2.324
#: The pad rule's floor on the smallest principal stretch around the pad.  St Venant-Kirchhoff
#: in uniaxial compression has the nominal stress P = E (lambda^3 - lambda) / 2, which peaks at
#: lambda = 1/sqrt(3) = 0.577 and falls beyond it; at 0.8 its tangent E (3 lambda^2 - 1) / 2 is
#: still 0.46 E (1 E at rest), and the point-loaded full beam that crushed had reached 0.51
#: (docs/optimize.md).
MIN_STRETCH = 0.8
#: Voxel layers around the pad's fixed-solid voxels that the rule looks at: the pad voxels and
#: the two layers that take its pressure into the design (the crushed voxels of the point
#: load and the tent were the load line's own and their neighbours).
PAD_LAYERS = 2
#: Pad widths tried, narrowest first (even; 0 = the paper's point load or tent).
WIDTHS = (0, 2, 4, 6, 8, 12, 16)

SMALL = """[solver]
backend = "hmps"
load_factor = 1.0
[optimizer]
preset = "paper"
volume_ratio = {volume}
removal_rate = 0.05
ca_rate = 0.05
filter_radius = 3.0
steps = 0
stop_on_repeat = false
"""
#: The small designs' target volumes: the paper's (beam 0.2 of the domain, block 0.05).
VOLUME = {"clamped_beam": 0.2, "corner_block": 0.05}

#: A finite-deformation CA-IESO run of a case (the paper's: lambda = lambda_CA = 0.01 for the
#: beam, from its small design; the block's 0.05, as its small-deformation stage).
CA_RUN = """[solver]
backend = "hmps"
load_factor = {alpha!r}
[optimizer]
preset = "paper"
volume_ratio = {volume}
removal_rate = {rate}
ca_rate = {rate}
filter_radius = 3.0
steps = {steps}
stop_on_repeat = false
update_rule = "{rule}"
"""
#: The CA-IESO rates of the finite-deformation runs (the paper's).
RATE = {"clamped_beam": 0.01, "corner_block": 0.05}


def case_text(
    problem: str, scale: float, width: int, alpha: float, steps: int, rule: str = "stability"
) -> str:
    """The configuration of a finite-deformation CA-IESO run of a case at load factor ``alpha``."""
    return model_text(problem, scale, width) + CA_RUN.format(
        alpha=float(alpha), volume=VOLUME[problem], rate=RATE[problem], steps=steps, rule=rule
    )


def model_text(problem: str, scale: float, width: int, edge: str = "top") -> str:
    """The ``[model]`` table of a case (the beam loaded on its ``edge``, by default the top one,
    as the paper's design snaps: see :mod:`validation.paper`)."""
    edge = f'load_edge = "{edge}"\n' if problem == "clamped_beam" else ""
    return f'[model]\nproblem = "{problem}"\nscale = {scale:g}\n{edge}load_width = {width}\n'


def pad_region(model: VoxelModel, layers: int = PAD_LAYERS) -> np.ndarray:
    """The voxels that touch a loaded node and ``layers`` voxel layers around them, bool (nx, ny,
    nz)."""
    touched = voxels_touching(np.any(model.loads != 0.0, axis=-1))
    return scipy.ndimage.binary_dilation(touched, iterations=layers) if layers else touched


#: The load path of the pad rule's solid-model solve (:func:`choose_pad`): Newton-Krylov from
#: each rung's state to the next, no FIRE.  From rest, a width whose material fails sends Newton
#: off the convex region and HMPS to FIRE, which on the full block (265 080 voxels at 30 000x,
#: the 4 x 4 pad) had not finished after 3.5 min of one thread at nice 19 beside another job;
#: along the ramp such a width stops at the rung where Newton gives up (non-convex: the
#: material under the pad past its St Venant-Kirchhoff limit), and a sound one converges at
#: every rung to the same equilibrium as from rest.
PAD_RAMP = (0.25, 0.5, 0.75, 1.0)


def pad_stretch(
    model: VoxelModel,
    load_factor: float,
    backend: Any = None,
    ramp: tuple[float, ...] | None = None,
) -> tuple[float, float, bool]:
    """Smallest principal stretch around the load pad of ``model`` at ``load_factor``.

    Parameters
    ----------
    model : VoxelModel
    load_factor : float
    backend : HMPSBackend, optional
    ramp : tuple of float, optional
        Load fractions, increasing, ending with 1 (e.g. :data:`PAD_RAMP`): Newton-Krylov without
        its FIRE fallback along them, each from the last state; the first that does not converge
        ends the path (the state returned is its last converged one).  None: one solve from rest.

    Returns
    -------
    stretch : float
        :func:`numerics.corners.min_stretch` over :func:`pad_region`.
    jacobian : float
        The smallest corner ``det F`` there (<= 0: inverted, the stretch means nothing).
    converged : bool
        Whether the static solve (HMPS Newton-Krylov) converged (along the ramp: at every rung).
    """
    from hmps import HMPSBackend

    hb = backend or HMPSBackend()
    if ramp is None:
        r = hb.solve(model, load_factor=load_factor)
        converged = bool(r.converged)
    else:
        r, converged = None, True
        for f in ramp:
            nxt = hb.solve(
                model, load_factor=f * load_factor, initial=r, relaxation="newton", fallback=False
            )
            if not nxt.converged:
                log.info(
                    "pad rule: Newton-Krylov did not converge at %.6g x (%s): the path ends there",
                    f * load_factor,
                    nxt.info.get("criterion"),
                )
                converged = False
                r = r if r is not None else nxt
                break
            r = nxt
    region = pad_region(model)
    return min_stretch(model, r.u, region), min_jacobian(model, r.u, region), converged


def small_design_job(problem: str, scale: float, width: int, folder: Path):  # noqa: ANN201
    """The :class:`validation.executor.RunJob` of :func:`small_design` (the same run, into
    ``folder``)."""
    from .executor import RunJob

    text = model_text(problem, scale, width) + SMALL.format(volume=VOLUME[problem])
    return RunJob(
        load_text(text, f"<small design {problem} {scale:g} pad {width}>"),
        Path(folder),
        ("optimize.driver.run_in_folder",),
        label=f"small design {problem} {scale:g} pad {width}",
    )


def small_design(
    problem: str, scale: float, width: int, folder: Path, resume: bool = True, ahead: bool = False
) -> VoxelModel:
    """The small-deformation design (HMPS IESO at load factor 1, the paper's volume) of a case
    model with pad ``width``, run in ``folder`` (reused when it holds the same finished run).

    ``ahead``: a study's plan asks (:mod:`validation.executor`): a run not finished in
    ``folder`` is not run here but raised as :class:`validation.executor.PendingRun`, for the
    plan's wave.
    """
    job = small_design_job(problem, scale, width, folder)
    if ahead:
        from .executor import PendingRun, finished

        if not finished(job):
            raise PendingRun(job)
    run = run_in_folder(job.config, job.folder, command=list(job.command), resume=resume or ahead)
    return run.model.with_solid(io.load_design(run.run / "best.npz").solid)


def failure_load(model: VoxelModel, guess: float, backend: Any = None) -> PathVerdict:
    """The judged (HMPS, perfect model) failure of ``model``: judged at ``guess``, doubled until
    it fails (at most 6 times); narrowed to the judgement's 2 %."""
    from hmps import HMPSBackend

    b = backend or HMPSBackend()
    top = float(guess)
    for _ in range(6):
        v = judge_path(b, model, top)
        if not v.stable:
            return v
        top *= 2.0
    raise RuntimeError(f"{model.name}: no failure found up to {top / 2:g}x")


def failure_guess(problem: str, scale: float) -> float:
    """A load factor ~1.5x above the small design's failure, from the measured ones (beam:
    quarter 960x, full 4 289x, i.e. ~ scale^1.1; block: an arbitrary 20 000x, doubled as needed)."""
    if problem == "clamped_beam":
        return 1.5 * 4300.0 * scale**1.1
    return 20000.0


@dataclass
class PadChoice:
    """What the pad rule measured and chose."""

    problem: str
    scale: float
    ratio: float | None  # the load as a multiple of the small design's failure; None: a given load
    width: int
    small_failure: float | None  # None when the rule was given its load (not judged)
    small_failure_kind: str
    load: float
    stretch: float
    jacobian: float
    tried: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """A JSON-able record."""
        return asdict(self)


def _rule_key(
    problem: str,
    scale: float,
    ratio: float,
    load: float | None,
    widths: tuple[int, ...],
    min_stretch_: float,
) -> dict[str, Any]:
    """What makes a pad choice the same rule's (kept beside it in ``choice.json``)."""
    return {
        "problem": problem,
        "scale": float(scale),
        "ratio": None if load is not None else float(ratio),
        "load": load,
        "widths": list(widths),
        "min_stretch": float(min_stretch_),
    }


def _saved_choice(path: Path, key: dict[str, Any]) -> PadChoice | None:
    """The choice kept in ``path`` if the same rule ``key`` made it; None otherwise (an
    unreadable file is logged)."""
    try:
        saved = untrusted.json_object(path, "pad choice", allow_nan=True)
        if {"load": None} | saved.get("rule", {}) == key:
            return PadChoice(**saved["choice"])
    except (OSError, ValueError, TypeError, KeyError):
        log.warning("%s: unreadable; the pad is chosen again", path)
    return None


def _measure_pad(
    problem: str,
    scale: float,
    w: int,
    folder: Path,
    ratio: float,
    load: float | None,
    judge: bool,
    resume: bool,
    ahead: bool,
) -> dict[str, Any] | None:
    """One width's row of the rule: the small design's judged failure (unless ``load`` is given
    and not judged), the load ``at`` it measures and the solid model's smallest stretch and det
    F there; None for a width the model refuses."""
    try:
        base = load_text(model_text(problem, scale, w), "<pad>").build_model()
    except ValueError as exc:  # a width the model refuses (wider than the span)
        log.info("pad %d refused by the model: %s", w, exc)
        return None
    failure, kind = None, "not judged"
    if judge or load is None:
        design = small_design(
            problem, scale, w, Path(folder) / f"small-pad{w}", resume=resume, ahead=ahead
        )
        v = failure_load(design, failure_guess(problem, scale))
        failure, kind = v.failure_factor, v.kind
    at = float(load) if load is not None else ratio * failure
    s, det, conv = pad_stretch(base, at, ramp=PAD_RAMP)
    rec = {
        "width": w,
        "small_failure": failure,
        "kind": kind,
        "load": at,
        "stretch": s,
        "jacobian": det,
        "converged": conv,
    }
    log.info(
        "pad %d: small design fails at %s (%s); solid model at %.6g x: smallest stretch %.3f, "
        "det F %.3f",
        w,
        failure,
        kind,
        at,
        s,
        det,
    )
    return rec


def choose_pad(
    problem: str,
    scale: float,
    folder: Path,
    ratio: float = CASE2,
    widths: tuple[int, ...] = WIDTHS,
    min_stretch_: float = MIN_STRETCH,
    resume: bool = True,
    load: float | None = None,
    judge: bool = True,
    ahead: bool = False,
) -> PadChoice:
    """The load-pad rule: the narrowest pad whose material stays sound at ``ratio`` x the small
    design's failure (that design made with the same pad), or at a given ``load``.

    For each width, narrowest first: the small design (:func:`small_design`, in
    ``folder/small-pad{w}``), its judged failure (:func:`failure_load`), and the smallest
    principal stretch around the pad of the *solid* model at ``ratio`` x that failure
    (:func:`pad_stretch`, along :data:`PAD_RAMP`); the first width at or above ``min_stretch_`` (and
    with no inverted corner) is chosen.  With ``load`` (and ``judge = False``) the stretch is
    measured at that load factor and no small design is made on the way (the 3D cases are the
    paper's own load factors).

    The choice is written to ``folder/choice.json``; with ``resume`` a choice there made by the
    same rule (problem, scale, ratio or load, widths, floor) is reused as it is, so that a
    resumed study gives its runs the very load factors they were started with.  ``ahead``
    (implies ``resume``): a study's plan asks; a small design not run yet is raised as
    :class:`validation.executor.PendingRun` instead of run (:func:`small_design`); the widths
    before it are measured again when the plan asks next (their runs are only reloaded).

    Raises
    ------
    RuntimeError
        No width in ``widths`` meets the rule.
    validation.executor.PendingRun
        With ``ahead``: the small design of the next width to measure has not run.
    """
    resume = resume or ahead
    path = Path(folder) / "choice.json"
    key = _rule_key(problem, scale, ratio, load, widths, min_stretch_)
    if resume and path.exists():
        saved = _saved_choice(path, key)
        if saved is not None:
            return saved
    tried = []
    for w in widths:
        rec = _measure_pad(problem, scale, w, folder, ratio, load, judge, resume, ahead)
        if rec is None:
            continue
        tried.append(rec)
        failure, kind, at = rec["small_failure"], rec["kind"], rec["load"]
        s, det = rec["stretch"], rec["jacobian"]
        if rec["converged"] and det > 0 and s >= min_stretch_:
            choice = PadChoice(
                problem,
                scale,
                None if load is not None else ratio,
                w,
                failure,
                kind,
                at,
                s,
                det,
                tried,
            )
            io.atomic_write_text(
                path, json.dumps({"rule": key, "choice": choice.as_dict()}, indent=1)
            )
            return choice
    raise RuntimeError(
        f"{problem} at scale {scale:g}: no pad in {widths} keeps the smallest stretch >= "
        f"{min_stretch_} at "
        + (f"{load:g}x" if load is not None else f"{ratio:.3f}x the small design's failure")
    )


def small_design_of(choice: PadChoice, folder: Path, ahead: bool = False) -> VoxelModel:
    """The small design the rule chose (reloaded from ``folder/small-pad{w}``; ``ahead``: see
    :func:`small_design`)."""
    return small_design(
        choice.problem,
        choice.scale,
        choice.width,
        Path(folder) / f"small-pad{choice.width}",
        resume=True,
        ahead=ahead,
    )


def block_load_scale(scale: float) -> float:
    """The factor on the paper's 3D load factors at model ``scale``: ``scale^2``.

    ``scale`` shrinks the block at a fixed voxel size l0 and the same 25 N, so the paper's
    10 000x on a half-size block would be 4x its nominal stress (load over area, ~ L^2) and 4x
    its buckling load (P_cr ~ E I / L^2 ~ L^2): the cases keep the paper's stress and its ratio
    to buckling at ``scale^2`` times its factors (half scale: 2 500x and 7 500x).  Measured
    at half scale with the literal factors (benchmarks/RESULTS.md): the small design fails at
    2 253x, so 10 000x there is 4.4x its failure and 30 000x 13x.
    """
    return float(scale) ** 2
