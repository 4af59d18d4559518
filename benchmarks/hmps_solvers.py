"""HMPS static solvers side by side: FIRE against Newton-Krylov, same models, same residual.

One record per case, load factor and solver (keys ``case``, ``load_factor``, ``solver`` (the
``relaxation`` value), ``seconds``, ``iterations``, ``force_evaluations``, ``compliance``,
plus ``converged``, ``residual``, ``setup_s``): cold solves to the residual 1e-4 from rest,
every cost counted (the lattice, the power iteration of FIRE's step, Newton's stiffness
assembly and factorisation or AMG hierarchy), numba compiled beforehand on a small model.

* the full clamped beam (184 x 60 x 2) at 1x and 18 000x;
* ``--block``: the full corner block (94 x 30 x 94) at 1x and 10 000x;
* ``--sizes``: the clamped beam at scale 0.5, 1 and 2 at 1x (Newton's Hessian products per
  solve against FIRE's steps);
* ``--reference``: each beam case again with both solvers at the residual 1e-8 (the
  compliance each converges to).

    python benchmarks/hmps_solvers.py [--block] [--sizes] [--reference] [--threads 2] [--json]
"""

from __future__ import annotations

import argparse
import sys
import time

from _common import emit
from hmps import HMPSBackend
from voxel.problems import clamped_beam, corner_block


def run(case: str, model, alpha: float, solver: str, tol: float, threads: int) -> dict:  # noqa: ANN001
    b = HMPSBackend(relaxation=solver, tol=tol, threads=threads)  # a fresh backend: nothing cached
    t = time.perf_counter()
    r = b.solve(model, load_factor=alpha)
    s = time.perf_counter() - t
    i = r.info
    return {
        "case": case, "load_factor": alpha, "solver": solver, "tol": tol, "seconds": s,
        "iterations": i.get("newton_iterations", i["steps"]), "force_evaluations": i.get("force_evaluations", i["steps"]),
        "krylov_iterations": i.get("krylov_iterations"), "compliance": r.compliance, "converged": r.converged,
        "residual": i["residual"], "setup_s": i.get("precondition_s"), "fallback": i.get("fallback", ""), "threads": threads,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--block", action="store_true", help="also the full corner block (280k particles)")
    p.add_argument("--sizes", action="store_true", help="the clamped beam at scale 0.5, 1, 2 (1x)")
    p.add_argument("--reference", action="store_true", help="the beam cases at residual 1e-8 too")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    for solver in ("fire", "newton"):  # compile outside the timings
        HMPSBackend(relaxation=solver, threads=args.threads).solve(clamped_beam(scale=0.25))
    cases = [("clamped_beam()", clamped_beam(), a) for a in (1.0, 18000.0)]
    if args.block:
        block = corner_block()
        cases += [("corner_block()", block, a) for a in (1.0, 10000.0)]
    if args.sizes:
        cases += [(f"clamped_beam(scale={s:g})", clamped_beam(scale=s), 1.0) for s in (0.5, 2.0)]
    rows = []
    for case, model, alpha in cases:
        pair = {}
        for solver in ("fire", "newton"):
            rec = run(case, model, alpha, solver, 1e-4, args.threads)
            pair[solver] = rec
            rows.append(rec)
            if not args.json:
                print(f"{case} x{alpha:g} {solver}: {rec['seconds']:.2f} s, {rec['iterations']} iterations, {rec['force_evaluations']} force passes, C = {rec['compliance']:.8g} J", flush=True)
        if not args.json:
            print(f"  FIRE / Newton wall time: {pair['fire']['seconds'] / pair['newton']['seconds']:.2f}", flush=True)
        if args.reference and case.startswith("clamped_beam()"):
            for solver in ("fire", "newton"):
                rec = run(case, model, alpha, solver, 1e-8, args.threads)
                rows.append(rec)
                if not args.json:
                    print(f"  {solver} at 1e-8: C = {rec['compliance']:.10g} J ({rec['seconds']:.1f} s)", flush=True)
    emit(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
