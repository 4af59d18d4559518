"""HMPS static solvers side by side: FIRE against Newton-Krylov, same models, same residual.

One record per case, load factor and solver (keys ``case``, ``load_factor``, ``solver`` (the
``relaxation`` value), ``precondition`` (Newton's: ``gmg``, and with ``--lu`` ``lu`` / ``amg``,
the ``K_0^-1`` of before), ``seconds``, ``iterations``, ``force_evaluations``, ``compliance``,
plus ``converged``, ``residual``, ``setup_s``): cold solves to the residual 1e-4 from rest,
every cost counted (the lattice, the power iteration of FIRE's step, Newton's multigrid
hierarchy or stiffness assembly and factorisation), numba compiled beforehand on a small
model.  ``--repeat k`` runs the solvers of a case in turn k times and keeps each one's
fastest (the VM's noise is +-20 % run to run; the ratios are of the same round's minima).

* the full clamped beam (184 x 60 x 2) at 1x and 18 000x;
* ``--block``: the full corner block (94 x 30 x 94) at 1x and 10 000x;
* ``--sizes``: the clamped beam at scale 0.5, 1 and 2 at 1x (Newton's Hessian products per
  solve against FIRE's steps);
* ``--reference``: each beam case again with both solvers at the residual 1e-8 (the
  compliance each converges to);
* ``--warm``: on the full beam at 1x and 18 000x, the design after removing the 5 % of design
  voxels with the lowest energy, cold and warm-started from the full design's equilibrium
  with the same backend (Newton reuses the full design's ``K_0^-1``), and the load path
  0 -> 18 000x in 10 increments (``HMPSBackend.solve_path``) against two cold FIRE solves;
* ``--sequence``: Newton with the multigrid against the ``K_0^-1`` preconditioners, and FIRE,
  along an IESO sequence (8 % removals by energy, 1x): the full beam (LU) and the half block
  (AMG), the measurement behind ``precondition = "auto"``.

    python benchmarks/hmps_solvers.py [--block] [--sizes] [--reference] [--warm] [--sequence] [--lu]
    [--repeat k] [--threads 2] [--json]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from _common import emit

from voxel.problems import clamped_beam, corner_block

from hmps import HMPSBackend


def run(
    case: str, model, alpha: float, solver: str, tol: float, threads: int, precondition: str = "gmg"
) -> dict:  # noqa: ANN001
    # a fresh backend: nothing cached
    b = HMPSBackend(relaxation=solver, tol=tol, threads=threads, precondition=precondition)
    t = time.perf_counter()
    r = b.solve(model, load_factor=alpha)
    s = time.perf_counter() - t
    i = r.info
    return {
        "case": case,
        "load_factor": alpha,
        "solver": solver,
        "precondition": i.get("precondition", "") if solver == "newton" else "",
        "tol": tol,
        "seconds": s,
        "iterations": i.get("newton_iterations", i["steps"]),
        "force_evaluations": i.get("force_evaluations", i["steps"]),
        "krylov_iterations": i.get("krylov_iterations"),
        "compliance": r.compliance,
        "converged": r.converged,
        "residual": i["residual"],
        "setup_s": i.get("precondition_s"),
        "fallback": i.get("fallback", ""),
        "threads": threads,
    }


def warm_cases(threads: int, quiet: bool) -> list[dict]:
    """Warm re-solves after a 5 % removal, and the load path, per solver."""
    from hmps_solve import remove_lowest

    beam = clamped_beam()
    rows = []
    for alpha in (1.0, 18000.0):
        fire_cold = None
        for solver in ("fire", "newton"):
            b = HMPSBackend(relaxation=solver, threads=threads, precondition="gmg")
            full = b.solve(beam, load_factor=alpha)
            reduced = remove_lowest(beam, full.element_energy, 0.05)
            t = time.perf_counter()
            warm = b.solve(reduced, load_factor=alpha, initial=full)
            tw = time.perf_counter() - t
            cold = run("reduced clamped_beam()", reduced, alpha, solver, 1e-4, threads)
            r0 = warm.info.get("initial_residual", math.nan)
            # a solve whose residual falls geometrically needs ln(tol/r0)/ln(tol) of a cold
            # solve's iterations from a start at residual r0 (cold starts at 1): the floor of
            # warm/cold without any set-up
            rec = cold | {
                "case": "clamped_beam() - 5 %",
                "warm_seconds": tw,
                "warm_over_cold": tw / cold["seconds"],
                "warm_compliance": warm.compliance,
                "warm_force_evaluations": warm.info.get("force_evaluations", warm.info["steps"]),
                "warm_krylov_iterations": warm.info.get("krylov_iterations"),
                "warm_initial_residual": r0,
                "iteration_floor": math.log(1e-4 / r0) / math.log(1e-4) if r0 > 0 else math.nan,
            }
            if solver == "fire":
                fire_cold = cold["seconds"]
            else:
                rec["warm_over_cold_fire"] = tw / fire_cold
            rows.append(rec)
            if not quiet:
                extra = (
                    f", initial residual {r0:.2e} (iteration floor {rec['iteration_floor']:.2f}), "
                    f"{tw / fire_cold:.2f} of a cold FIRE solve"
                    if solver == "newton"
                    else ""
                )
                print(
                    f"5 % removed x{alpha:g} {solver}: cold {cold['seconds']:.2f} s, warm "
                    f"{tw:.2f} s = {tw / cold['seconds']:.2f} of cold (C "
                    f"{warm.compliance / cold['compliance'] - 1:+.1e}){extra}",
                    flush=True,
                )
    loads = [1800.0 * k for k in range(1, 11)]
    fire_cold = run("clamped_beam()", beam, 18000.0, "fire", 1e-4, threads)["seconds"]
    for solver in ("fire", "newton"):
        b = HMPSBackend(relaxation=solver, threads=threads, precondition="gmg")
        t = time.perf_counter()
        path = b.solve_path(beam, loads)
        tp = time.perf_counter() - t
        rows.append(
            {
                "case": "clamped_beam() path 0-18000x, 10 increments",
                "load_factor": 18000.0,
                "solver": solver,
                "seconds": tp,
                "over_two_cold_fire": tp / (2 * fire_cold),
                "compliance": path[-1].compliance,
                "converged": all(r.converged for r in path),
            }
        )
        if not quiet:
            print(
                f"load path, 10 increments, {solver}: {tp:.2f} s = {tp / (2 * fire_cold):.2f} x "
                f"two cold FIRE solves ({fire_cold:.2f} s each)",
                flush=True,
            )
    return rows


def sequence_cases(threads: int, quiet: bool, steps: int = 10) -> list[dict]:
    """Newton's preconditioners along an IESO sequence (8 % removals by energy) at 1x: the
    full beam (multigrid against the LU) and the half corner block (against AMG), and FIRE."""
    from hmps_solve import remove_lowest

    rows = []
    for name, model, other in (
        ("clamped_beam()", clamped_beam(), "lu"),
        ("corner_block(scale=0.5)", corner_block(scale=0.5), "amg"),
    ):
        m = model
        for _ in range(steps):
            fill = float(m.solid.mean())
            recs = {
                pc: run(f"{name} fill {fill:.3f}", m, 1.0, "newton", 1e-4, threads, pc)
                for pc in ("gmg", other)
            }
            recs["fire"] = run(f"{name} fill {fill:.3f}", m, 1.0, "fire", 1e-4, threads)
            for rec in recs.values():
                rows.append(rec | {"fill": fill})
            if not quiet:
                print(
                    f"{name} fill {fill:.3f}: gmg {recs['gmg']['seconds']:.2f} s "
                    f"({recs['gmg']['krylov_iterations']} CG), "
                    f"{other} {recs[other]['seconds']:.2f} s ({recs[other]['krylov_iterations']} "
                    f"CG), FIRE {recs['fire']['seconds']:.2f} s ({recs['fire']['iterations']} "
                    "steps)",
                    flush=True,
                )
            energy = (
                HMPSBackend(relaxation="newton", threads=threads)
                .solve(m, load_factor=1.0)
                .element_energy
            )
            m = remove_lowest(m, energy, 0.08)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--block", action="store_true", help="also the full corner block (280k particles)"
    )
    p.add_argument("--sizes", action="store_true", help="the clamped beam at scale 0.5, 1, 2 (1x)")
    p.add_argument("--reference", action="store_true", help="the beam cases at residual 1e-8 too")
    p.add_argument(
        "--warm",
        action="store_true",
        help="warm re-solves after a 5 % removal and the 10-increment load path",
    )
    p.add_argument(
        "--sequence",
        action="store_true",
        help=(
            "Newton's preconditioners along an IESO sequence of 8 %% removals (beam: gmg / lu, "
            "half block: gmg / amg)"
        ),
    )
    p.add_argument(
        "--lu",
        action="store_true",
        help="also Newton with K_0^-1 by sparse LU / AMG (the preconditioner before the multigrid)",
    )
    p.add_argument(
        "--repeat", type=int, default=1, help="rounds per case; each solver's fastest is kept"
    )
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    for solver in ("fire", "newton"):  # compile outside the timings
        HMPSBackend(relaxation=solver, threads=args.threads).solve(clamped_beam(scale=0.25))
    HMPSBackend(relaxation="newton", threads=args.threads, precondition="gmg").solve(
        clamped_beam(scale=0.5)
    )
    cases = [("clamped_beam()", clamped_beam(), a) for a in (1.0, 18000.0)]
    if args.block:
        block = corner_block()
        cases += [("corner_block()", block, a) for a in (1.0, 10000.0)]
    if args.sizes:
        cases += [(f"clamped_beam(scale={s:g})", clamped_beam(scale=s), 1.0) for s in (0.5, 2.0)]
    solvers = [("fire", "gmg"), ("newton", "gmg")] + ([("newton", "auto-k0")] if args.lu else [])
    rows = []
    for case, model, alpha in cases:
        best: dict[tuple[str, str], dict] = {}
        for _ in range(max(1, args.repeat)):
            for solver, pc in solvers:
                # Preconditioner's own rule
                kind = pc if pc != "auto-k0" else ("lu" if min(model.shape) <= 4 else "amg")
                rec = run(case, model, alpha, solver, 1e-4, args.threads, kind)
                if (solver, pc) not in best or rec["seconds"] < best[(solver, pc)]["seconds"]:
                    best[(solver, pc)] = rec
        fire = best[("fire", "gmg")]
        for key in solvers:
            rec = best[key] | {"fire_over_this": fire["seconds"] / best[key]["seconds"]}
            rows.append(rec)
            if not args.json:
                print(
                    f"{case} x{alpha:g} {rec['solver']} {rec['precondition']}: "
                    f"{rec['seconds']:.2f} s (FIRE / this {rec['fire_over_this']:.2f}), "
                    f"{rec['iterations']} iterations, "
                    f"{rec['krylov_iterations']} CG, {rec['force_evaluations']} force passes, C = "
                    f"{rec['compliance']:.8g} J",
                    flush=True,
                )
        if args.reference and case.startswith("clamped_beam()"):
            for solver in ("fire", "newton"):
                rec = run(case, model, alpha, solver, 1e-8, args.threads)
                rows.append(rec)
                if not args.json:
                    print(
                        f"  {solver} at 1e-8: C = {rec['compliance']:.10g} J "
                        f"({rec['seconds']:.1f} s)",
                        flush=True,
                    )
    if args.warm:
        rows += warm_cases(args.threads, args.json)
    if args.sequence:
        rows += sequence_cases(args.threads, args.json)
    emit(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
