"""Snap-through loads: HMPS load ramping (docs/formulation.md §5) against the FEM arc-length
limit point.

The ramp itself (:func:`optimize.stability.hmps_snap_factor`) lives in :mod:`optimize.stability`,
where the optimiser's certificates use it too.  HMPS has no arc-length control: the load factor is
ramped, each solve warm-started from the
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
from pathlib import Path

import numpy as np

from voxel.model import VoxelModel
from voxel.problems import arch

from fem_reference import ArcLengthResult, buckled_limit_load, imperfect_model

from optimize.stability import JUMP, REMOTE, SOFT, SnapResult, hmps_snap_factor, load_point  # noqa: F401 (re-exported)

from .checks import StudyResult, info, rel

logger = logging.getLogger(__name__)


def _agreement_check(
    res: StudyResult,
    name: str,
    fem: ArcLengthResult,
    snap: SnapResult,
    max_factor: float,
    what: str,
) -> None:
    """The check of HMPS's snap factor against FEM's limit load (``what``: how the imperfect
    model was made, for the message): both, one or neither found."""
    if fem.limit_load_factor is None and snap.factor is None:  # agreement: nothing snaps
        res.checks.append(
            info(
                res.name,
                f"{name}: no HMPS snap and no FEM limit point up to {max_factor:g}x{what}",
                max_factor,
                max_factor,
                "both methods agree the design does not snap in the range",
            )
        )
    elif fem.limit_load_factor is None or snap.factor is None:
        found = "HMPS snaps" if snap.factor is not None else "FEM has a limit point"
        res.checks.append(
            rel(
                res.name,
                f"{name}: HMPS snap-through / FEM limit load ({found}, the other not){what}",
                snap.factor or 0.0,
                fem.limit_load_factor or max_factor,
                0.05,
                "one method finds a snap the other does not",
            )
        )
    else:
        res.checks.append(
            rel(
                res.name,
                f"{name}: HMPS snap-through / FEM limit load{what}",
                snap.factor,
                fem.limit_load_factor,
                0.05,
                "5 %: HMPS bisected to 1 % against Crisfield arc-length",
            )
        )


def _arc_length_checks(
    res: StudyResult,
    name: str,
    model: VoxelModel,
    fem: ArcLengthResult,
    snap: SnapResult,
    start: float,
    max_factor: float,
    data: dict,
) -> None:
    """The perfect model's limit point by HMPS arc length (hmps.arclength), beside the ramp's
    snap and FEM's limit; recorded in ``data``."""
    from hmps import HMPSBackend

    arc = HMPSBackend().limit_point(model, start, min(max_factor, 2.0 * snap.factor))
    data["hmps_arc_length"] = {
        "kind": arc.kind,
        "load_factor": arc.load_factor,
        "points": len(arc.points),
    }
    if arc.kind == "limit":
        res.checks.append(
            rel(
                res.name,
                f"{name}: HMPS arc-length limit / HMPS ramp snap",
                arc.load_factor,
                snap.factor,
                0.005,
                "the ramp's 1 % bracket (its midpoint within 0.5 %) against the peak read to 0.1 %",
            )
        )
        if fem.limit_load_factor is not None:
            res.checks.append(
                rel(
                    res.name,
                    f"{name}: HMPS arc-length limit / FEM limit load",
                    arc.load_factor,
                    fem.limit_load_factor,
                    0.05,
                    "5 %, as for the ramp",
                )
            )
    else:
        res.checks.append(
            rel(
                res.name,
                f"{name}: HMPS arc length found no limit point ({arc.kind}) where the ramp snaps",
                0.0,
                snap.factor,
                0.005,
                "both methods must see the same limit",
            )
        )


def compare(
    model: VoxelModel,
    name: str,
    res: StudyResult,
    out: Path | None,
    start: float,
    max_factor: float,
) -> dict:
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
        "hmps_jump": snap.jump
        if snap.jump is None or math.isfinite(snap.jump)
        else None,  # None: the snapped solve did not settle
        "fem_branch_alignment": fem.branch_alignment,
        # the two load-displacement curves (load factor, load-point displacement [m]), for
        # re-analysis
        "hmps_curve": [list(p) for p in snap.curve],
        "fem_curve": [[p.load_factor, p.load_point_displacement] for p in fem.path],
    }
    what = (
        ""
        if imp.amplitude == 0.0
        else (
            f" (bifurcation at {imp.perfect.bifurcation_load_factor:.4g}x: FEM on the buckled "
            f"branch, HMPS with {imp.amplitude:.0e} of the load in the mode)"
        )
    )
    _agreement_check(res, name, fem, snap, max_factor, what)
    if imp.amplitude == 0.0 and snap.factor is not None:
        # the perfect model's limit point by HMPS arc length (hmps.arclength), beside the ramp
        _arc_length_checks(res, name, model, fem, snap, start, max_factor, data)
    if out is not None:
        res.figures.append(_plot(name, fem, snap, model, Path(out) / f"snap_{name}.png"))
    return data


def snapthrough_study(scale: str = "smoke", out: Path | None = None) -> StudyResult:
    """The shallow clamped arch (both scales); at full scale also a finer arch (span 80, rise 12, 4
    thick)."""
    t0 = time.perf_counter()
    res = StudyResult("snapthrough")
    res.data["arch"] = compare(
        arch(span=40, rise=6, thickness=2), "arch", res, out, start=200.0, max_factor=1e5
    )
    if scale.startswith("full"):
        res.data["arch_fine"] = compare(
            arch(span=80, rise=12, thickness=4, l0=0.5e-3),
            "arch_fine",
            res,
            out,
            start=200.0,
            max_factor=1e5,
        )
    res.seconds = time.perf_counter() - t0
    return res


def _plot(name: str, fem, snap: SnapResult, model: VoxelModel, path: Path) -> str:  # noqa: ANN001
    from optimize.pictures import plt, save_png  # matplotlib (Agg) only when a figure is drawn

    arr = fem.arrays()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.plot(
        1e3 * arr["load_point_displacement"], arr["load_factor"], "-", label="FEM-TL, arc-length"
    )
    if snap.curve:
        c = np.array(snap.curve)
        ax.plot(1e3 * c[:, 1], c[:, 0], "o", ms=4, label="HMPS, load ramp")
    if snap.factor is not None:
        ax.axhline(
            snap.factor, color="tab:orange", ls="--", lw=1, label=f"HMPS snap {snap.factor:.4g}"
        )
    if fem.limit_load_factor is not None:
        ax.axhline(
            fem.limit_load_factor,
            color="tab:blue",
            ls=":",
            lw=1,
            label=f"FEM limit {fem.limit_load_factor:.4g}",
        )
    ax.set_xlabel("load-point displacement [mm]")
    ax.set_ylabel("load factor")
    ax.set_title(model.name, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_png(fig, path).name
