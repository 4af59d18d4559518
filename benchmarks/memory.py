"""Peak resident memory and wall time of each stage of an analysis, per voxel, on the solid
corner block refined: scales 0.5, 1 and 2 of the paper's 94 x 30 x 94 at the same physical size
(``l0 = 1 mm / scale``), the same 25 N on the same 4 mm x 4 mm pad (``load_width = 4 scale``).

    python benchmarks/memory.py [--scales 0.5 1 2] [--stages build lattice ...] [--threads T]
                                [--load-factor 10000] [--json]

Every (stage, scale) runs in a fresh child process: it imports, compiles the numba kernels on
the block at scale 0.2 (so that neither the imports nor the JIT count as the stage's), then
builds the model and runs the stage.  The child reports its resident memory before the stage
(``VmRSS``) and its peak (``VmHWM``, which the kernel keeps per process).  The per-voxel figure
is the slope of the peak over the voxel count, a least-squares line over the scales; the fixed
part (the interpreter, numpy, scipy, numba's code) is its intercept.

Stages (each includes the model it needs, so each peak is that of a process that does it):

``build``      the voxel model (:func:`voxel.problems.corner_block`)
``lattice``    the HMPS particle lattice (:func:`hmps.lattice.build_lattice`)
``newton``     one HMPS static solve (Newton-Krylov with the voxel multigrid) at the load
``judge``      one HMPS judgement on the load path (:func:`optimize.stability.judge_path`,
               the ramp, its tangent eigen-solves by LOBPCG)
``linear``     fem-linear by GMG-CG
``tl``         fem-tl at the load
``arbiter``    the arbiter's k = 2: fem-linear on the model refined twice
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np
from _common import emit

STAGES = ("build", "lattice", "newton", "judge", "linear", "tl", "arbiter")


def _status_kib(field: str) -> int:
    """A ``/proc/self/status`` field in KiB (``VmRSS``, ``VmHWM``)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def _model(scale: float):  # noqa: ANN202
    from voxel.problems import corner_block

    return corner_block(scale=scale, l0=1e-3 / scale, load_width=int(round(4 * scale)) // 2 * 2)


def _run(stage: str, model: Any, alpha: float) -> dict:
    """Run ``stage`` on ``model``; the numbers it reports (iterations, compliance)."""
    if stage == "build":
        return {}
    if stage == "lattice":
        from hmps.lattice import build_lattice

        lat = build_lattice(model)
        return {"particles": lat.n_particles, "bonds": lat.n_bonds}
    if stage == "newton":
        from hmps import HMPSBackend

        r = HMPSBackend().solve(model, load_factor=alpha)
        keys = ("newton_iterations", "krylov_iterations", "precondition_s", "converged")
        return {"compliance": r.compliance} | {k: r.info[k] for k in keys}
    if stage == "judge":
        from hmps import HMPSBackend

        from optimize.stability import judge_path

        v = judge_path(HMPSBackend(), model, alpha)
        return {"stable": bool(v.stable), "solves": v.solves, "eigensolves": v.eigensolves}
    if stage == "linear":
        from fem_reference import LinearFEMBackend

        r = LinearFEMBackend(linear_solver="gmg").solve(model, load_factor=alpha)
        keys = ("solver", "cg_iterations", "assemble_s", "solve_s")
        return {"compliance": r.compliance} | {k: r.info[k] for k in keys}
    if stage == "tl":
        from fem_reference import TotalLagrangianBackend

        r = TotalLagrangianBackend().solve(model, load_factor=alpha)
        keys = ("newton_iterations", "increments")
        return {"compliance": r.compliance} | {k: r.info.get(k) for k in keys}
    if stage == "arbiter":
        from validation.arbiter import arbiter

        a = arbiter(model, ks=(2,))
        return {"compliance": a.compliance[2], "dofs": a.dofs[2]}
    raise ValueError(f"unknown stage {stage!r}")


def child(stage: str, scale: float, alpha: float) -> dict:
    """One measurement in this (fresh) process."""
    _run(stage, _model(0.2), alpha)  # imports and numba compilation outside the measurement
    base = _status_kib("VmRSS")
    t = time.perf_counter()
    model = _model(scale)
    out = _run(stage, model, alpha)
    return {
        "stage": stage,
        "scale": scale,
        "voxels": model.n_voxels,
        "base_mib": base / 1024,
        "peak_mib": _status_kib("VmHWM") / 1024,
        "seconds": time.perf_counter() - t,
    } | out


def slope(rows: list[dict]) -> tuple[float, float]:
    """Least-squares peak = a + b N over ``rows``: (b [KiB/voxel], a [MiB])."""
    n = np.array([r["voxels"] for r in rows], dtype=float)
    peak = np.array([r["peak_mib"] for r in rows]) * 1024.0
    b, a = np.polyfit(n, peak, 1)
    return float(b), float(a / 1024.0)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scales", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    p.add_argument("--load-factor", type=float, default=10000.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--child", nargs=2, metavar=("STAGE", "SCALE"), help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if args.child:
        import numba

        numba.set_num_threads(args.threads)
        print(json.dumps(child(args.child[0], float(args.child[1]), args.load_factor)))
        return 0
    rows = []
    for stage in args.stages:
        for s in args.scales:
            cmd = [sys.executable, __file__, "--child", stage, str(s)]
            cmd += ["--load-factor", str(args.load_factor), "--threads", str(args.threads)]
            res = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
            if res.returncode:
                print(f"{stage} at {s}: failed\n{res.stderr[-2000:]}", file=sys.stderr)
                continue
            row = json.loads(res.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(
                f"{stage:8s} scale {s:4g} {row['voxels']:9d} voxels  peak {row['peak_mib']:8.0f} "
                f"MiB (base {row['base_mib']:4.0f})  {row['seconds']:7.1f} s  "
                + " ".join(f"{k}={v}" for k, v in row.items() if k not in _SHOWN),
                flush=True,
            )
        mine = [r for r in rows if r["stage"] == stage]
        if len(mine) >= 2:
            b, a = slope(mine)
            print(f"{stage:8s} slope {b:.3f} KiB/voxel, intercept {a:.0f} MiB", flush=True)
    if args.json:
        emit(rows, True)
    return 0


_SHOWN = {"stage", "scale", "voxels", "base_mib", "peak_mib", "seconds"}

if __name__ == "__main__":
    sys.exit(main())
