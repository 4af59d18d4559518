"""Snap-through loads: HMPS load ramping (FORMULATION §5) against the FEM arc-length limit point.

HMPS has no arc-length control: the load factor is ramped, each solve warm-started from the
previous equilibrium.  Beyond the limit point no nearby equilibrium exists and the
relaxation falls onto a remote branch: the load-point displacement jumps far beyond the
increment extrapolated from the last two equilibria (:data:`JUMP` times it), or the step's
secant stiffness falls below :data:`SOFT` of the initial stiffness (a limit crossed after a
gradual softening, where the extrapolation already predicts a large increment), in both
cases by more than :data:`REMOTE` of the displacement; or the solve does not settle.  The
snap factor is bisected between the last stable and the first snapped load to 1 %, and the
snap confirmed by a solve from the state 1 % below.

A perfectly symmetric model stays symmetric under explicit relaxation, past a bifurcation
onto the unstable symmetric branch, so :func:`compare` gives both backends the model with a
small load in the FEM buckling mode (:func:`fem_reference.imperfect_model`), and the FEM
side follows the bifurcated branch (:func:`fem_reference.buckled_limit_load`).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fem_reference import buckled_limit_load, imperfect_model
from hmps import HMPSBackend
from voxel.model import VoxelModel
from voxel.problems import arch
from voxel.response import Response

from .checks import StudyResult, info, rel

logger = logging.getLogger(__name__)

#: A load-point displacement increment this many times the extrapolated one is a snap: the
#: stable branch near a limit softens by a factor of a few at most within one ramp step of
#: 10 %, while a snap multiplies the displacement by far more (measured on the arch: 8-20x).
JUMP = 5.0
#: ... and a snap lands on a remote branch: the jump must also exceed this fraction of the
#: load-point displacement.  A kink of the path (a stable bifurcation: the quarter-size
#: clamped-beam design's branch is ~5x softer) moves it ~5 % in a 1 % load step; a snap
#: moves it further (measured: arches 2.2x and 3.1x itself, the top-loaded beam design 27x,
#: the 3D block design 0.12 onto a plateau; ``SnapResult.jump`` reports each).
REMOTE = 0.1
#: ... or a step whose secant stiffness (load factor over load-point displacement) is below
#: this fraction of the initial one (the linear probe's) is a snap: the structure has lost its
#: stiffness, at a limit point or onto a plateau.  Measured (secant / initial): the 3D 10 000x
#: corner-block design softens gradually (0.18 and 0.17 on the ramp steps to 14 421x and
#: 15 863x), so the steps across its limit never reached 5x the extrapolated increment (the
#: ramp of the jump test alone crept on to 42 mm at 19 700x); the stable states below 0.05
#: (arches 0.026-0.047, block 0.028-0.041) all lie within 1 % of the snap load and move under
#: REMOTE; the quarter-size clamped-beam design's stable post-bifurcation branch is 0.18.
SOFT = 0.05


def load_point(model: VoxelModel, r: Response) -> float:
    """Load-weighted displacement along the loads, ``q . u / sum |q|`` [m]."""
    return float((model.loads * r.u).sum() / np.abs(model.loads).sum())


@dataclass
class SnapResult:
    """HMPS snap-through factor and the ramp that found it."""

    factor: float | None  # midpoint of the final bracket, None if no snap up to max_factor
    bracket: tuple[float, float] | None
    curve: list[tuple[float, float]] = field(default_factory=list)  # (load factor, load-point displacement) of stable states
    solves: int = 0
    jump: float | None = None  # load-point displacement jump of the confirming solve / that of the last stable state (inf: no convergence)


def hmps_snap_factor(
    model: VoxelModel,
    start: float,
    max_factor: float,
    growth: float = 1.1,
    rel_tol: float = 0.01,
    backend: HMPSBackend | None = None,
    reference: VoxelModel | None = None,
) -> SnapResult:
    """Ramp the load by ``growth`` from ``start`` until a snap, then bisect the bracket to ``rel_tol``.

    Parameters
    ----------
    model : VoxelModel
    start, max_factor : float
        First and largest load factors of the ramp.
    growth : float
        Ratio between ramp steps (10 %).
    rel_tol : float
        Relative width of the final bracket (1 %).
    backend : HMPSBackend, optional
        Default: residual tolerance 1e-5, which fixes the load-point displacement to ~1e-4
        of itself: ample to tell a snap (a jump of JUMP = 5x the extrapolated increment) from
        the stable branch; 1e-6 made the full-size beam's ramp to 2e5x take over 30 min.
    reference : VoxelModel, optional
        The model whose loads define the load-point displacement (default ``model``): the
        perfect model when ``model`` is its imperfect version.
    """
    ref = model if reference is None else reference
    hb = backend or HMPSBackend(tol=1e-5, max_steps=200_000)
    curve: list[tuple[float, float]] = [(0.0, 0.0)]
    states: list[Response | None] = [None]
    solves = 0
    jump = 0.0

    def snapped(a: float, r: Response) -> bool:
        nonlocal jump
        if not r.converged:
            jump = float("inf")
            return True
        d = load_point(ref, r)
        (a1, d1), (a0, d0) = curve[-1], curve[-2]
        predicted = (d1 - d0) / (a1 - a0) * (a - a1)
        jump = (d - d1) / max(abs(d1), 1e-30)
        initial = curve[1][0] / curve[1][1] if len(curve) > 1 and curve[1][1] > 0 else math.inf  # the linear probe's stiffness
        jumped = d - d1 > JUMP * max(predicted, 1e-12 * abs(d1) + 1e-30)
        soft = d > d1 and (a - a1) < SOFT * initial * (d - d1)
        logger.debug("load %.6g: displacement %.6g (jump %.3g, %.3g x extrapolated, secant %.3g of initial)", a, d, jump,
                     (d - d1) / predicted if predicted > 0 else math.inf, (a - a1) / (d - d1) / initial if d > d1 else math.inf)
        return (jumped or soft) and d - d1 > REMOTE * abs(d1)

    def solve(a: float) -> Response:
        nonlocal solves
        solves += 1
        return hb.solve(model, load_factor=a, initial=states[-1])

    def stable(a: float, r: Response) -> None:
        curve.append((a, load_point(ref, r)))
        states.append(r)

    # a probe in the linear range gives the first slope, so even the first ramp load is judged
    stable(0.01 * start, solve(0.01 * start))
    a = start
    while a <= max_factor:
        r = solve(a)
        if not snapped(a, r):
            stable(a, r)
            a *= growth
            continue
        lo, hi = curve[-1][0], a
        while (hi - lo) / lo > rel_tol:
            mid = math.sqrt(lo * hi)
            r = solve(mid)
            if snapped(mid, r):
                hi = mid
            else:
                lo = mid
                stable(mid, r)
        # confirm from the state 1 % below: a ramp step across a kink of the path (a stable
        # bifurcation) can look like a jump that a small step does not repeat
        r = solve(hi)
        if snapped(hi, r):
            return SnapResult(0.5 * (lo + hi), (lo, hi), curve[1:], solves, jump)
        stable(hi, r)
        a = hi * growth
    return SnapResult(None, None, curve[1:], solves)


def compare(model: VoxelModel, name: str, res: StudyResult, out: Path | None, start: float, max_factor: float) -> dict:
    """HMPS snap factor and FEM limit load of one model, a check, and a plot.

    If the perfect FEM path bifurcates before its first limit point, HMPS solves the model
    with a small load in the buckling mode (:func:`fem_reference.imperfect_model`) and FEM
    follows the bifurcated branch (:func:`fem_reference.buckled_limit_load`): a perfectly
    symmetric model stays on its unstable symmetric branch under HMPS relaxation as under
    Newton (measured on the 0.3-scale corner-block design: HMPS "snapped" at 4886x, past the
    FEM bifurcation at 1469x; the buckled FEM limit is 1631x), so neither number would say
    what a real structure does.
    """
    imp = imperfect_model(model, max_steps=120, steps_after_limit=4)
    fem = buckled_limit_load(model, perfect=imp.perfect, max_steps=120, steps_after_limit=4)
    snap = hmps_snap_factor(imp.model, start=start, max_factor=max_factor, reference=model)
    data = {
        "fem_limit": fem.limit_load_factor,
        "fem_bifurcation_before_limit": imp.perfect.bifurcation_before_limit,
        "fem_bifurcation": imp.perfect.bifurcation_load_factor,
        "imperfection": imp.amplitude,
        "hmps_snap": snap.factor,
        "hmps_bracket": snap.bracket,
        "hmps_solves": snap.solves,
        "hmps_jump": snap.jump if snap.jump is None or math.isfinite(snap.jump) else None,  # None: the snapped solve did not settle
        "fem_branch_alignment": fem.branch_alignment,
        # the two load-displacement curves (load factor, load-point displacement [m]), for re-analysis
        "hmps_curve": [list(p) for p in snap.curve],
        "fem_curve": [[p.load_factor, p.load_point_displacement] for p in fem.path],
    }
    what = "" if imp.amplitude == 0.0 else f" (bifurcation at {imp.perfect.bifurcation_load_factor:.4g}x: FEM on the buckled branch, HMPS with {imp.amplitude:.0e} of the load in the mode)"
    if fem.limit_load_factor is None and snap.factor is None:  # agreement: nothing snaps
        res.checks.append(info(res.name, f"{name}: no HMPS snap and no FEM limit point up to {max_factor:g}x{what}", max_factor, max_factor, "both methods agree the design does not snap in the range"))
    elif fem.limit_load_factor is None or snap.factor is None:
        found = "HMPS snaps" if snap.factor is not None else "FEM has a limit point"
        res.checks.append(rel(res.name, f"{name}: HMPS snap-through / FEM limit load ({found}, the other not){what}", snap.factor or 0.0, fem.limit_load_factor or max_factor, 0.05, "one method finds a snap the other does not"))
    else:
        res.checks.append(rel(res.name, f"{name}: HMPS snap-through / FEM limit load{what}", snap.factor, fem.limit_load_factor, 0.05, "the issue's 5 %: HMPS bisected to 1 % against Crisfield arc-length"))
    if out is not None:
        res.figures.append(_plot(name, fem, snap, model, Path(out) / f"snap_{name}.png"))
    return data


def snapthrough_study(scale: str = "smoke", out: Path | None = None) -> StudyResult:
    """The shallow clamped arch (both scales); at full scale also a finer arch (span 80, rise 12, 4 thick)."""
    t0 = time.perf_counter()
    res = StudyResult("snapthrough")
    res.data["arch"] = compare(arch(span=40, rise=6, thickness=2), "arch", res, out, start=200.0, max_factor=1e5)
    if scale.startswith("full"):
        res.data["arch_fine"] = compare(arch(span=80, rise=12, thickness=4, l0=0.5e-3), "arch_fine", res, out, start=200.0, max_factor=1e5)
    res.seconds = time.perf_counter() - t0
    return res


def _plot(name: str, fem, snap: SnapResult, model: VoxelModel, path: Path) -> str:  # noqa: ANN001
    from optimize.pictures import plt, save_png  # matplotlib (Agg) only when a figure is drawn

    arr = fem.arrays()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.plot(1e3 * arr["load_point_displacement"], arr["load_factor"], "-", label="FEM-TL, arc-length")
    if snap.curve:
        c = np.array(snap.curve)
        ax.plot(1e3 * c[:, 1], c[:, 0], "o", ms=4, label="HMPS, load ramp")
    if snap.factor is not None:
        ax.axhline(snap.factor, color="tab:orange", ls="--", lw=1, label=f"HMPS snap {snap.factor:.4g}")
    if fem.limit_load_factor is not None:
        ax.axhline(fem.limit_load_factor, color="tab:blue", ls=":", lw=1, label=f"FEM limit {fem.limit_load_factor:.4g}")
    ax.set_xlabel("load-point displacement [mm]")
    ax.set_ylabel("load factor")
    ax.set_title(model.name, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_png(fig, path).name
