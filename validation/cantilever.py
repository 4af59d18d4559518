"""Cantilever studies: linear tip deflection and large deflection, HMPS against FEM and theory.

Geometry: a 20 x 4 x 4 mm (linear) or 40 x 4 x 4 mm (large deflection) steel cantilever
beyond a 2 mm clamped block, the tip load spread over the tip face.  HMPS runs on 1 mm voxels
(its design resolution) and, in the linear study, refined to 0.5 and 0.25 mm (its own
convergence); the FEM on 1 mm and finer hexahedra, to show mesh convergence.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from voxel import STEEL
from voxel.problems import cantilever

from hmps import HMPSBackend

from fem_reference import LinearFEMBackend, TotalLagrangianBackend

from .checks import Check, StudyResult, at_least, info, rel
from .elastica import MATTIASSON, elastica

#: Per scale: FEM element sizes of the linear study [m], and the load levels PL^2/EI and the
#: FEM element size of the large-deflection study.
SCALES = {
    "smoke": {"linear_h": (2e-3, 1e-3, 0.5e-3), "alphas": (1.0,), "tl_h": 1e-3},
    "full": {
        "linear_h": (2e-3, 1e-3, 0.5e-3, 0.25e-3),
        "alphas": (0.5, 1.0, 2.0, 3.0, 5.0),
        "tl_h": 0.5e-3,
    },
}
SCALES["full-2d"] = SCALES["full"]
L_LIN, L_LARGE, B, CLAMP = 20e-3, 40e-3, 4e-3, 2e-3
#: HMPS voxel sizes of the linear study [m]: the design resolution and two refinements (the
#: 80 x 16 x 16 beam solves in ~1 s)
HMPS_H = (1e-3, 0.5e-3, 0.25e-3)


def timoshenko_tip(L: float, b: float, h: float, P: float, E: float, nu: float) -> float:
    """Tip deflection with shear: ``P L^3/(3 E I) + P L/(kappa G A)``, Cowper's kappa =
    10(1+nu)/(12+11nu)."""
    I = b * h**3 / 12.0
    G = E / (2.0 * (1.0 + nu))
    kappa = 10.0 * (1.0 + nu) / (12.0 + 11.0 * nu)
    return P * L**3 / (3.0 * E * I) + P * L / (kappa * G * b * h)


def _beam(L: float, h: float):  # noqa: ANN202
    n = int(round(B / h))
    return cantilever(int(round(L / h)), n, n, l0=h, clamp_voxels=int(round(CLAMP / h)))


def tip(m, u: np.ndarray) -> float:  # noqa: ANN001
    """Mean displacement of the tip-face nodes along the load (-y)."""
    return float(-u[m.shape[0], :, :, 1].mean())


def _linear_ratios(scale: str, tim: float) -> tuple[dict[float, float], dict[float, float]]:
    """The tip deflections over Timoshenko's ``tim`` [m], by element size [m]: HMPS's and the
    linear FEM's."""
    # HMPS on the design resolution (1 mm) and refined: the same beam at l0 = 0.5 and
    # 0.25 mm, to tell a discretisation error from a bias of the method
    hmr = {}
    for h in HMPS_H:
        mh = _beam(L_LIN, h)
        hmr[h] = tip(mh, HMPSBackend(tol=1e-7).solve(mh).u) / tim
    fem = {}
    for h in SCALES[scale]["linear_h"]:
        mh = _beam(L_LIN, h)
        fem[h] = tip(mh, LinearFEMBackend().solve(mh).u) / tim
    return hmr, fem


