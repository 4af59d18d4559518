"""How much memory and time an analysis of a voxel box needs, before the model is built.

The estimate is linear in the voxels of the box (every voxel solid: the first analysis of a
run is the full domain) with a fixed part for the interpreter, numpy, scipy and numba.  The
constants were measured as the peak resident memory and the wall time of ``hmps-topopt
analyze`` on the corner block with a 4 x 4 load pad at 10 000x (2-core VM, a CA-IESO run
beside it; benchmarks/RESULTS.md, "The FEM reference at 3D scale: the load pad"), at half
scale (34 560 voxels) and full scale (265 080 voxels):

=============  =================  =================  ====================
backend        half block         full block         per voxel (slope)
=============  =================  =================  ====================
hmps           247 MiB, 4.8 s     547 MiB, 11.1 s    1.33 KiB, 42 us
fem-linear     355 MiB, 5.3 s     1 497 MiB, 20.3 s  5.07 KiB, 77 us
fem-tl         766 MiB, 13.2 s    4 572 MiB, 68.4 s  16.9 KiB, 260 us
=============  =================  =================  ====================

A judged CA-IESO analysis (a load path from zero, rates and a tangent eigen-solve) holds
about half as much again and takes several solves: :func:`estimate` scales by
:data:`JUDGED_MEMORY` and :data:`JUDGED_TIME`.  The times are rough (x2 either way on this
shared machine); the memory is what the guard acts on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from voxel.untrusted import (  # where the file readers bound what a file may declare
    available_memory,
    bytes_text,
)

#: bytes per voxel and the fixed part [bytes], seconds per voxel, per backend (table above).
PER_VOXEL = {"hmps": 1.33 * 1024, "fem-linear": 5.07 * 1024, "fem-tl": 16.9 * 1024}
BASE_BYTES = 210 * 2**20
SECONDS_PER_VOXEL = {"hmps": 42e-6, "fem-linear": 77e-6, "fem-tl": 260e-6}
#: A judged analysis: memory x1.5 (the judgement's eigenvectors and warm starts beside the
#: solve), time x5 (measured 4-6 solves per judged design on the half block's 10 000x run).
JUDGED_MEMORY = 1.5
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
    shape: tuple[int, int, int], backend: str, judged: bool = False, available: float | None = -1.0
) -> Estimate:
    """The estimate for a box of ``shape`` voxels analysed by ``backend``.

    Parameters
    ----------
    shape : (nx, ny, nz)
    backend : {"hmps", "fem-linear", "fem-tl"}
    judged : bool
        A CA-IESO run that judges every design on its load path.
    available : float or None, optional
        Bytes available (default: :func:`available_memory`).
    """
    if backend not in PER_VOXEL:
        raise ValueError(f"no size estimate for backend {backend!r}; known: {', '.join(PER_VOXEL)}")
    n = int(math.prod(int(s) for s in shape))
    mem = BASE_BYTES + PER_VOXEL[backend] * n
    sec = SECONDS_PER_VOXEL[backend] * n
    if judged:
        mem, sec = BASE_BYTES + (mem - BASE_BYTES) * JUDGED_MEMORY, sec * JUDGED_TIME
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
    "FAILING_STEP_FACTOR",
    "RUN_STEP_FRACTION",
    "Estimate",
    "available_memory",
    "duration_text",
    "estimate",
]
