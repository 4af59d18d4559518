"""Linear (small-strain) voxel FEM, the ``fem-linear`` backend (docs/formulation.md §3).

Trilinear hexahedra (scikit-fem ``ElementVector(ElementHex1)``, full 2 x 2 x 2 Gauss), one
per solid voxel, the element matrix computed once and replicated
(:mod:`fem_reference.assembly`), supports by condensation, sparse direct, AMG-CG or
geometric-multigrid CG (:mod:`fem_reference.solvers`).  GMG-CG runs on the matrix-free
product of that one element matrix (:class:`fem_reference.operator.HexStiffness`) and
assembles nothing: the solve's peak fell from 4.99 to 0.58 KiB a voxel (the refined corner
block at scales 0.5 / 1 / 2, ``benchmarks/memory.py --stages linear``: 10.5 GB to 1.4 GB at
2.1 M voxels), with the same iterates; only the AMG-CG fallback and the direct and AMG
solvers assemble.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import scipy.sparse

from voxel.model import CORNERS, VoxelModel
from voxel.response import Response

from numerics.stiffness import Dofs

from .assembly import (
    FEMError,
    assemble_free,
    check_supported,
    dofs_of,
    element_stiffness,
    nested_dissection,
    rigid_body_modes,
    solve_linear,
)
from .operator import HexStiffness

log = logging.getLogger(__name__)

#: The ``linear_solver`` choices of both FEM backends.
SOLVERS = ("auto", "direct", "amg", "gmg")


#: Voxels per block of :func:`element_energies`, a multiple of 64 (the BLAS row tiles; a
#: block of 999 changed 4 voxels' energies in the last bit): 2^16, whose two (block, 24)
#: float64 arrays are 25 MB against 384 bytes a voxel in one piece (0.8 GB for the corner
#: block at scale 2).
ENERGY_BLOCK = 1 << 16


def element_energies(model: VoxelModel, u: np.ndarray, Ke: np.ndarray) -> np.ndarray:
    """``1/2 u_e^T K_e u_e`` per voxel [J], shape (nx, ny, nz); 0 for voids.

    ``u``: a node-grid field (nx+1, ny+1, nz+1, 3) [m]; ``Ke`` (24, 24) [N/m].  Computed in
    blocks of :data:`ENERGY_BLOCK` solid voxels, the result that of one vectorised piece (each
    row's products and sums the same; measured bit for bit).
    """
    nshape = model.node_shape
    corner = CORNERS @ np.array([nshape[1] * nshape[2], nshape[2], 1], dtype=np.int64)  # (8,)
    uf = u.reshape(-1, 3)
    vox = np.flatnonzero(model.solid.ravel())
    out = np.zeros(model.n_voxels)
    # blocks start at multiples of ENERGY_BLOCK (a multiple of the BLAS kernels' row tiles)
    # and the last one takes the rest (ENERGY_BLOCK to twice that): every row is computed by
    # the same kernel as in one piece (a small last block went another way and differed from
    # it in the last bit)
    starts = list(range(0, max(len(vox) // ENERGY_BLOCK, 1) * ENERGY_BLOCK, ENERGY_BLOCK))
    for b, lo in enumerate(starts):
        v = vox[lo : starts[b + 1]] if b + 1 < len(starts) else vox[lo:]
        i, j, k = np.unravel_index(v, model.shape)
        nodes = ((i * nshape[1] + j) * nshape[2] + k)[:, None] + corner  # (block, 8)
        ue = uf[nodes].reshape(len(v), 24)
        out[v] = 0.5 * np.einsum("ei,ei->e", ue @ Ke, ue)
    return out.reshape(model.shape)


#: A box this thin (in voxels, its smallest side) factors like a plate: the clamped beam is 2.
THIN_VOXELS = 4
#: Historical ``auto`` threshold for thicker (3D) boxes, kept for ``linear_solver = "amg"``
#: users' ``direct_max_dofs``: at 31 % volume of the corner block (just above 300 000 DOFs)
#: AMG-CG took 74 s, and SuperLU just below it was still factoring after 6 min at 6.5 GB.
#: ``auto`` solves every 3D box by geometric-multigrid CG (docs/fem.md).
DIRECT_MAX_DOFS_3D = 50_000


def auto_solver(model: VoxelModel, n_free: int, direct_max_dofs: int) -> str:
    """What ``linear_solver = "auto"`` resolves to: ``"direct"``, ``"amg"`` or ``"gmg"``.

    A plate-like box (at most :data:`THIN_VOXELS` thick) is solved by sparse direct up to
    ``direct_max_dofs`` free DOFs (its fill grows like ``n log n``; the full clamped beam's 66 k
    DOFs factor in ~1 s), AMG-CG above.  A 3D box by geometric-multigrid CG at every size: on
    the solid corner block it beat the nested-dissection LU 4x at 24 k DOFs and AMG-CG 7x on the
    full 836 k (table in docs/fem.md).
    """
    if min(model.shape) <= THIN_VOXELS:
        return "direct" if n_free <= direct_max_dofs else "amg"
    return "gmg"


class LinearFEMBackend:
    """Small-strain voxel FEM as a :class:`voxel.backend.Backend` (registry name ``"fem-linear"``).

    Parameters
    ----------
    linear_solver : {"auto", "direct", "amg", "gmg"}
        ``auto``: :func:`auto_solver` (sparse direct on plate-like boxes up to
        ``direct_max_dofs`` free DOFs, AMG-CG above; geometric-multigrid CG in 3D).
    direct_max_dofs : int
        Threshold of ``auto`` on plate-like boxes (300 000: the direct solve of the 66k-DOF
        beam takes ~1 s).
    cg_rtol : float
        Relative residual of AMG-CG.
    **ignored
        Total-Lagrangian settings of ``[solver.fem]`` (newton_tol, ...) are accepted and unused.
    """

    name = "fem-linear"

    def __init__(
        self,
        linear_solver: str = "auto",
        direct_max_dofs: int = 300_000,
        cg_rtol: float = 1e-8,
        **ignored: Any,
    ) -> None:
        if linear_solver not in SOLVERS:
            raise ValueError(
                f"linear_solver must be one of {', '.join(map(repr, SOLVERS))}, got "
                f"{linear_solver!r}"
            )
        self.linear_solver = linear_solver
        self.direct_max_dofs = int(direct_max_dofs)
        self.cg_rtol = float(cg_rtol)

    def _solve_gmg(
        self, model: VoxelModel, dofs: Dofs, Ke: np.ndarray, f: np.ndarray, t0: float
    ) -> tuple[np.ndarray, dict, scipy.sparse.csr_matrix | None, float]:
        """GMG-CG with the matrix-free stiffness (:class:`fem_reference.operator.HexStiffness`);
        if its CG fails, the stiffness is assembled and solved by AMG-CG.

        Returns ``(x, info, K, assemble_s)``: ``K`` None unless the fallback assembled it,
        ``assemble_s`` the operator's set-up [s] (and the fallback's assembly).
        """
        from .solvers import MultigridSolver  # noqa: PLC0415  (numerics.multigrid is heavy to import)

        t = time.perf_counter()
        # the hierarchy's set-up is the solve's memory peak (its coarse stencils and the
        # coarsest LU): the operator's node map is made after it, not held through it
        mg = MultigridSolver(model, dofs)
        t_op = time.perf_counter()
        op = HexStiffness(model, dofs, Ke)
        t_setup = time.perf_counter() - t_op
        t_asm = (t - t0) + t_setup
        x, info = mg.solve_operator(op.matvec, f, self.cg_rtol)
        if info["cg_status"] == "converged":
            # the multigrid's set-up and the CG, as the assembled path counted them
            info["solve_s"] = time.perf_counter() - t - t_setup
            return x, info, None, t_asm
        log.warning(
            "GMG-CG stopped (%s, relative residual %.2e after %d iterations); solving by AMG-CG",
            info["cg_status"],
            info["cg_residual"],
            info["cg_iterations"],
        )
        del op, mg, x
        t = time.perf_counter()
        K = assemble_free(model, dofs, Ke)
        t_asm += time.perf_counter() - t
        x, info = solve_linear(
            K, f, "amg", rigid_body_modes(model, dofs), self.direct_max_dofs, self.cg_rtol
        )
        return x, info, K, t_asm

    def solve(
        self, model: VoxelModel, load_factor: float = 1.0, initial: Response | None = None
    ) -> Response:
        """Solve ``K u = load_factor f``; ``initial`` is accepted for the protocol and not needed.

        Raises
        ------
        FEMError
            A part of the solid the supports do not hold (the stiffness would be singular).
        """
        t0 = time.perf_counter()
        check_supported(model)
        mat = model.material
        Ke = element_stiffness(mat.E, mat.nu, model.l0)
        dofs = dofs_of(model)
        f = dofs.from_grid(model.external_force(load_factor))
        if not np.any(f):
            raise FEMError("the loads act only on supported components: nothing to solve")
        method = (
            auto_solver(model, dofs.n_free, self.direct_max_dofs)
            if self.linear_solver == "auto"
            else self.linear_solver
        )
        K = None
        if method == "gmg":
            x, info, K, t_asm = self._solve_gmg(model, dofs, Ke, f, t0)
        else:
            K = assemble_free(model, dofs, Ke)
            t_asm = time.perf_counter() - t0
            modes = rigid_body_modes(model, dofs) if method == "amg" else None
            order = (
                nested_dissection(model, dofs)
                if method == "direct" and min(model.shape) > THIN_VOXELS
                else None
            )
            x, info = solve_linear(
                K, f, method, modes, self.direct_max_dofs, self.cg_rtol, order=order
            )
        u = dofs.to_grid(model, x)
        Ue = element_energies(model, u, Ke)
        C = float(f @ x)
        converged = info["solver"] == "direct" or info["cg_residual"] <= 10 * self.cg_rtol
        if not converged:
            log.warning(
                "fem-linear: AMG-CG did not reach rtol %.1e; the result is flagged converged=False",
                self.cg_rtol,
            )
        info |= {
            "dofs": dofs.n_free,
            "elements": model.solid_count,
            # the matrix-free GMG-CG path assembles no matrix (0: none held)
            "nnz": int(K.nnz) if K is not None else 0,
            "matrix_free": K is None,
            "assemble_s": t_asm,
            "wall_s": time.perf_counter() - t0,
        }
        return Response(
            u=u,
            element_energy=Ue,
            compliance=C,
            strain_energy=float(Ue.sum()),
            load_factor=float(load_factor),
            converged=converged,
            info=info,
            active=model.active_nodes,
        )


__all__ = ["FEMError", "LinearFEMBackend", "SOLVERS", "auto_solver", "element_energies"]
