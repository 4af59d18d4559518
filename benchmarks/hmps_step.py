"""Particle-steps per second of the full HMPS step on the paper's full domains.

A step is what the relaxation loop does each iteration: pass 1 (deformation gradient,
SVK stress, Q), pass 2 (elastic + oscillation-suppression + external force, reductions)
and the symplectic update; ``--viscosity`` adds the paper's MPS viscous force.

    python benchmarks/hmps_step.py [--json] [--cases beam,block] [--repeats 40]
"""

from __future__ import annotations

import argparse
import sys

import numba
import numpy as np
from _common import emit, timed

from voxel.problems import clamped_beam, corner_block

from hmps import HMPSBackend
from hmps import kernels as K

CASES = {"beam": ("clamped_beam()", clamped_beam), "block": ("corner_block()", corner_block)}


def bench(case: str, threads: int, viscosity: bool, repeats: int) -> dict:
    label, make = CASES[case]
    model = make()
    backend = HMPSBackend(nu_mps=0.02 if viscosity else 0.0)
    lat = backend.lattice(model)
    arr = backend.state(lat, 1.0)
    rng = np.random.default_rng(0)
    # a strained state
    arr.set_particle_u(lat, rng.standard_normal((lat.n_particles, 3)) * 1e-6 * model.l0)
    visc = 0.02 * 2 * 3 / (lat.lam_mps * lat.n0) if viscosity else 0.0
    dt = backend.time_step(model)

    def step() -> None:
        backend.forces(lat, arr, visc)
        K.integrate(
            lat.chunk_i,
            lat.chunk_len,
            lat.chunk_g,
            arr.f,
            arr.minv,
            arr.u,
            arr.v,
            1e-3 * dt,
            0.9,
            0.0,
        )

    numba.set_num_threads(threads)
    t = timed(step, repeats=repeats, inner=5)
    return {
        "case": label,
        "particles": lat.n_particles,
        "threads": threads,
        "viscosity": viscosity,
        "particle_steps_per_s": lat.n_particles / t["p10"],
        "particle_steps_per_s_median": lat.n_particles / t["p50"],
        "ms_per_step_p10": 1e3 * t["p10"],
        "ms_per_step_median": 1e3 * t["p50"],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print JSON records instead of a table")
    p.add_argument("--cases", default="beam,block")
    p.add_argument("--repeats", type=int, default=40)
    p.add_argument(
        "--viscosity", action="store_true", help="also time the step with the MPS viscosity"
    )
    args = p.parse_args()
    rows = []
    for case in args.cases.split(","):
        for visc in (False, True) if args.viscosity else (False,):
            for threads in (1, 2):
                rows.append(bench(case, threads, visc, args.repeats))
                if not args.json:
                    r = rows[-1]
                    print(
                        f"{r['case']:<16} {r['particles']:>7} particles  {threads} thread(s)  "
                        f"visc={visc!s:<5} "
                        f"{r['particle_steps_per_s'] / 1e6:6.1f} M/s (p10)  "
                        f"{r['particle_steps_per_s_median'] / 1e6:6.1f} M/s (median)",
                        flush=True,
                    )
    emit(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
