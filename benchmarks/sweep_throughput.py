"""Sweep throughput: points on Dask workers against one process (issue 27's target).

Run by hand, not in CI, on a quiet machine:

    python benchmarks/sweep_throughput.py OUT [--points 8] [--steps 112] [--workers 2] [--json
    R.json]

The sweep: ``--points`` quarter-beam finite-deformation points (the clamped beam at scale 0.25,
judged, ``[optimizer] steps`` CA-IESO steps after the target), load factors spread over
1 000x-1 300x (each point its own run).  Run twice into fresh folders, in one session:

* serially in this process with ``NUMBA_NUM_THREADS`` = the cores (the baseline: one run at a
  time using every core);
* on a ``LocalCluster`` of ``--workers`` processes of cores / workers numba threads each.

Reports both wall times and the throughput ratio (points per hour, Dask over serial), and the
scheduler's overhead per point: the same sweep run again on the cluster once every point is
finished (each task only reads its folder back), wall time over points, against the serial
re-read.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

from _common import machine

BASE = """[model]
problem = "clamped_beam"
scale = 0.25
[solver]
backend = "hmps"
load_factor = 1000.0
[optimizer]
volume_ratio = 0.2
removal_rate = 0.01
ca_rate = 0.01
steps = {steps}
"""


def sweep_file(folder: Path, points: int, steps: int) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "base.toml").write_text(BASE.format(steps=steps))
    loads = [round(1000.0 + 300.0 * i / max(1, points - 1), 1) for i in range(points)]
    (folder / "sweep.toml").write_text(
        'base = "base.toml"\n[grid]\n"solver.load_factor" = [' + ", ".join(map(str, loads)) + "]\n"
    )
    return folder / "sweep.toml"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path)
    p.add_argument("--points", type=int, default=8)
    p.add_argument("--steps", type=int, default=112)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", type=Path)
    a = p.parse_args()
    cores = os.cpu_count() or 1
    # the serial baseline uses every core (set before numba loads)
    os.environ["NUMBA_NUM_THREADS"] = str(cores)
    from optimize.sweep import load_sweep, local_client, run_sweep

    path = sweep_file(a.out, a.points, a.steps)
    sw = load_sweep(path)
    res = {
        "machine": machine(),
        "points": a.points,
        "steps": a.steps,
        "workers": a.workers,
        "threads_per_worker": max(1, cores // a.workers),
    }
    for d in ("serial", "dask"):
        shutil.rmtree(a.out / d, ignore_errors=True)
    t = time.perf_counter()
    rows_s = run_sweep(sw, a.out / "serial", progress=print)
    res["serial_s"] = time.perf_counter() - t
    client = local_client(a.workers)
    try:
        t = time.perf_counter()
        rows_d = run_sweep(sw, a.out / "dask", client, progress=print)
        res["dask_s"] = time.perf_counter() - t
        t = time.perf_counter()
        for pt in sw.points:  # every point finished: a task only reads its folder back
            (a.out / "dask" / "points" / pt.name / "failed.json").unlink(missing_ok=True)
        from voxel.config import dumps

        from optimize.sweep import run_point

        futs = [
            client.submit(
                run_point, dumps(pt.config), str(a.out / "dask" / "points" / pt.name), pure=False
            )
            for pt in sw.points
        ]
        client.gather(futs)
        res["dask_reread_per_point_s"] = (time.perf_counter() - t) / len(sw.points)
    finally:
        client.close()
        client.cluster.close()
    t = time.perf_counter()
    for pt in sw.points:
        run_point(dumps(pt.config), str(a.out / "serial" / "points" / pt.name))
    res["serial_reread_per_point_s"] = (time.perf_counter() - t) / len(sw.points)
    res["throughput_ratio"] = res["serial_s"] / res["dask_s"]
    res["same_results"] = [(r["point"], r["best_C_J"]) for r in rows_s] == [
        (r["point"], r["best_C_J"]) for r in rows_d
    ]
    print(json.dumps(res, indent=1))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