def _extrapolated(
    hmr: dict[float, float], fem: dict[float, float]
) -> tuple[float, float, float, float]:
    """The FEM's observed rate and Richardson limit, then HMPS's (NaN rate: no rate)."""
    hs = sorted(fem, reverse=True)
    r = [fem[h] for h in hs]
    rate = float(np.log2((r[-2] - r[-3]) / (r[-1] - r[-2])))
    converged = r[-1] + (r[-1] - r[-2]) / (2.0**rate - 1.0)  # Richardson with the observed rate
    # HMPS's observed rate from its own three levels (not from the FEM limit), and Richardson
    # with it; where the differences change sign there is no rate and the finest level stands
    r1, r2, r3 = (hmr[h] for h in HMPS_H)
    hrate2 = float(np.log2((r1 - r2) / (r2 - r3))) if (r1 - r2) * (r2 - r3) > 0 else float("nan")
    h_extra = r3 if np.isnan(hrate2) else r3 - (r2 - r3) / (2.0**hrate2 - 1.0)
    return rate, converged, hrate2, h_extra


def _refined_checks(
    study: str, hmr: dict[float, float], converged: float, hrate2: float, h_extra: float
) -> list[Check]:
    """HMPS refined (l0 = 0.5 and 0.25 mm) against the converged FEM, its rate and its
    extrapolation."""
    return [
        info(
            study,
            "HMPS tip / converged FEM, l0 = 0.5 mm (40 x 8 x 8 voxels)",
            hmr[0.5e-3],
            converged,
            "the same beam, HMPS refined",
        ),
        rel(
            study,
            "HMPS tip / converged FEM, l0 = 0.25 mm (80 x 16 x 16 voxels)",
            hmr[0.25e-3],
            converged,
            0.02,
            "the goal's 2 %, met where the beam is 16 voxels deep (HMPS's error is first order in "
            "l0)",
        ),
        at_least(
            study,
            "HMPS observed convergence rate (l0 = 1, 0.5, 0.25 mm)",
            hrate2,
            0.8,
            "first order measured (1.00 on 2026-12-17); 0.8 leaves room for a pre-asymptotic level",
        ),
        rel(
            study,
            "HMPS extrapolated tip / converged FEM",
            h_extra,
            converged,
            0.005,
            "HMPS converges to the FEM's limit: the 1 mm error is the method's discretisation "
            "error, not a bias",
        ),
    ]


def _linear_checks(
    study: str,
    hmr: dict[float, float],
    fem: dict[float, float],
    rate: float,
    converged: float,
    hrate2: float,
    h_extra: float,
) -> list[Check]:
    """The study's checks: HMPS against Timoshenko and the converged FEM, the FEM's and HMPS's
    convergence (:func:`_refined_checks`)."""
    hm = hmr[1e-3]
    return [
        rel(
            study,
            "HMPS tip / Timoshenko (20 x 4 x 4 voxels)",
            hm,
            1.0,
            0.05,
            "the 5 % acceptance band; beam theory ignores the clamp block's 3D effects",
        ),
        rel(
            study,
            "HMPS tip / converged FEM",
            hm,
            converged,
            0.02,
            "the goal: 2 % of the converged FEM of the same voxel geometry",
        ),
        rel(
            study,
            "FEM (h = 1 mm) tip / Timoshenko",
            fem[1e-3],
            0.95,
            0.02 / 0.95,
            "hex8 with full integration is slightly stiff: the band 0.93-0.97",
        ),
        at_least(
            study,
            "FEM observed convergence rate",
            rate,
            1.5,
            "h^2 asymptotically; the clamped-edge singularity and 1-2 elements per mm slow it "
            "(measured 1.70)",
        ),
        info(
            study,
            "FEM extrapolated tip / Timoshenko",
            converged,
            0.987,
            "the prototype's converged value of the same geometry",
        ),
    ] + _refined_checks(study, hmr, converged, hrate2, h_extra)


