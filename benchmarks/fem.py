"""Voxel FEM timings: the full clamped beam (linear; TL at 18 000x), the full corner block (linear),
the 3D solvers and the 3D finite-deformation solves.

The corner block runs in a child process so that its peak memory (ru_maxrss) is its own.

    python benchmarks/fem.py [--block [--block-solver auto|amg|gmg|both]] [--solvers] [--tl3d
    [--half-direct]] [--json]

``--solvers``: the solid corner block, linear, at scales 0.2 / 0.3 / 0.5 (and 1.0 with
``--block``) by nested-dissection LU (not at 1.0), AMG-CG and GMG-CG, in one run (issue 13's
table in docs/fem.md).  ``--tl3d``: fem-tl and hmps at 10 000x on the block at scale 0.3 with
the tent pad and with a 4 x 4 pad, and on the half block with the 4 x 4 pad
(``--half-direct``: also by LU, minutes).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

from _common import emit

from voxel.problems import clamped_beam, corner_block

from fem_reference import LinearFEMBackend, TotalLagrangianBackend


def beam() -> list[dict]:
    m = clamped_beam()
    LinearFEMBackend().solve(clamped_beam(scale=0.25))  # compile the numba kernels first
    t = time.perf_counter()
    r = LinearFEMBackend().solve(m)
    lin = {
        "case": "clamped_beam() linear",
        "seconds": time.perf_counter() - t,
        "assemble_s": r.info["assemble_s"],
        "solve_s": r.info["solve_s"],
        "dofs": r.info["dofs"],
        "compliance": r.compliance,
    }
    TotalLagrangianBackend().solve(clamped_beam(scale=0.25), load_factor=100.0)
    t = time.perf_counter()
    r = TotalLagrangianBackend().solve(m, load_factor=18000.0)
    tl = {
        "case": "clamped_beam() TL x18000",
        "seconds": time.perf_counter() - t,
        "increments": r.info["increments"],
        "newton_iterations": r.info["newton_iterations"],
        "assemble_s_per_iteration": r.info["assemble_s"] / (r.info["newton_iterations"] + 1),
        "solve_s_per_iteration": r.info["solve_s"] / r.info["newton_iterations"],
        "compliance": r.compliance,
        "max_u_mm": 1e3 * r.max_displacement,
        "residuals": r.info["residuals"],
    }
    return [lin, tl]


def block_child(solver: str = "auto") -> dict:
    m = corner_block()
    LinearFEMBackend(linear_solver=solver).solve(corner_block(scale=0.2))
    t = time.perf_counter()
    r = LinearFEMBackend(linear_solver=solver).solve(m)
    return {
        "case": f"corner_block() linear, {solver}",
        "seconds": time.perf_counter() - t,
        "assemble_s": r.info["assemble_s"],
        "solve_s": r.info["solve_s"],
        "solver": r.info["solver"],
        "cg_iterations": r.info.get("cg_iterations"),
        "dofs": r.info["dofs"],
        "compliance": r.compliance,
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }


def solvers(scales: tuple[float, ...]) -> list[dict]:
    """The solid block's linear solve by each method (LU only up to half scale)."""
    LinearFEMBackend(linear_solver="gmg").solve(corner_block(scale=0.2))  # compile
    rows = []
    for s in scales:
        m = corner_block(scale=s)
        for method in ("direct", "amg", "gmg"):
            if method == "direct" and s > 0.5:
                continue
            t = time.perf_counter()
            r = LinearFEMBackend(linear_solver=method).solve(m)
            rows.append(
                {
                    "case": f"corner_block({s:g}) linear",
                    "method": method,
                    "dofs": r.info["dofs"],
                    "seconds": time.perf_counter() - t,
                    "assemble_s": r.info["assemble_s"],
                    "solve_s": r.info["solve_s"],
                    "cg_iterations": r.info.get("cg_iterations"),
                    "compliance": r.compliance,
                }
            )
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


def tl3d(half_direct: bool) -> list[dict]:
    """fem-tl (auto and LU) and hmps at 10 000x on the 3D block: the tent pad and a 4 x 4 pad."""
    from hmps import HMPSBackend  # noqa: PLC0415

    TotalLagrangianBackend().solve(corner_block(scale=0.2, load_width=4), 1000.0)  # compile
    HMPSBackend().solve(corner_block(scale=0.2, load_width=4), 1000.0)
    cases = [
        (0.3, 0, "auto"),
        (0.3, 0, "direct"),
        (0.3, 4, "auto"),
        (0.3, 4, "direct"),
        (0.5, 4, "auto"),
    ]
    if half_direct:
        cases.append((0.5, 4, "direct"))
    rows = []
    for s, w, method in cases:
        m = corner_block(scale=s, load_width=w)
        t = time.perf_counter()
        r = TotalLagrangianBackend(linear_solver=method).solve(m, 10000.0)
        i = r.info
        rows.append(
            {
                "case": f"corner_block({s:g}{f', pad {w}' if w else ', tent'}) fem-tl x10000",
                "method": method,
                "dofs": i["dofs"],
                "seconds": time.perf_counter() - t,
                "converged": r.converged,
                "reached": i["reached_load_factor"],
                "increments": i["increments"],
                "newton_iterations": i["newton_iterations"],
                "cuts": i["cuts"],
                "cg_iterations": i["cg_iterations"],
                "lu_solves": i["lu_solves"],
                "compliance": r.compliance,
                "min_jacobian": i["min_jacobian"],
            }
        )
        print(rows[-1], flush=True)
        if method == "auto":
            t = time.perf_counter()
            h = HMPSBackend().solve(m, 10000.0)
            rows.append(
                {
                    "case": rows[-1]["case"].replace("fem-tl", "hmps"),
                    "method": "newton",
                    "seconds": time.perf_counter() - t,
                    "converged": h.converged,
                    "compliance": h.compliance,
                }
            )
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--block", action="store_true", help="also the full corner block (child process)"
    )
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--block-solver",
        default="auto",
        choices=("auto", "amg", "gmg", "both"),
        help="the full block's linear solver (both: AMG then auto, one child each)",
    )
    p.add_argument(
        "--solvers", action="store_true", help="the 3D solver table (LU-ND / AMG-CG / GMG-CG)"
    )
    p.add_argument("--tl3d", action="store_true", help="fem-tl and hmps at 10 000x on the 3D block")
    p.add_argument(
        "--half-direct", action="store_true", help="with --tl3d: also the half block by LU"
    )
    p.add_argument("--block-child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.block_child:
        print(json.dumps(block_child(args.block_solver)))
        return 0
    rows = beam()
    if args.solvers:
        rows += solvers((0.2, 0.3, 0.5))
    if args.tl3d:
        rows += tl3d(args.half_direct)
    if args.block:
        for solver in ("amg", "auto") if args.block_solver == "both" else (args.block_solver,):
            out = subprocess.run(
                [sys.executable, __file__, "--block-child", "--block-solver", solver],
                capture_output=True,
                text=True,
                check=True,
            )
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(rows[-1], file=sys.stderr, flush=True)
    if not args.json:
        for r in rows:
            print(
                {k: (float(f"{v:.6g}") if isinstance(v, float) else v) for k, v in r.items()},
                flush=True,
            )
    emit(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
