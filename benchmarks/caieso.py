"""The paper's clamped-beam CA-IESO runs, timed with the split analysis / update / output.

1. small deformation (V_r 0.2, lambda 0.05, r_b 3), IESO to the target, with ``fem-linear``
   and with ``hmps``;
2. ``--finite``: CA-IESO from the hmps small-deformation design at 18 000x, lambda =
   lambda_CA = 0.01, 112 steps, with ``hmps``.

    python benchmarks/caieso.py [--finite] [--out runs/bench] [--backends
    fem-linear,hmps,hmps:newton]

``hmps:RELAXATION`` runs the HMPS backend with that ``[solver.hmps] relaxation``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from _common import machine

from voxel import io
from voxel.config import load

from optimize.driver import run_in_folder


def run(cfg, out: Path, initial=None) -> dict:  # noqa: ANN001
    t = time.perf_counter()
    opt = run_in_folder(cfg, out, initial, sys.argv)
    wall = time.perf_counter() - t
    return {
        "run": str(out),
        "backend": cfg.solver.backend,
        "load_factor": cfg.solver.load_factor,
        "steps": opt.step,
        "wall_s": wall,
        "times": opt.times,
        "best": opt.best,
        "stop": opt.stop_reason,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--finite", action="store_true")
    p.add_argument("--out", default="runs/bench")
    p.add_argument("--backends", default="fem-linear,hmps")
    args = p.parse_args()
    base = load(Path(__file__).resolve().parents[1] / "examples" / "clamped_beam.toml")
    results = []
    for spec in args.backends.split(","):
        backend, _, relax = spec.partition(":")
        solver = dataclasses.replace(base.solver, backend=backend)
        if relax:
            solver = dataclasses.replace(
                solver, hmps=dataclasses.replace(solver.hmps, relaxation=relax)
            )
        cfg = dataclasses.replace(base, solver=solver)
        print(f"small deformation, {spec}", flush=True)
        results.append(
            run(cfg, Path(args.out) / f"small-{spec.replace(':', '-')}") | {"spec": spec}
        )
        print(json.dumps(results[-1]), flush=True)
    if args.finite:
        start = io.load_design(Path(args.out) / "small-hmps" / "best.npz").solid
        # the paper ran 112 steps whatever repeated: stop_on_repeat off
        opt = dataclasses.replace(
            base.optimizer, removal_rate=0.01, ca_rate=0.01, steps=112, stop_on_repeat=False
        )
        cfg = dataclasses.replace(
            base,
            solver=dataclasses.replace(base.solver, backend="hmps", load_factor=18000.0),
            optimizer=opt,
        )
        print("finite deformation 18 000x, hmps, 112 CA-IESO steps", flush=True)
        results.append(run(cfg, Path(args.out) / "finite-hmps", initial=start))
        print(json.dumps(results[-1]), flush=True)
    print(json.dumps({"machine": machine(), "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
