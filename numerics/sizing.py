"""How much memory and time a model needs, before it is built.

The memory estimate is a straight line in the voxels of the box (every voxel solid: the first
analysis of a run is the full domain), one line per backend and kind of use (:data:`KINDS`):
a fixed part (the interpreter, numpy, scipy, numba's code, the multigrid's coarsest LU) and a
slope.  The lines are least-squares fits of the peak resident memory of ``hmps-topopt analyze``
and of short runs on the solid corner block refined to scales 0.5, 1 and 2 (34 560, 265 080 and
2 120 640 voxels; ``benchmarks/size_guard.py``, which also prints each estimate over its measured
peak; docs/scaling.md has the table).  The times are rough (x2 either way on a shared machine);
the memory is what the guard acts on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from voxel.untrusted import (  # where the file readers bound what a file may declare
    available_memory,
    bytes_text,
)

#: The kinds of run an estimate is for: one analysis (``analyze``), a CA-IESO run (its peak is
#: the first, solid design's analysis and ranking), a judged CA-IESO run (each design loaded
#: along its path, with the tangent's eigen-solves: ``hmps`` and ``fem-tl`` only).
KINDS = ("analysis", "run", "judged")
#: The backends with an estimate.
BACKENDS = ("hmps", "fem-linear", "fem-tl")
#: Peak resident memory = fixed [MiB] + slope [KiB/voxel] x voxels, by (backend, kind): the
#: least-squares lines of the peaks of ``hmps-topopt analyze`` and short runs on the solid
#: corner block refined (``benchmarks/size_guard.py``; docs/scaling.md has the table).
MEMORY: dict[tuple[str, str], tuple[float, float]] = {
    ("hmps", "analysis"): (210.0, 1.19),  # peaks 246 / 524 / 2 681 MiB
    ("hmps", "run"): (292.0, 1.44),  # 300 / 710 / 3 263 MiB
    ("hmps", "judged"): (299.0, 2.54),  # 384 / 955 MiB (scales 0.5 and 1)
    ("fem-linear", "analysis"): (201.0, 0.55),  # 223 / 340 / 1 335 MiB
    ("fem-linear", "run"): (257.0, 0.71),  # 275 / 447 / 1 732 MiB
    ("fem-tl", "analysis"): (206.0, 3.74),  # 330 / 1 176 / 7 943 MiB
    ("fem-tl", "run"): (245.0, 3.97),  # 257 / 386 / 1 272 MiB (scales 0.25, 0.5, 1)
    ("fem-tl", "judged"): (236.0, 18.9),  # 321 / 875 MiB (scales 0.25 and 0.5)
}
#: Seconds per voxel of one analysis, per backend: ``hmps-topopt analyze`` on the half and full
#: corner block at 10 000x, before the leaner solves (benchmarks/RESULTS.md, "The FEM reference
#: at 3D scale: the load pad"; rough, x2 either way on this shared machine).
SECONDS_PER_VOXEL = {"hmps": 42e-6, "fem-linear": 77e-6, "fem-tl": 260e-6}
#: A judged analysis takes several solves: time x5 (measured 4-6 solves per judged design on
#: the half block's 10 000x run).
JUDGED_TIME = 5.0
#: A run's mean step against :func:`estimate`'s seconds per analysis: a run's analyses start
#: from the design before and shrink with the volume.  Measured on the 2-core VM
#: (benchmarks/RESULTS.md, "The full block's Case 1 run in the reference pencil"; the half
#: block's: "Measurements cited by the code"): the full block's judged Case 1 run, 1 854 s for
#: 110 steps against 55.7 s an analysis (0.30); the half block's, ~350 s for 110 steps against
#: 7.3 s (0.44).
RUN_STEP_FRACTION = 0.4
#: ... and a judged step whose design fails near its load narrows the failure with 8-14 solves:
#: the full block's Case 2 at the target, 159 s a step against its run's 20-50 s.
FAILING_STEP_FACTOR = 10.0


@dataclass(frozen=True)
class Estimate:
    """Memory [bytes] and time [s] of one analysis of a voxel box, and what the machine has."""

    voxels: int
    backend: str
    memory: float
    seconds: float
    available: float | None  # bytes the machine can give now (None: unknown)

    @property
    def fits(self) -> bool:
        """Whether the memory estimate is within what is available (True when unknown)."""
        return self.available is None or self.memory <= self.available

    def line(self) -> str:
        """One line for ``show`` and the refusal."""
        have = f", {bytes_text(self.available)} available" if self.available is not None else ""
        n = f"{self.voxels:,}".replace(",", " ")
        return (
            f"{self.backend} on {n} voxels needs about {bytes_text(self.memory)} of memory{have}; "
            f"roughly {duration_text(self.seconds)} per analysis"
        )


def estimate(
    shape: tuple[int, int, int],
    backend: str,
    kind: str = "analysis",
    available: float | None = -1.0,
) -> Estimate:
    """The estimate for a box of ``shape`` voxels analysed by ``backend``.

    Parameters
    ----------
    shape : (nx, ny, nz)
    backend : {"hmps", "fem-linear", "fem-tl"}
    kind : {"analysis", "run", "judged"}
        What the model is for (:data:`KINDS`); fem-linear, which judges nothing, takes a
        judged run as a run.
    available : float or None, optional
        Bytes available (default: :func:`available_memory`).

    Raises
    ------
    ValueError
        An unknown backend or kind.
    """
    if backend not in BACKENDS:
        raise ValueError(f"no size estimate for backend {backend!r}; known: {', '.join(BACKENDS)}")
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if (backend, kind) not in MEMORY:
        kind = "run"
    n = int(math.prod(int(s) for s in shape))
    fixed, slope = MEMORY[(backend, kind)]
    mem = fixed * 2**20 + slope * 1024 * n
    sec = SECONDS_PER_VOXEL[backend] * n * (JUDGED_TIME if kind == "judged" else 1.0)
    return Estimate(n, backend, mem, sec, available_memory() if available == -1.0 else available)


def duration_text(s: float) -> str:
    """A duration in seconds for a message: "under a second", "56 s", "30 min", "1.7 h"."""
    if s < 1:
        return "under a second"
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.1f} h"


__all__ = [
    "BACKENDS",
    "FAILING_STEP_FACTOR",
    "KINDS",
    "MEMORY",
    "RUN_STEP_FRACTION",
    "Estimate",
    "available_memory",
    "duration_text",
    "estimate",
]
