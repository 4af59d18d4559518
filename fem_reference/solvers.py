"""Linear solves of the voxel FEM that scale in 3D: geometric-multigrid CG beside the sparse LU.

The sparse LU's fill grows like ``n^(4/3)`` on a solid 3D grid even in nested-dissection
order (:func:`fem_reference.assembly.nested_dissection`), while CG preconditioned by one
V-cycle of the voxel grid's geometric multigrid (:class:`numerics.multigrid.VoxelMultigrid`:
Jacobi on the fine level around the very matrix being solved, Galerkin hex8 coarse levels
of the voxels) needs the same 15-17 iterations from 24 k to 836 k DOFs.  Measured on the solid
corner block, linear (2 cores, shared; ``benchmarks/fem.py --solvers``, table in
``docs/fem.md``; benchmarks/RESULTS.md, "Measurements cited by the code"): scale 0.3 (24 150
DOFs) ND-LU 2.1 s / GMG-CG 0.5 s; the full block (835 977 DOFs) AMG-CG 75 s / GMG-CG ~10 s.

The multigrid's hierarchy is the model's (built once); the fine operator is bound to each
matrix solved, so one hierarchy serves every Newton tangent of a design.  CG stops at
negative curvature: a tangent past a limit or bifurcation point is indefinite, and the
caller then solves with the LU (which also gives the inertia the arc-length needs).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

import numpy as np
import scipy.sparse

from voxel.model import VoxelModel

from numerics.multigrid import VoxelMultigrid
from numerics.stiffness import Dofs

log = logging.getLogger(__name__)

#: CG iterations before a multigrid solve counts as failed (its callers fall back to the LU).
#: The solid block needs 15-17 at every scale and CA-IESO designs down to 29 % fill 20-40
#: (HMPS's identical preconditioner, docs/hmps.md), so 300 means something is wrong.
MAX_CG = 300


def pcg(
    matvec: Callable[[np.ndarray], np.ndarray],
    precondition: Callable[[np.ndarray], np.ndarray],
    b: np.ndarray,
    rtol: float,
    max_iter: int = MAX_CG,
    x0: np.ndarray | None = None,
) -> tuple[np.ndarray, int, str]:
    """Preconditioned conjugate gradients on ``A x = b`` to ``|b - A x| <= rtol |b|``.

    Parameters
    ----------
    matvec, precondition : callable
        ``v -> A v`` and ``r -> M^-1 r``, shape (n,) -> (n,).
    b : ndarray, shape (n,)
    rtol : float
    max_iter : int
    x0 : ndarray, optional
        Start (zero if not given).

    Returns
    -------
    x : ndarray, shape (n,)
        The last iterate.
    iterations : int
    status : {"converged", "negative curvature", "max_iter", "breakdown"}
        ``negative curvature``: some direction ``p`` had ``p.A p <= 0`` (``A`` is not positive
        definite); ``breakdown``: a NaN, or a preconditioner that is not positive definite.
    """
    x = np.zeros_like(b) if x0 is None else x0.copy()
    r = b - matvec(x) if x0 is not None else b.copy()
    bnorm = float(np.linalg.norm(b))
    if bnorm == 0.0:
        return np.zeros_like(b), 0, "converged"
    if float(np.linalg.norm(r)) <= rtol * bnorm:
        return x, 0, "converged"
    z = precondition(r)
    rz = float(r @ z)
    if not rz > 0.0:
        return x, 0, "breakdown"
    p = z.copy()
    for k in range(1, max_iter + 1):
        Ap = matvec(p)
        pAp = float(p @ Ap)
        if not math.isfinite(pAp):
            return x, k, "breakdown"
        if pAp <= 0.0:
            return x, k, "negative curvature"
        a = rz / pAp
        x += a * p
        r -= a * Ap
        if float(np.linalg.norm(r)) <= rtol * bnorm:
            return x, k, "converged"
        z = precondition(r)
        rz_new = float(r @ z)
        if not rz_new > 0.0:
            return x, k, "breakdown"
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, max_iter, "max_iter"


class MultigridSolver:
    """GMG-preconditioned CG for the matrices of one model on its free DOFs.

    Parameters
    ----------
    model : VoxelModel
    dofs : Dofs
        The FEM's free-DOF numbering (:func:`numerics.stiffness.dofs_of`).

    Attributes
    ----------
    setup_s : float
        Hierarchy set-up [s] (the fine ``lambda_max`` estimate is added at the first solve).
    """

    def __init__(self, model: VoxelModel, dofs: Dofs) -> None:
        self.model = model
        self.mg = VoxelMultigrid(model, dofs)
        self.setup_s = self.mg.setup_s

    def solve(
        self, K: scipy.sparse.csr_matrix, b: np.ndarray, rtol: float, max_iter: int = MAX_CG
    ) -> tuple[np.ndarray, dict]:
        """``K x = b`` by PCG; ``info``: solver, cg_iterations, cg_status, cg_residual, solve_s.

        The caller checks ``info["cg_status"] == "converged"``; anything else is no solution.
        """
        return self.solve_operator(lambda v: K @ v, b, rtol, max_iter)

    def solve_operator(
        self,
        matvec: Callable[[np.ndarray], np.ndarray],
        b: np.ndarray,
        rtol: float,
        max_iter: int = MAX_CG,
    ) -> tuple[np.ndarray, dict]:
        """:meth:`solve` with the matrix given as its product ``v -> K v`` on the free DOFs,
        shape (n,) -> (n,) [N/m] (e.g. :class:`fem_reference.operator.HexStiffness`)."""
        t = time.perf_counter()
        self.mg.bind(matvec)
        x, its, status = pcg(matvec, self.mg.solve, b, rtol, max_iter)
        rel = float(np.linalg.norm(b - matvec(x)) / max(np.linalg.norm(b), 1e-300))
        # the recurrence drifted from the true residual
        if status == "converged" and not rel <= 10 * rtol:
            status = "max_iter"
        self.setup_s = self.mg.setup_s
        return x, {
            "solver": "gmg-cg",
            "cg_iterations": its,
            "cg_status": status,
            "cg_residual": rel,
            "solve_s": time.perf_counter() - t,
        }


__all__ = ["MAX_CG", "MultigridSolver", "pcg"]
