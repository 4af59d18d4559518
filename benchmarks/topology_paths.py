"""How robust is each backend's IESO path on the corner block? (issue 25, run by hand, not in CI)

    python benchmarks/topology_paths.py OUT --scale 1.0 --runs fem-linear hmps hmps:rb=3.1 \\
        hmps:avg fem-linear:avg hmps:sensitivity=removal [--arbiter]

Each run is the topology study's corner-block IESO (V_r 0.05, lambda = lambda_CA = 0.05, r_b 3,
20 CA steps; at scales below 0.5 V_r 0.1 and no CA steps, as the study's smoke case), unjudged
(``stability = "off"``: the study's judged HMPS runs are stable at every step, so they rank
alike), into ``OUT/<name>`` (resumable).  A run is ``BACKEND[:OPTION...]`` with options
``rb=R`` (filter radius), ``avg`` (``history_average = true``) and ``sensitivity=S`` (HMPS's
``shares`` / ``removal``).  Then every best design is analysed by HMPS (default settings) and by
fem-linear and compared with the first run's: both compliances as ratios, and the IoU (and the
top view's); ``--arbiter`` adds each design's refined-FEM compliance at k = 1, 2, 3
(:func:`validation.arbiter.cached_arbiter`, kept in the run folder; ~10 min and 12.8 GB a design
at full scale: run them one at a time).

The numbers of benchmarks/RESULTS.md "The HMPS designs at full scale" came from these runs
(made there by hand-written scripts with the same settings).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from _common import machine

from voxel import DESIGN, io
from voxel.config import load_text

from hmps import HMPSBackend

from fem_reference import LinearFEMBackend

from optimize.driver import run_in_folder

from validation.arbiter import cached_arbiter
from validation.topology import CASES, design_iou, ieso_config

log = logging.getLogger("topology_paths")


def run_config(spec: str, scale: float):  # noqa: ANN201
    """The configuration of one run ``BACKEND[:OPTION...]`` (module docstring)."""
    backend, *opts = spec.split(":")
    rb, avg, hmps = 3.0, False, ""
    for o in opts:
        if o == "avg":
            avg = True
        elif o.startswith("rb="):
            rb = float(o[3:])
        elif o.startswith("sensitivity="):
            hmps = f'[solver.hmps]\nsensitivity = "{o.split("=", 1)[1]}"\n'
        else:
            raise SystemExit(f"{spec}: unknown option {o!r} (rb=R, avg, sensitivity=S)")
    # the study's half and full block from scale 0.5 up; below it its smoke case (CASES)
    _, _, volume, rate, steps = next(
        c for c in CASES["half-3d" if scale >= 0.5 else "smoke"] if c[0] == "corner_block"
    )
    extra = f'history_average = {"true" if avg else "false"}\nstability = "off"\n'
    return ieso_config(
        "corner_block", scale, volume, rate, steps, backend, hmps, extra=extra, filter_radius=rb
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path)
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument("--runs", nargs="+", default=["fem-linear", "hmps"])
    p.add_argument(
        "--arbiter", action="store_true", help="also each design's arbiter (k = 1, 2, 3)"
    )
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    folders = {}
    for spec in a.runs:
        folder = a.out / spec.replace(":", "_").replace("=", "")
        t = time.perf_counter()
        run_in_folder(
            run_config(spec, a.scale), folder, command=["topology_paths.py", spec], resume=True
        )
        log.info("%s: %.0f s", spec, time.perf_counter() - t)
        folders[spec] = folder
    m = load_text(f'[model]\nproblem = "corner_block"\nscale = {a.scale}\n').build_model()
    design = m.kind == DESIGN
    hb, fb = HMPSBackend(), LinearFEMBackend()
    rows, ref = {}, None
    for spec, folder in folders.items():
        d = m.with_solid(io.load_design(folder / "best.npz").solid)
        row = {"hmps_C": hb.solve(d).compliance, "fem_C": fb.solve(d).compliance}
        if a.arbiter:
            row["arbiter_C"] = cached_arbiter(d, (1, 2, 3), folder / "arbiter.npz").compliance_inf
        ref = ref or (d, row)
        row["iou"], row["iou_top"] = design_iou(d.solid & design, ref[0].solid & design)
        rows[spec] = row
    keys = ["hmps_C", "fem_C"] + (["arbiter_C"] if a.arbiter else [])
    print(
        f"\n| run | {' | '.join(k + ' [J] (/ first)' for k in keys)} | IoU with the first (top "
        "view) |"
    )
    print("|---|" + "---|" * (len(keys) + 1))
    for spec, row in rows.items():
        cells = " | ".join(f"{row[k]:.5g} ({row[k] / ref[1][k]:.4f})" for k in keys)
        print(f"| {spec} | {cells} | {row['iou']:.3f} ({row['iou_top']:.3f}) |")
    (a.out / "topology_paths.json").write_text(
        json.dumps({"machine": machine(), "scale": a.scale, "runs": rows}, indent=1)
    )


if __name__ == "__main__":
    main()