def linear_study(scale: str = "smoke") -> StudyResult:
    """Linear tip deflection: HMPS, FEM at several element sizes (and their extrapolation),
    Timoshenko."""
    t0 = time.perf_counter()
    res = StudyResult("cantilever-linear")
    tim = timoshenko_tip(L_LIN, B, B, 1.0, STEEL.E, STEEL.nu)
    hmr, fem = _linear_ratios(scale, tim)
    hm = hmr[1e-3]
    rate, converged, hrate2, h_extra = _extrapolated(hmr, fem)
    res.data = {
        "timoshenko_m": tim,
        "hmps_ratio": hm,
        "hmps_refined_ratio": {f"{h * 1e3:g} mm": v for h, v in hmr.items()},
        "hmps_rate": hrate2,
        "hmps_extrapolated_ratio": h_extra,
        "fem_ratio": {f"{h * 1e3:g} mm": v for h, v in fem.items()},
        "fem_rate": rate,
        "fem_extrapolated_ratio": converged,
    }
    study = res.name
    res.checks += _linear_checks(study, hmr, fem, rate, converged, hrate2, h_extra)
    res.seconds = time.perf_counter() - t0
    return res


def large_deflection_study(scale: str = "smoke", out: Path | None = None) -> StudyResult:
    """Large deflection at PL^2/EI = alpha: HMPS and FEM-TL against the elastica; a load-deflection
    plot."""
    t0 = time.perf_counter()
    res = StudyResult("cantilever-large")
    cfg = SCALES[scale]
    EI = STEEL.E * B**4 / 12.0
    m_h = _beam(L_LARGE, 1e-3)
    m_f = _beam(L_LARGE, cfg["tl_h"])
    hb, fb = HMPSBackend(tol=1e-6), TotalLagrangianBackend()
    prev_h = prev_f = None
    rows = []
    for a in cfg["alphas"]:  # ramp: each solve warm-starts from the previous load
        lf = a * EI / L_LARGE**2
        rh = hb.solve(m_h, load_factor=lf, initial=prev_h)
        rf = fb.solve(m_f, load_factor=lf, initial=prev_f)
        prev_h, prev_f = rh, rf
        ref = elastica(a).w
        rows.append(
            {
                "alpha": a,
                "elastica": ref,
                "hmps": tip(m_h, rh.u) / L_LARGE,
                "fem": tip(m_f, rf.u) / L_LARGE,
                "published": MATTIASSON.get(a, (np.nan,))[0],
            }
        )
    study = res.name
    for row in rows:
        a = row["alpha"]
        res.checks += [
            rel(
                study,
                f"HMPS w/L at PL^2/EI = {a:g}",
                row["hmps"],
                row["elastica"],
                0.05,
                "the 5 % band for large deflection (1 mm voxels, E_art 0.1 E)",
            ),
            rel(
                study,
                f"FEM-TL w/L at PL^2/EI = {a:g} (h = {cfg['tl_h'] * 1e3:g} mm)",
                row["fem"],
                row["elastica"],
                0.05,
                "the 5 % band; hex8 locking stiffens it at h = 1 mm",
            ),
            rel(
                study,
                f"elastica (shooting) w/L at {a:g}",
                row["elastica"],
                row["published"],
                5e-4,
                "Mattiasson (1981), 5 digits: 5e-4 covers the rounding of the smallest value",
            ),
        ]
    res.data = {"rows": rows}
    if out is not None:
        res.figures.append(_plot(rows, out / "cantilever_large.png"))
    res.seconds = time.perf_counter() - t0
    return res


def _plot(rows: list[dict], path: Path) -> str:
    from optimize.pictures import plt, save_png  # matplotlib (Agg) only when a figure is drawn

    a = np.linspace(0.05, max(5.0, max(r["alpha"] for r in rows)), 60)
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.plot(a, [elastica(x).w for x in a], "-", color="0.3", label="elastica (shooting)")
    ax.plot([r["alpha"] for r in rows], [r["hmps"] for r in rows], "o", label="HMPS, 1 mm voxels")
    ax.plot([r["alpha"] for r in rows], [r["fem"] for r in rows], "s", mfc="none", label="FEM-TL")
    ax.set_xlabel("P L^2 / EI")
    ax.set_ylabel("tip deflection w / L")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_png(fig, path).name
