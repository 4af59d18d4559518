"""Calibration of the oscillation-suppression stiffness E_art: linear cantilevers of depth
2-8 voxels, tip deflection over Timoshenko's (Cowper's shear factor), for several E_art / E.

Square cross-sections h x h voxels, free length 5 h, a 2-voxel clamped block, tip load
spread evenly over the tip face, FIRE to a residual of 1e-7.

    python benchmarks/hmps_eart.py [--ratios 0,0.05,0.1,0.15,0.2] [--depths 2,4,6,8]
"""

from __future__ import annotations

import argparse
import sys

from _common import machine

from voxel import STEEL
from voxel.problems import cantilever

from hmps import HMPSBackend

from validation.cantilever import timoshenko_tip, tip


def ratio(depth: int, e_art: float, aspect: int = 5) -> float:
    m = cantilever(aspect * depth, depth, depth)
    r = HMPSBackend(E_art_ratio=e_art, tol=1e-7).solve(m)
    l0 = m.l0
    return tip(m, r.u) / timoshenko_tip(
        aspect * depth * l0, depth * l0, depth * l0, 1.0, STEEL.E, STEEL.nu
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ratios", default="0,0.05,0.1,0.15,0.2,0.3")
    p.add_argument("--depths", default="2,4,6,8")
    args = p.parse_args()
    ratios = [float(x) for x in args.ratios.split(",")]
    depths = [int(x) for x in args.depths.split(",")]
    print("| E_art / E | " + " | ".join(f"depth {d}" for d in depths) + " | mean abs. error |")
    print("|---|" + "---|" * (len(depths) + 1))
    for ea in ratios:
        vals = [ratio(d, ea) for d in depths]
        err = sum(abs(v - 1.0) for v in vals) / len(vals)
        print(
            f"| {ea:g} | " + " | ".join(f"{v:.3f}" for v in vals) + f" | {100 * err:.1f} % |",
            flush=True,
        )
    print(machine())
    return 0


if __name__ == "__main__":
    sys.exit(main())
