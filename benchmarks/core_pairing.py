"""How much two one-thread processes slow each other on this machine (issue 27's throughput
ceiling).

Run by hand, on a quiet machine (nothing else running):

    python benchmarks/core_pairing.py [--repeat 3] [--json R.json]

A sweep on 2 workers x 1 thread can be at most ``2 x (a lone run's speed) / (a paired run's
speed)`` times faster than one run after another.  This script measures that pairing speed for
three kernels that need nothing from each other, each run as a fixed amount of work in a fresh
process, alone and then as two processes started together:

* ``python``: an interpreted integer loop (registers and L1 only: the cores' own speed);
* ``l2``: numpy ``a += b`` on two 256 KiB float64 arrays (each process's working set in its
  own core's 512 KiB-1 MiB L2);
* ``stream``: numpy ``a += b`` on two 64 MiB arrays (main memory, the shared path).

A pair's speed is (lone time) / (paired time), per process; 1.0 means the two cores do not slow
each other.  If even the ``python`` kernel, which touches no shared cache or memory, runs at
~0.8 when paired, the ceiling is the VM's (the host's scheduling of its virtual cores), and no
change to the solver's memory traffic can lift a 2-worker sweep above ``2 x 0.8``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from _common import machine

#: Work per kernel, sized for ~5 s alone on the 2-core AMD EPYC VM (2026-12-18): long against
#: process start-up (~0.1 s) and short enough for three repeats of three kernels in ~3 min.
WORK = {"python": 60_000_000, "l2": 400_000, "stream": 160}

KERNEL = r"""
import os, sys, time
import numpy as np
kind, n = sys.argv[1], int(sys.argv[2])
if kind == "python":
    t0 = time.perf_counter()
    s = 0
    for i in range(n):
        s += i & 7
elif kind == "l2":
    a = np.ones(32768); b = np.ones(32768)   # 256 KiB each
    t0 = time.perf_counter()
    for _ in range(n):
        a += b
else:
    a = np.ones(8 << 20); b = np.ones(8 << 20)  # 64 MiB each
    t0 = time.perf_counter()
    for _ in range(n):
        a += b
print(time.perf_counter() - t0)
"""


def _run(kind: str, copies: int) -> list[float]:
    """Seconds of ``copies`` processes of ``kind`` started together (each its own timing)."""
    env = dict(
        os.environ,
        OMP_NUM_THREADS="1",
        OPENBLAS_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
        NUMBA_NUM_THREADS="1",
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", KERNEL, kind, str(WORK[kind])],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        for _ in range(copies)
    ]
    return [float(p.communicate()[0]) for p in procs]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    out: dict = {"machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M:%S"), "kernels": {}}
    print("| kernel | alone [s] | paired [s] (each) | pair speed | 2-worker ceiling |")
    print("|---|---|---|---|---|")
    for kind in WORK:
        alone, paired = [], []
        for _ in range(args.repeat):  # interleaved, so that a drift of the host's load hits both
            alone += _run(kind, 1)
            paired += _run(kind, 2)
        # the lone run's best; the pairs' median
        a, b = (
            min(alone),
            sorted(paired)[len(paired) // 2],
        )
        speed = a / b
        out["kernels"][kind] = {
            "alone_s": alone,
            "paired_s": paired,
            "speed": speed,
            "ceiling": 2 * speed,
        }
        print(f"| {kind} | {a:.2f} | {b:.2f} | {speed:.3f} | {2 * speed:.2f}x |")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
