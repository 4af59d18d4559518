"""Helpers shared by the hand-run benchmarks: machine description and robust timing."""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
import time
from collections.abc import Callable

import numpy as np


def machine() -> dict:
    """Where and when a benchmark ran."""
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "date": datetime.date.today().isoformat(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
    }


def timed(fn: Callable[[], object], repeats: int, inner: int = 1) -> dict:
    """Run ``fn`` ``repeats x inner`` times; the 10th, 50th and 90th percentile of one call [s].

    The machines are shared and noisy (identical runs differ by up to 2x): the 10th
    percentile is the best estimate of the code's own speed, the median what a user sees.
    """
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t) / inner)
    p10, p50, p90 = np.percentile(times, [10, 50, 90])
    return {"p10": float(p10), "p50": float(p50), "p90": float(p90)}


def emit(rows: list[dict], as_json: bool) -> None:
    """Finish a benchmark: the records as JSON (with the machine), or the machine line after a
    table."""
    if as_json:
        json.dump({"machine": machine(), "results": rows}, sys.stdout, indent=1)
        print()
    else:
        print(machine())
