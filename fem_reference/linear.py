"""Linear (small-strain) voxel FEM, the ``fem-linear`` backend (FORMULATION.md §3).

Trilinear hexahedra (scikit-fem ``ElementVector(ElementHex1)``, full 2 x 2 x 2 Gauss), one
per solid voxel, the element matrix computed once and replicated
(:mod:`fem_reference.assembly`), supports by condensation, sparse direct or AMG-CG.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from voxel.model import VoxelModel
from voxel.response import Response

from .assembly import FEMError, assemble_free, check_supported, dofs_of, element_stiffness, rigid_body_modes, solve_linear

log = logging.getLogger(__name__)


def element_energies(model: VoxelModel, u: np.ndarray, Ke: np.ndarray) -> np.ndarray:
    """``1/2 u_e^T K_e u_e`` per voxel [J], shape (nx, ny, nz); 0 for voids."""
    vox = np.flatnonzero(model.solid.ravel())
    ue = u.reshape(-1, 3)[model.voxel_nodes()[vox]].reshape(len(vox), 24)
    out = np.zeros(model.n_voxels)
    out[vox] = 0.5 * np.einsum("ei,ei->e", ue @ Ke, ue)
    return out.reshape(model.shape)


#: A box this thin (in voxels, its smallest side) factors like a plate: the clamped beam is 2.
THIN_VOXELS = 4
#: ``auto`` threshold for thicker (3D) boxes.  Measured on the corner block's IESO (2 cores,
#: shared): at 31 % volume (81 832 voxels, just above 300 000 DOFs) AMG-CG took 74 s; the next
#: step, below 300 000 DOFs, went to SuperLU and was still factoring after 6 min at 6.5 GB.
#: A 50 000-DOF 3D system factors in seconds.
DIRECT_MAX_DOFS_3D = 50_000


class LinearFEMBackend:
    """Small-strain voxel FEM as a :class:`voxel.backend.Backend` (registry name ``"fem-linear"``).

    Parameters
    ----------
    linear_solver : {"auto", "direct", "amg"}
        ``auto``: sparse direct up to ``direct_max_dofs`` free DOFs, AMG-CG above.
    direct_max_dofs : int
        Threshold of ``auto`` (300 000: the direct solve of the 66k-DOF beam takes ~1 s, while
        AMG-CG solves the 0.84 M-DOF corner block in ~35 iterations); for a box thicker than
        :data:`THIN_VOXELS` at most :data:`DIRECT_MAX_DOFS_3D`.
    cg_rtol : float
        Relative residual of AMG-CG.
    **ignored
        Total-Lagrangian settings of ``[solver.fem]`` (newton_tol, ...) are accepted and unused.
    """

    name = "fem-linear"

    def __init__(self, linear_solver: str = "auto", direct_max_dofs: int = 300_000, cg_rtol: float = 1e-8, **ignored: Any) -> None:
        if linear_solver not in ("auto", "direct", "amg"):
            raise ValueError(f"linear_solver must be 'auto', 'direct' or 'amg', got {linear_solver!r}")
        self.linear_solver = linear_solver
        self.direct_max_dofs = int(direct_max_dofs)
        self.cg_rtol = float(cg_rtol)

    def solve(self, model: VoxelModel, load_factor: float = 1.0, initial: Response | None = None) -> Response:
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
        K = assemble_free(model, dofs, Ke)
        t_asm = time.perf_counter() - t0
        f = dofs.from_grid(model.external_force(load_factor))
        if not np.any(f):
            raise FEMError("the loads act only on supported components: nothing to solve")
        modes = rigid_body_modes(model, dofs) if self.linear_solver != "direct" else None
        # sparse direct fill grows like n^(4/3) on a solid 3D grid, n log n on a plate: a 3D box
        # gets a lower threshold
        limit = self.direct_max_dofs if min(model.shape) <= THIN_VOXELS else min(self.direct_max_dofs, DIRECT_MAX_DOFS_3D)
        x, info = solve_linear(K, f, self.linear_solver, modes, limit, self.cg_rtol)
        u = dofs.to_grid(model, x)
        Ue = element_energies(model, u, Ke)
        C = float(f @ x)
        converged = info["solver"] == "direct" or info["cg_residual"] <= 10 * self.cg_rtol
        if not converged:
            log.warning("fem-linear: AMG-CG did not reach rtol %.1e; the result is flagged converged=False", self.cg_rtol)
        info |= {"dofs": dofs.n_free, "elements": model.solid_count, "nnz": int(K.nnz), "assemble_s": t_asm, "wall_s": time.perf_counter() - t0}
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


__all__ = ["FEMError", "LinearFEMBackend", "element_energies"]
