"""Finite-deformation CA-IESO with the path judgement: what the judgement costs, and whether it
works.

1. the top-loaded clamped beam's small-deformation design (HMPS IESO, V_r 0.2, lambda 0.05),
   reused from ``OUT/small`` when there;
2. its failure load by the path judgement (HMPS, perfect model);
3. ``--cost``: on that design at 0.8x and 1.4x of it, a plain static solve (what an
   unjudged run does per analysis) against the judgement, with FIRE and with Newton-Krylov,
   side by side in one process;
4. CA-IESO from it at each ``--ratios`` x its failure load (lambda = lambda_CA = 0.01,
   ``--steps`` steps, the stability rule), timed with the judgement's share, certificate
   included.

    python benchmarks/stability.py [--scale 0.25] [--ratios 1.4,1.6] [--steps 60] [--cost] [--out
    runs/bench-stability]
        [--relaxation newton|fire] [--base LOAD_FACTOR]

``--base`` takes the small design's failure load as given (an earlier run's) instead of judging
it, so that runs with different solvers share their design loads.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from _common import machine

from voxel import io
from voxel.config import load_text

from hmps import HMPSBackend

from optimize.driver import run_in_folder
from optimize.stability import judge_path

BEAM = """
[model]
problem = "clamped_beam"
scale = {scale}
load_edge = "top"
load_width = {width}
[solver]
backend = "hmps"
load_factor = {alpha}
[solver.hmps]
relaxation = "{relax}"
[optimizer]
preset = "paper"
volume_ratio = 0.2
removal_rate = {rate}
ca_rate = {rate}
filter_radius = 3.0
steps = {steps}
stop_on_repeat = false
"""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", type=float, default=0.25)
    p.add_argument("--ratios", default="1.4,1.6")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument(
        "--load-width",
        type=int,
        default=0,
        help="mid-span load pad width in voxels (0: the point load)",
    )
    p.add_argument("--cost", action="store_true")
    p.add_argument(
        "--relaxation",
        default="fire",
        choices=("fire", "newton"),
        help="HMPS relaxation of the run (its judgements ramp with Newton-Krylov either way)",
    )
    p.add_argument(
        "--base", type=float, default=None, help="the small design's failure load factor, if known"
    )
    p.add_argument("--out", default="runs/bench-stability")
    args = p.parse_args()
    out = Path(args.out)
    small_dir = out / (
        f"small-{args.scale:g}" + (f"-pad{args.load_width}" if args.load_width else "")
    )
    cfg = load_text(
        BEAM.format(
            scale=args.scale, width=args.load_width, alpha=1.0, rate=0.05, steps=0, relax="fire"
        ),
        "small",
    )
    if not (small_dir / "best.npz").exists():
        run_in_folder(cfg, small_dir)
    model = cfg.build_model()
    design = io.load_design(small_dir / "best.npz", model).solid
    m = model.with_solid(design)
    hb = HMPSBackend(relaxation=args.relaxation)
    t = time.perf_counter()
    if args.base is None:
        # ~1.5x the failure (full 4 289x, quarter 960x): a short bracket
        v = judge_path(hb, m, 4500.0 * args.scale**1.1 * 1.5)
        base, kind = v.failure_factor, v.kind
    else:
        base, kind = args.base, "given"
    result: dict = {
        "machine": machine(),
        "scale": args.scale,
        "relaxation": args.relaxation,
        "small_design_failure": base,
        "kind": kind,
        "judge_s": time.perf_counter() - t,
    }
    print(f"small design fails at {base:.6g}x ({kind})", flush=True)
    if args.cost:
        cost = []
        for frac in (0.8, 1.4):
            a = frac * base
            rec = {"load": a, "fraction": frac}
            for relax in ("fire", "newton"):  # side by side in one process
                b = HMPSBackend(relaxation=relax)
                t = time.perf_counter()
                b.solve(m, load_factor=a)
                rec[f"plain_{relax}_s"] = time.perf_counter() - t
                t = time.perf_counter()
                jv = judge_path(b, m, a, newton=relax == "newton")
                rec[f"judged_{relax}_s"] = time.perf_counter() - t
                rec[f"verdict_{relax}"] = jv.summary()
                rec[f"solves_{relax}"] = jv.solves
            rec["ratio"] = rec["judged_fire_s"] / rec["plain_fire_s"]
            rec["judged_fire_over_newton"] = rec["judged_fire_s"] / rec["judged_newton_s"]
            cost.append(rec)
            print(json.dumps(cost[-1]), flush=True)
        result["cost"] = cost
    runs = []
    for ratio in (float(x) for x in args.ratios.split(",") if x):
        alpha = ratio * base
        c = load_text(
            BEAM.format(
                scale=args.scale,
                width=args.load_width,
                alpha=alpha,
                rate=0.01,
                steps=args.steps,
                relax=args.relaxation,
            ),
            f"ratio {ratio}",
        )
        t = time.perf_counter()
        opt = run_in_folder(
            c,
            out
            / (
                f"ca-{args.scale:g}-{ratio:g}"
                + (f"-pad{args.load_width}" if args.load_width else "")
                + ("-newton" if args.relaxation == "newton" else "")
            ),
            design,
            sys.argv,
        )
        wall = time.perf_counter() - t
        cert = opt.certificate
        rec = {
            "ratio": ratio,
            "load_factor": alpha,
            "analyses": opt.step,
            "wall_s": wall,
            "times": opt.times,
            "judgement_share": opt.times["analysis"] / wall,
            "best": opt.best,
            "stable_at_target": sum(1 for x in opt.targets if x.get("stable")),
            "designs_at_target": len(opt.targets),
            "certificate": None
            if cert is None
            else {
                "margin": cert.margin,
                "margin_hmps": cert.margin_hmps,
                "margin_fem": cert.margin_fem,
                "verdict": cert.verdict,
                "seconds": cert.seconds,
            },
        }
        runs.append(rec)
        print(json.dumps(rec), flush=True)
    result["runs"] = runs
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
