"""``K_0^-1``: the inverse of a design's small-strain stiffness as a preconditioner.

:class:`Preconditioner` chooses and builds it (a sparse LU, one smoothed-aggregation AMG
V-cycle with the rigid-body modes, or one V-cycle of the voxel multigrid);
:class:`AdaptedPreconditioner` applies another design's to this one.  HMPS's Newton-Krylov
solve (:mod:`hmps.newton`) and the stability judgement's eigenvalue and rate solves
precondition with it.  It builds on :mod:`numerics.stiffness` (the assembly) and
:mod:`numerics.multigrid` (the V-cycle), which do not import it.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from voxel.model import VoxelModel

from .multigrid import VoxelMultigrid
from .stiffness import amg_hierarchy, dofs_of, hex8_diagonal, rigid_body_modes, stiffness_free

log = logging.getLogger(__name__)

#: A sparse LU for models at most this many voxels thick in some direction (plate-like: little
#: fill), else one AMG V-cycle when the model has more than :data:`AMG_MIN_DOFS` free DOFs.
#: Measured (one thread; benchmarks/RESULTS.md, "Measurements cited by the code"): full beam
#: small design (184 x 60 x 2, 14 628 DOFs) at 4 000x, LU 0.2 s + LOBPCG 59 iterations 2.4 s,
#: AMG 197 iterations 10.3 s; solid corner block at scale 0.3 (28 x 9 x 28, 24 150 DOFs) at
#: 10 000x, LU 7.6 s + LOBPCG 111 iterations 21.6 s, AMG setup 2.8 s + 113 iterations 10.0 s (3D
#: fill makes each LU solve dearer than a V-cycle; the iteration counts are the same), and
#: SuperLU did not finish the half block (113 520 DOFs) in 220 s.
THIN = 4
AMG_MIN_DOFS = 5_000


class Preconditioner:
    """``K_0^-1`` of a design: the inverse of its small-strain stiffness on the free DOFs.

    Parameters
    ----------
    model : VoxelModel
    kind : {"auto", "lu", "amg", "gmg"}
        ``auto``: AMG for models thicker than :data:`THIN` voxels in every direction with more
        than :data:`AMG_MIN_DOFS` free DOFs, a sparse LU otherwise; ``gmg``: one V-cycle of the
        voxel multigrid (:class:`numerics.multigrid.VoxelMultigrid`) on ``K_0``.

    Attributes
    ----------
    dofs : Dofs
    K0 : scipy.sparse.csr_matrix, shape (n, n)
        The stiffness [N/m].
    kind : str
        ``"lu"``, ``"amg"`` or ``"gmg"`` (resolved).
    setup_s : float
        Assembly and factorisation / hierarchy time [s].

    Raises
    ------
    ValueError
        If the stiffness is singular (a mechanism: a part the supports do not hold).
    """

    def __init__(self, model: VoxelModel, kind: str = "auto") -> None:
        if kind not in ("auto", "lu", "amg", "gmg"):
            raise ValueError(
                f"the preconditioner must be 'auto', 'lu', 'amg' or 'gmg', got {kind!r}"
            )
        t0 = time.perf_counter()
        self.model = model
        self.dofs = dofs_of(model)
        self.n = self.dofs.n_free
        self.K0 = stiffness_free(model, self.dofs)
        if kind == "auto":
            kind = "amg" if min(model.shape) > THIN and self.n > AMG_MIN_DOFS else "lu"
        self.kind = kind
        if kind == "lu":
            try:
                self._lu = scipy.sparse.linalg.splu(
                    self.K0.tocsc(),
                    permc_spec="MMD_AT_PLUS_A",
                    diag_pivot_thresh=0.0,
                    options={"SymmetricMode": True},
                )
            except RuntimeError as exc:
                raise ValueError(
                    f"{model.name}: the small-strain stiffness is singular ({exc}): a part the "
                    "supports do not hold"
                ) from None
            self._apply = self._lu.solve
        elif kind == "gmg":
            K0 = self.K0
            self._mg = VoxelMultigrid(model, self.dofs, operator=lambda v: K0 @ v)
            self._apply = self._mg.solve
        else:
            # on K0 itself, not a scaled copy: a V-cycle is scale-invariant (its smoothers and the
            # theta = 0 strength), and the copy was 0.8 GB of the full block's 4.3 GB peak
            cycle = amg_hierarchy(self.K0, rigid_body_modes(model, self.dofs)).aspreconditioner(
                cycle="V"
            )
            self._apply = lambda x: cycle @ x
        self.setup_s = time.perf_counter() - t0
        log.debug("%s: K0^-1 by %s, %d DOFs, %.2f s", model.name, kind, self.n, self.setup_s)

    def solve(self, r: np.ndarray) -> np.ndarray:
        """``K_0^-1 r`` (exact for ``lu``, one V-cycle for ``amg``), ``r`` of shape (n,) [N] ->
        [m]."""
        return self._apply(np.ascontiguousarray(r, dtype=np.float64))

    def operator(self) -> scipy.sparse.linalg.LinearOperator:
        """:meth:`solve` as a scipy LinearOperator."""
        return scipy.sparse.linalg.LinearOperator(
            (self.n, self.n), matvec=lambda x: self.solve(np.ravel(x)), dtype=np.float64
        )


class AdaptedPreconditioner:
    """Another design's ``K_0^-1`` applied to this one: a preconditioner reused across designs.

    A design change of a few per cent of the voxels changes ``K_0`` little, so the factorisation
    (or AMG hierarchy) of the design before it is a good preconditioner still, and costs
    nothing to set up.  Free DOFs of both designs are mapped onto ``base``'s numbering; DOFs
    only this design has are scaled by the inverse diagonal of its ``K_0`` (the hex8 diagonal
    entry times the solid voxels at the node); DOFs only ``base`` has get zero.

    Parameters
    ----------
    base : Preconditioner
    model : VoxelModel
        This design (same voxel grid as ``base.model``).
    """

    def __init__(self, base: Preconditioner, model: VoxelModel) -> None:
        if base.model.shape != model.shape:
            raise ValueError(
                f"a preconditioner of grid {base.model.shape} cannot serve a model of grid "
                f"{model.shape}"
            )
        t0 = time.perf_counter()
        self.base = base
        self.model = model
        self.dofs = dofs_of(model)
        self.n = self.dofs.n_free
        self.kind = base.kind + " (reused)"
        flat = np.arange(model.n_nodes * 3).reshape(model.node_shape + (3,))
        in_base = np.full(model.n_nodes * 3, -1, dtype=np.int64)
        in_base[base.dofs.from_grid(flat)] = np.arange(base.n)
        self._to_base = in_base[self.dofs.from_grid(flat)]  # (n,) index in base, -1 if absent there
        self._mapped = self._to_base >= 0
        self._inv_diag = 1.0 / hex8_diagonal(model, self.dofs)
        self.setup_s = time.perf_counter() - t0

    def solve(self, r: np.ndarray) -> np.ndarray:
        """Approximately ``K_0^-1 r`` for this design, ``r`` of shape (n,) [N] -> [m]."""
        y = np.zeros(self.base.n)
        y[self._to_base[self._mapped]] = r[self._mapped]
        z = self.base.solve(y)
        out = r * self._inv_diag
        out[self._mapped] = z[self._to_base[self._mapped]]
        return out
