"""One BLAS thread for a block of code, cheaply.

The solvers alternate numba's parallel kernels with numpy vector products; OpenBLAS's own
threads then spin against numba's on the same cores (docs/hmps.md), so the HMPS solves, the
tangent products and the judgement's linear solves hold OpenBLAS to one thread.
``threadpoolctl.threadpool_limits`` finds the loaded BLAS libraries anew at every call by
reading ``/proc/self/maps``: measured on the 2-core VM, 0.97 ms a call against 17 us for the
limit of a controller made once, and a judgement of the 24 x 8 x 8 box cantilever at 1x made
88 such calls (0.14 of its 0.26 s; benchmarks/RESULTS.md, "Judged 3D runs faster: the short
ramp").  The controller is made at the
first call, when numpy's and scipy's OpenBLAS are loaded (every caller imports scipy first);
a BLAS library loaded later is not limited (a matter of speed, not of results).
"""

from __future__ import annotations

import functools
from typing import Any

import threadpoolctl


@functools.cache
def _controller() -> threadpoolctl.ThreadpoolController:
    """The process's BLAS libraries, found once (a read-only fact of the process)."""
    return threadpoolctl.ThreadpoolController()


def one_blas_thread() -> Any:
    """A context manager that holds the loaded BLAS libraries to one thread."""
    return _controller().limit(limits=1, user_api="blas")
