"""Where the paper's 12 910x comes from: the small design analysed five ways on a load ladder.

The paper's small beam design snaps at 12 910x (its Fig. 5); ours fails at ~4 300x.  This
section measures which way of analysing the *same* design lands near the paper's number:

(a) ``paper``: the paper's own protocol: the ``paper`` preset (kinetic damping, nu_MPS, its
    compliance stopping rule and 10 000-step cap), the load applied at once from rest at each
    rung of the ladder; its converged flag, steps and load-point displacement per rung; a
    *snap* is the first rung whose displacement jumps (:func:`optimize.stability.snapped`) or
    whose solve does not converge;
(b) ``symmetric``: the symmetric branch followed by HMPS arc length to its first limit point,
    bifurcations not tracked (what a perfectly symmetric model relaxed symmetrically does);
(c) ``judged``: the path judgement of the optimiser (snap, hidden snap, inversion, bifurcation);
(d) ``fem``: FEM-TL arc length: the perfect path's first bifurcation, the symmetric branch's limit,
    and the limit of the buckled branch;
(e) ``paper-uniform`` / ``symmetric-uniform``: (a) and (b) with the paper's particle volumes
    (``volume = "uniform"``, l0^3 each: thin members 1.7-2.5x too stiff, docs/hmps.md).

The ladder is ``LADDER`` x 12 910 x ``scale^1.1`` (the measured scaling of the small design's
failure: quarter 960x against full 4 289x), so at full scale it runs up to 2x the paper's load.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from voxel.model import VoxelModel

from optimize.stability import judge_path, load_point, min_jacobian, snapped

from .cases import PAPER_SMALL_SNAP

log = logging.getLogger(__name__)

#: The rungs as fractions of the paper's 12 910x (scaled by ``scale^1.1``): 0.15-2, finer
#: where our small design fails (0.3-0.4 at full scale).
LADDER = (0.15, 0.25, 0.3, 0.35, 0.4, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)
#: How near a number must be to count as "landing near" the paper's: 10 % (our small design
#: and the paper's differ in detail; a factor of 3 is what is being explained).
NEAR = 0.10
#: The paper protocol's snap bracket is bisected to this relative width (2.5 %: within the 10 %
#: of :data:`NEAR` with room, at 4 solves per ladder bracket of 33 %).
REFINE = 0.025


def ladder(scale: float, fractions: tuple[float, ...] = LADDER) -> list[float]:
    """The load factors of the ladder at ``scale``."""
    return [f * PAPER_SMALL_SNAP * scale**1.1 for f in fractions]


def paper_ladder(
    model: VoxelModel, loads: list[float], volume: str = "nodal", refine: float = REFINE
) -> dict[str, Any]:
    """(a) / (e): the paper's protocol at each load factor of ``loads``, the load at once.

    The first rung that jumps (:func:`optimize.stability.snapped` against the good rungs below
    it) or does not converge is the protocol's snap; its bracket is then bisected, each point
    again from rest, to ``refine`` of its width.

    Returns
    -------
    dict
        ``rungs``: per load factor its converged flag, steps, load-point displacement [m],
        compliance [J] and smallest corner ``det F``; ``snap``: the midpoint of the final
        bracket (None if no rung snapped); ``bracket``: (last good, first snapped) load factor.
    """
    from hmps import HMPSBackend, HMPSParams

    b = HMPSBackend(HMPSParams.paper(volume=volume))
    rungs: list[dict[str, Any]] = []
    curve: list[tuple[float, float]] = [(0.0, 0.0)]

    def at(a: float, good: list[tuple[float, float]]) -> tuple[dict[str, Any], bool]:
        t = time.perf_counter()
        r = b.solve(model, load_factor=a)
        d = load_point(model, r)
        jumped = len(good) >= 2 and snapped(good, a, d)
        rec = {
            "load_factor": a,
            "converged": bool(r.converged),
            "steps": int(r.info.get("steps", -1)),
            "load_point_m": d,
            "compliance_J": r.compliance,
            "min_det_F": min_jacobian(model, r.u),
            "criterion": str(r.info.get("criterion", "")),
            "jump": bool(jumped),
            "seconds": time.perf_counter() - t,
        }
        log.info(
            "paper protocol (%s volumes) at %.6g x: converged %s after %s steps, load point %.4g "
            "mm%s",
            volume,
            a,
            r.converged,
            rec["steps"],
            1e3 * d,
            " (jump)" if jumped else "",
        )
        return rec, jumped or not r.converged

    bracket = None
    for a in loads:
        rec, failed = at(a, curve)
        rungs.append(rec)
        if failed:
            bracket = (curve[-1][0], a)
            break
        curve.append((a, rec["load_point_m"]))
    for a in loads[len(rungs) :]:  # the rest of the ladder, for the table (no verdict)
        rungs.append(at(a, [])[0])
    refined: list[dict[str, Any]] = []
    while bracket is not None and bracket[1] - bracket[0] > refine * bracket[0]:
        mid = 0.5 * (bracket[0] + bracket[1])
        rec, failed = at(mid, curve)
        refined.append(rec)
        if failed:
            bracket = (bracket[0], mid)
        else:
            curve.append((mid, rec["load_point_m"]))
            bracket = (mid, bracket[1])
    snap = None if bracket is None else 0.5 * (bracket[0] + bracket[1])
    return {"volume": volume, "rungs": rungs, "refined": refined, "snap": snap, "bracket": bracket}


def symmetric_limit(
    model: VoxelModel, start: float, top: float, volume: str = "nodal"
) -> dict[str, Any]:
    """(b) / (e): the HMPS arc-length path of the perfect model to its first limit point, no
    bifurcation tracked; ``kind`` "none" if it rises to ``top``."""
    from hmps import HMPSBackend, HMPSParams

    t = time.perf_counter()
    res = HMPSBackend(HMPSParams(volume=volume)).limit_point(model, start, top, bifurcations=False)
    return {
        "volume": volume,
        "kind": res.kind,
        "load_factor": res.load_factor if res.kind != "none" else None,
        "points": len(res.points),
        "seconds": time.perf_counter() - t,
    }


def fem_paths(model: VoxelModel, top: float) -> dict[str, Any]:
    """(d): FEM-TL arc length: the perfect path's first bifurcation and its (symmetric) limit,
    and the limit of the branch taken after the bifurcation."""
    from fem_reference import buckled_limit_load, imperfect_model
    from fem_reference.arclength import limit_load

    t = time.perf_counter()
    stop = {"max_steps": 150, "steps_after_limit": 3, "stop_load_factor": top}
    sym = limit_load(model, **stop)
    imp = imperfect_model(model, **stop)
    br = buckled_limit_load(model, perfect=imp.perfect, **stop)
    return {
        "bifurcation": sym.bifurcation_load_factor,
        "symmetric_limit": sym.limit_load_factor,
        "branch_limit": br.limit_load_factor,
        "symmetric_reach": max(p.load_factor for p in sym.path),
        "seconds": time.perf_counter() - t,
    }


def account(
    model: VoxelModel,
    scale: float,
    fractions: tuple[float, ...] = LADDER,
    uniform: bool = True,
    judged: float | None = None,
) -> dict[str, Any]:
    """(a)-(e) on the small design ``model`` at ``scale``; ``summary``: each way's failure load
    factor and its ratio to the paper's 12 910x (scaled by ``scale^1.1``).

    ``fractions``: the ladder (:data:`LADDER`); ``uniform``: also run (e); ``judged``: (c)'s
    failure load factor if already known (the pad rule judged the same design).
    """
    from hmps import HMPSBackend

    loads = ladder(scale, fractions)
    ref = PAPER_SMALL_SNAP * scale**1.1
    top = loads[-1]
    out: dict[str, Any] = {"scale": scale, "ladder": loads, "paper_scaled": ref}
    out["a_paper"] = paper_ladder(model, loads)
    t = time.perf_counter()
    if judged is None:
        v = judge_path(HMPSBackend(), model, top)
        out["c_judged"] = {
            "stable": v.stable,
            "failure": v.failure_factor,
            "kind": v.kind,
            "seconds": time.perf_counter() - t,
        }
    else:
        out["c_judged"] = {"stable": False, "failure": judged, "kind": "given", "seconds": 0.0}
    start = 0.25 * (out["c_judged"]["failure"] or top)
    out["b_symmetric"] = symmetric_limit(model, start, 2.0 * top)
    out["d_fem"] = fem_paths(model, 2.0 * top)
    ways = {
        "(a) paper protocol (kinetic damping, load at once, 10 000 steps)": out["a_paper"]["snap"],
        "(b) symmetric branch, HMPS arc length, no bifurcation": out["b_symmetric"]["load_factor"],
        "(c) judged on its path (HMPS)": out["c_judged"]["failure"],
        "(d) FEM-TL bifurcation": out["d_fem"]["bifurcation"],
        "(d) FEM-TL symmetric-branch limit": out["d_fem"]["symmetric_limit"],
        "(d) FEM-TL buckled-branch limit": out["d_fem"]["branch_limit"],
    }
    if uniform:
        out["e_paper_uniform"] = paper_ladder(model, loads, volume="uniform")
        out["e_symmetric_uniform"] = symmetric_limit(model, start, 2.0 * top, volume="uniform")
        ways["(e) paper protocol, uniform volumes"] = out["e_paper_uniform"]["snap"]
        ways["(e) symmetric branch, uniform volumes"] = out["e_symmetric_uniform"]["load_factor"]
    out["summary"] = {
        k: {
            "failure": x,
            "over_paper": None if x is None else x / ref,
            "near": x is not None and abs(x / ref - 1.0) <= NEAR,
        }
        for k, x in ways.items()
    }
    return out


def table(acc: dict[str, Any]) -> list[str]:
    """Markdown lines: the summary, then the paper protocol's ladder ((a), and (e) where run)."""
    ref = acc["paper_scaled"]
    lines = [
        f"| way of analysing the small design | fails at | / paper's {ref:.5g}x |",
        "|---|---|---|",
    ]
    for k, s in acc["summary"].items():
        f = s["failure"]
        fails = f"none up to {2 * acc['ladder'][-1]:.5g}x" if f is None else f"{f:.5g}x"
        over = "-" if f is None else f"{s['over_paper']:.3f}"
        lines.append(f"| {k} | {fails} | {over}{' (near)' if s['near'] else ''} |")
    cols = [("(a)", acc["a_paper"])] + (
        [("(e)", acc["e_paper_uniform"])] if "e_paper_uniform" in acc else []
    )
    lines += [
        "",
        "The paper's protocol on the ladder (each load at once, from rest; *jump*: the load point "
        "jumped against the rungs below):",
        "",
        "| load factor | "
        + " | ".join(f"{c} converged | steps | load point [mm] | min det F" for c, _ in cols)
        + " |",
        "|---|" + "---|---|---|---|" * len(cols),
    ]
    rows = {}
    for _, part in cols:
        for x in part["rungs"] + part["refined"]:
            rows.setdefault(x["load_factor"], [])
    for a in sorted(rows):
        cells = []
        for _, part in cols:
            x = next((y for y in part["rungs"] + part["refined"] if y["load_factor"] == a), None)
            cells.append(
                "- | - | - | -"
                if x is None
                else (
                    f"{x['converged']}{' (jump)' if x['jump'] else ''} | {x['steps']} | "
                    f"{1e3 * x['load_point_m']:.4g} | {x['min_det_F']:.3f}"
                )
            )
        lines.append(f"| {a:.5g} | " + " | ".join(cells) + " |")
    return lines
