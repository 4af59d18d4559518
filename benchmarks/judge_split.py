"""One path judgement of a design, timed by its parts (issue 23: a full-block design at 10 000x <=
30 s).

The design: a design file (``--design``, a ``best.npz`` of any scale of the same problem: a
coarser one is refined voxel by voxel, each voxel becoming 2 x 2 x 2 at half scale), or the
problem's small-deformation design made here at ``--from-scale`` and refined.  The parts:
the tangent set-up (``TangentModes``: the lattice and the K_0 preconditioner), the linear
response, the static solves, the tangent rates, the eigenvalue solves.

    python benchmarks/judge_split.py [--problem corner_block] [--scale 1.0] [--load-width 4]
        [--load-factor 10000] [--design runs/.../best.npz] [--from-scale 0.5] [--out
        runs/bench-judge]
        [--newton-pc auto|gmg|amg|lu] [--one-blas on|off] [--run DIR --steps 0,20,59]

``--run DIR --steps ...``: the designs of those steps of a run folder instead (refined as
above), one judgement each, a JSON line each: the per-step cost profile of a run at another
scale (the full-block Case 1 run, from its half-scale run's designs).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from _common import machine

from voxel import io
from voxel.config import load_text

from hmps import HMPSBackend

from optimize import stability, tangent

from validation.cases import model_text, small_design


def refine(solid: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """A coarse design on a finer grid of ``shape``: each fine voxel takes the coarse voxel
    its centre falls in (nearest, mirror-symmetric when both grids are)."""
    idx = [
        np.minimum(((np.arange(n) + 0.5) * c / n).astype(int), c - 1)
        for n, c in zip(shape, solid.shape)
    ]
    return solid[np.ix_(*idx)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--problem", default="corner_block")
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument("--load-width", type=int, default=4)
    p.add_argument("--load-factor", type=float, default=10000.0)
    p.add_argument("--design", default=None)
    p.add_argument("--from-scale", type=float, default=0.5)
    p.add_argument("--out", default="runs/bench-judge")
    p.add_argument(
        "--newton-pc",
        choices=("auto", "gmg", "amg", "lu"),
        default="auto",
        help="the static solves' preconditioner (HMPSBackend precondition)",
    )
    p.add_argument(
        "--one-blas",
        choices=("on", "off"),
        default="on",
        help=(
            "one BLAS thread in the linear solves and eigensolves "
            "(optimize.tangent.ONE_BLAS_THREAD)"
        ),
    )
    p.add_argument("--run", default=None, help="a run folder: judge the designs of --steps of it")
    p.add_argument("--steps", default="0")
    args = p.parse_args()
    tangent.ONE_BLAS_THREAD = args.one_blas == "on"
    model = load_text(
        model_text(args.problem, args.scale, args.load_width), "<judge>"
    ).build_model()
    if args.run:
        from voxel.config import load as load_config

        from optimize import runfolder as rf

        run_model = load_config(Path(args.run) / "config.resolved.toml").build_model()
        for step in (int(k) for k in args.steps.split(",")):
            rec = judge_one(args, model, rf.design_of_step(Path(args.run), step, run_model))
            print(json.dumps(rec | {"run": args.run, "step": step}), flush=True)
        return 0
    if args.design:
        solid = io.load_design(Path(args.design)).solid
    else:
        solid = small_design(
            args.problem,
            args.from_scale,
            args.load_width,
            Path(args.out) / f"small-{args.from_scale:g}",
        ).solid
    print(json.dumps(judge_one(args, model, solid), indent=1))
    return 0


def judge_one(args: argparse.Namespace, model, solid: np.ndarray) -> dict:  # noqa: ANN001
    """One timed judgement of ``solid`` (refined to ``model``'s grid if coarser)."""
    if solid.shape != model.shape:
        solid = refine(solid, model.shape)
        # a centre that falls on a coarse voxel boundary rounds one way: mirror it
        for axis in model.symmetry:
            solid = solid | np.flip(solid, axis="xyz".index(axis))
    solid = (solid | (model.kind == 1)) & (model.kind != 2)  # fixed solid kept, fixed void cleared
    m = model.with_solid(solid)
    spent: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)

    def timer(name, fn):  # noqa: ANN001, ANN202
        def wrapped(*a, **k):  # noqa: ANN002, ANN003, ANN202
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[name] += time.perf_counter() - t
                counts[name] += 1

        return wrapped

    TM = stability.TangentModes
    init, lin, rate, low = TM.__init__, TM.linear_response, TM.rate, TM.lowest
    TM.__init__ = timer("set-up (lattice, K_0 preconditioner)", init)
    TM.linear_response = timer("linear response", lin)
    TM.rate = timer("tangent rates", rate)
    TM.lowest = timer("eigenvalues (LOBPCG)", low)
    b = HMPSBackend(precondition=args.newton_pc)
    b.solve = timer("static solves (Newton-Krylov)", b.solve)
    t = time.perf_counter()
    v = stability.judge_path(b, m, args.load_factor)
    total = time.perf_counter() - t
    rec = {
        "machine": machine(),
        "model": m.name,
        "voxels": int(m.solid_count),
        "volume": float(m.design_solid_count / max(int(np.count_nonzero(m.kind == 0)), 1)),
        "load_factor": args.load_factor,
        "newton_pc": args.newton_pc,
        "one_blas": args.one_blas,
        "verdict": v.summary(),
        "lowest_eigenvalue": v.lowest_eigenvalue,
        "total_s": total,
        "parts_s": dict(spent),
        "calls": dict(counts),
        "other_s": total - sum(spent.values()),
    }
    (
        stability.TangentModes.__init__,
        stability.TangentModes.linear_response,
        stability.TangentModes.rate,
        stability.TangentModes.lowest,
    ) = init, lin, rate, low
    return rec


if __name__ == "__main__":
    sys.exit(main())
