"""Steps and seconds of HMPS static solves (FIRE, residual 1e-4) on the paper's models.

* the full clamped beam at load factors 1 and 18 000, cold;
* the same after removing the 5 % of design voxels with the lowest (mirror-averaged)
  element energy, cold and warm-started from the full design's equilibrium;
* with ``--block``: the full corner block at load factor 1, cold.

    python benchmarks/hmps_solve.py [--block] [--json]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from _common import emit

from voxel.problems import clamped_beam, corner_block

from hmps import HMPSBackend

from optimize import rules

REFERENCE = {1.0: 3.38358e-6, 18000.0: 979.359}  # docs/formulation.md §7, HMPS at residual 1e-8


def remove_lowest(model, energy: np.ndarray, fraction: float):  # noqa: ANN001, ANN201
    """Remove ``fraction`` of the design voxels with the lowest mirror-averaged energy: one IESO
    removal by the optimiser's own rules (whole orbits, ties by voxel index)."""
    orbits = rules.orbit_labels(model.shape, model.symmetry)
    values = rules.symmetrize(energy, model.symmetry)
    solid, _ = rules.remove_lowest(
        values, model.solid, model.kind, int(round(fraction * model.design_count)), orbits
    )
    return model.with_solid(solid)


def solve(backend, model, alpha, initial=None) -> dict:  # noqa: ANN001
    t = time.perf_counter()
    r = backend.solve(model, load_factor=alpha, initial=initial)
    return {
        "steps": r.info["steps"],
        "seconds": time.perf_counter() - t,
        "compliance": r.compliance,
        "converged": r.converged,
        "response": r,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--block", action="store_true", help="also solve the full corner block (280k particles)"
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    backend = HMPSBackend()
    backend.solve(clamped_beam(scale=0.25))  # compile outside the timings
    beam = clamped_beam()
    rows = []
    for alpha in (1.0, 18000.0):
        cold = solve(backend, beam, alpha)
        reduced = remove_lowest(beam, cold["response"].element_energy, 0.05)
        cold_r = solve(HMPSBackend(), reduced, alpha)
        warm_r = solve(backend, reduced, alpha, initial=cold["response"])
        rows.append(
            {
                "case": "clamped_beam()",
                "load_factor": alpha,
                "cold_steps": cold["steps"],
                "cold_seconds": cold["seconds"],
                "compliance": cold["compliance"],
                "reference": REFERENCE[alpha],
                "rel_diff": cold["compliance"] / REFERENCE[alpha] - 1.0,
                "removed_voxels": beam.solid_count - reduced.solid_count,
                "reduced_cold_steps": cold_r["steps"],
                "reduced_cold_seconds": cold_r["seconds"],
                "reduced_warm_steps": warm_r["steps"],
                "reduced_warm_seconds": warm_r["seconds"],
                "warm_over_cold": warm_r["steps"] / cold_r["steps"],
                "warm_vs_cold_compliance": warm_r["compliance"] / cold_r["compliance"] - 1.0,
            }
        )
        if not args.json:
            r = rows[-1]
            print(
                f"beam x{alpha:g}: cold {r['cold_steps']} steps {r['cold_seconds']:.2f} s, C = "
                f"{r['compliance']:.6g} J "
                f"({100 * r['rel_diff']:+.3f} % vs {r['reference']:.6g}); after removing "
                f"{r['removed_voxels']} voxels: "
                f"cold {r['reduced_cold_steps']} steps {r['reduced_cold_seconds']:.2f} s, warm "
                f"{r['reduced_warm_steps']} steps "
                f"{r['reduced_warm_seconds']:.2f} s = {100 * r['warm_over_cold']:.0f} % of cold "
                f"(C {100 * r['warm_vs_cold_compliance']:+.4f} %)",
                flush=True,
            )
    if args.block:
        block = corner_block()
        b = HMPSBackend()
        res = solve(b, block, 1.0)
        rows.append(
            {
                "case": "corner_block()",
                "load_factor": 1.0,
                "cold_steps": res["steps"],
                "cold_seconds": res["seconds"],
                "compliance": res["compliance"],
                "converged": res["converged"],
            }
        )
        if not args.json:
            print(
                f"corner block x1: {res['steps']} steps, {res['seconds']:.1f} s, C = "
                f"{res['compliance']:.6g} J, converged {res['converged']}"
            )
    for r in rows:
        r.pop("response", None)
    emit(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
