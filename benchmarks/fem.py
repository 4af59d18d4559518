"""Voxel FEM timings: the full clamped beam (linear; TL at 18 000x) and the full corner block (linear).

The corner block runs in a child process so that its peak memory (ru_maxrss) is its own.

    python benchmarks/fem.py [--block] [--json]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

from _common import emit
from fem_reference import LinearFEMBackend, TotalLagrangianBackend
from voxel.problems import clamped_beam, corner_block


def beam() -> list[dict]:
    m = clamped_beam()
    LinearFEMBackend().solve(clamped_beam(scale=0.25))  # compile the numba kernels first
    t = time.perf_counter()
    r = LinearFEMBackend().solve(m)
    lin = {"case": "clamped_beam() linear", "seconds": time.perf_counter() - t, "assemble_s": r.info["assemble_s"], "solve_s": r.info["solve_s"], "dofs": r.info["dofs"], "compliance": r.compliance}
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


def block_child() -> dict:
    m = corner_block()
    LinearFEMBackend().solve(corner_block(scale=0.2))
    t = time.perf_counter()
    r = LinearFEMBackend().solve(m)
    return {
        "case": "corner_block() linear",
        "seconds": time.perf_counter() - t,
        "assemble_s": r.info["assemble_s"],
        "solve_s": r.info["solve_s"],
        "solver": r.info["solver"],
        "cg_iterations": r.info.get("cg_iterations"),
        "dofs": r.info["dofs"],
        "compliance": r.compliance,
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--block", action="store_true", help="also the full corner block (child process)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--block-child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.block_child:
        print(json.dumps(block_child()))
        return 0
    rows = beam()
    if args.block:
        out = subprocess.run([sys.executable, __file__, "--block-child"], capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    if not args.json:
        for r in rows:
            print({k: (float(f"{v:.6g}") if isinstance(v, float) else v) for k, v in r.items()}, flush=True)
    emit(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
