"""The small-strain stiffness of a voxel model's solid: the piece both backends share.

The DOF numbering of a model's active nodes (:class:`Dofs`, the FEM reference's), the linear
hexahedron stiffness of a cubic voxel in closed form (:func:`hex8_stiffness`, 2 x 2 x 2 Gauss;
the FEM reference computes the same matrix with scikit-fem and a test holds them equal), its
assembly on the free DOFs (:func:`stiffness_free`, numpy), as a product (:class:`StiffnessOperator`,
numba), and the
smoothed-aggregation AMG hierarchy with the rigid-body modes (:func:`amg_hierarchy`).  Its
inverse as a preconditioner is :mod:`numerics.precondition`'s.  ``hmps`` and
``fem_reference`` never import each other, so the piece lives here.  pyamg is imported only
where AMG is used.
"""

from __future__ import annotations

import functools
import itertools
import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from numba import njit, prange

from voxel import topology
from voxel.model import CORNERS, VoxelModel

log = logging.getLogger(__name__)

#: The 27 node offsets of the block stencil.
OFFSETS = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.int64)
#: Gauss abscissae of the 2-point rule on [0, 1]: 1/2 -+ 1/(2 sqrt 3) (exact for the
#: bilinear-in-each-direction integrands of a trilinear hexahedron's stiffness).
GAUSS_01 = (0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0))


@dataclass(frozen=True, eq=False)
class Dofs:
    """DOF numbering of a model.

    Attributes
    ----------
    grid_nodes : ndarray of int64, shape (Np,)
        Flat node-grid index of each mesh point (active nodes, C order).
    point_of : ndarray of int64, shape (n_nodes,)
        Mesh point of each grid node, -1 for inactive ones.
    free : ndarray of bool, shape (3 Np,)
        Unsupported DOFs.
    free_index : ndarray of int64, shape (3 Np,)
        Position of each DOF among the free ones, -1 for supported ones.
    """

    grid_nodes: np.ndarray
    point_of: np.ndarray
    free: np.ndarray
    free_index: np.ndarray

    @property
    def n_dofs(self) -> int:
        """All DOFs, 3 per mesh point."""
        return 3 * int(self.grid_nodes.size)

    @property
    def n_free(self) -> int:
        """Free DOFs."""
        return int(self.free.sum())

    def to_grid(self, model: VoxelModel, x_free: np.ndarray) -> np.ndarray:
        """A free-DOF vector as a node-grid field (nx+1, ny+1, nz+1, 3), zeros elsewhere."""
        full = np.zeros(self.n_dofs)
        full[self.free] = x_free
        out = np.zeros((model.n_nodes, 3))
        out[self.grid_nodes] = full.reshape(-1, 3)
        return out.reshape(model.node_shape + (3,))

    def from_grid(self, field: np.ndarray) -> np.ndarray:
        """The free-DOF vector of a node-grid field (nx+1, ny+1, nz+1, 3)."""
        return field.reshape(-1, 3)[self.grid_nodes].ravel()[self.free]


def dofs_of(model: VoxelModel) -> Dofs:
    """The DOF numbering of ``model``'s active nodes, with its effective supports."""
    grid_nodes = np.flatnonzero(model.active_nodes.ravel())
    point_of = np.full(model.n_nodes, -1, dtype=np.int64)
    point_of[grid_nodes] = np.arange(grid_nodes.size)
    free = ~model.effective_fixed.reshape(-1, 3)[grid_nodes].ravel()
    free_index = np.full(free.size, -1, dtype=np.int64)
    free_index[free] = np.arange(int(free.sum()))
    return Dofs(grid_nodes=grid_nodes, point_of=point_of, free=free, free_index=free_index)


def rigid_body_modes(model: VoxelModel, dofs: Dofs) -> np.ndarray:
    """The six rigid-body modes at the free DOFs (columns that vanish are dropped), (n_free,
    <=6)."""
    X = model.node_coordinates().reshape(-1, 3)[dofs.grid_nodes]
    B = topology.rigid_body_modes((X - X.mean(axis=0)) / model.l0).reshape(-1, 6)[dofs.free]
    keep = np.linalg.norm(B, axis=0) > 0
    return np.ascontiguousarray(B[:, keep])


#: The seed of pyamg's spectral-radius estimate in :func:`amg_hierarchy` (any fixed value).
AMG_SEED = 0


def amg_hierarchy(K: scipy.sparse.csr_matrix, modes: np.ndarray | None):  # noqa: ANN201
    """pyamg smoothed aggregation for an SPD elasticity matrix ``K`` with near-null space ``modes``
    (the rigid-body modes): the hierarchy behind :func:`solve_linear`'s AMG-CG and the
    stability judgement's preconditioner."""
    import pyamg

    # pyamg estimates the prolongation smoother's spectral radius from np.random.rand (its
    # docs: "for precise reproducibility, set numpy.random.seed"); seeded here and the global
    # generator's state put back, so that the hierarchy (and every solve it preconditions) is
    # the same in every run (unseeded, two identical 3D runs differed by 3e-9)
    state = np.random.get_state()
    np.random.seed(AMG_SEED)
    try:
        return pyamg.smoothed_aggregation_solver(
            K, B=modes, symmetry="symmetric", strength=("symmetric", {"theta": 0.0})
        )
    finally:
        np.random.set_state(state)


@functools.lru_cache(maxsize=16)
def hex8_stiffness(E: float, nu: float, l0: float) -> np.ndarray:
    """Small-strain stiffness of one cubic voxel (trilinear hexahedron) [N/m], shape (24, 24).

    Rows and columns ``3 k + c``: corner ``k`` in :data:`voxel.CORNERS` (VTK) order,
    component ``c``.  ``K = sum_g w B_g^T D B_g`` over the 2 x 2 x 2 Gauss points, ``w = l0^3/8``.
    """
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    K = np.zeros((24, 24))
    for s in itertools.product(GAUSS_01, repeat=3):
        s = np.array(s)
        dN = np.zeros((8, 3))  # gradient of each corner's shape function [1/m]
        for a, c in enumerate(CORNERS):
            f = np.where(c == 1, s, 1.0 - s)
            df = np.where(c == 1, 1.0, -1.0)
            dN[a] = [df[0] * f[1] * f[2], f[0] * df[1] * f[2], f[0] * f[1] * df[2]]
        dN /= l0
        # K_ab,ik = lam dN_a,i dN_b,k + mu (dN_a,k dN_b,i + delta_ik dN_a . dN_b)
        block = lam * np.einsum("ai,bk->aibk", dN, dN) + mu * np.einsum("ak,bi->aibk", dN, dN)
        block += mu * np.einsum("ab,ik->aibk", dN @ dN.T, np.eye(3))
        K += block.reshape(24, 24) * (l0**3 / 8.0)
    K = 0.5 * (K + K.T)
    K.setflags(write=False)
    return K


def stiffness_free(
    model: VoxelModel, dofs: Dofs, Ke: np.ndarray | None = None
) -> scipy.sparse.csr_matrix:
    """The assembled small-strain stiffness of the solid voxels on the free DOFs, CSR [N/m].

    Assembled offset by offset (the 27 node-pair offsets; one (n_nodes, 3, 3) block array at a
    time, so memory stays ~ 9 doubles per node beside the CSR).

    Parameters
    ----------
    model : VoxelModel
    dofs : Dofs
        Its numbering (:func:`dofs_of`).
    Ke : ndarray, shape (24, 24), optional
        Element matrix (default :func:`hex8_stiffness` of the model's material).
    """
    if Ke is None:
        Ke = hex8_stiffness(model.material.E, model.material.nu, model.l0)
    nx, ny, nz = model.shape
    nshape = model.node_shape
    strides = np.array([nshape[1] * nshape[2], nshape[2], 1], dtype=np.int64)
    s = model.solid
    sf = s.astype(np.float64)[..., None, None]
    comp = np.arange(3)
    n = dofs.n_free
    if n >= 2**31:
        raise ValueError(
            f"{model.name}: {n} free DOFs exceed the 32-bit index range of the assembly"
        )
    free_index = dofs.free_index.astype(np.int32)
    point_of = dofs.point_of
    parts = []  # per offset: (rows, cols, values), int32 / int32 / float64, filled in place below
    total = 0
    for off in OFFSETS:
        block = np.zeros(nshape + (3, 3))
        linked = np.zeros(nshape, dtype=bool)
        for k, ck in enumerate(CORNERS):
            cl = ck + off
            if np.any(cl < 0) or np.any(cl > 1):
                continue
            l = int(np.flatnonzero((CORNERS == cl).all(axis=1))[0])
            sl = (slice(ck[0], ck[0] + nx), slice(ck[1], ck[1] + ny), slice(ck[2], ck[2] + nz))
            block[sl] += sf * Ke[3 * k : 3 * k + 3, 3 * l : 3 * l + 3]
            linked[sl] |= s
        i = np.flatnonzero(linked.ravel())
        if i.size == 0:
            continue
        j = i + int(off @ strides)
        r = free_index[3 * point_of[i][:, None] + comp]  # (m, 3)
        c = free_index[3 * point_of[j][:, None] + comp]
        keep = (r[:, :, None] >= 0) & (c[:, None, :] >= 0)  # (m, 3, 3)
        parts.append(
            (
                np.broadcast_to(r[:, :, None], keep.shape)[keep],
                np.broadcast_to(c[:, None, :], keep.shape)[keep],
                block.reshape(-1, 3, 3)[i][keep],
            )
        )
        total += parts[-1][0].size
    rows = np.empty(total, dtype=np.int32)
    cols = np.empty(total, dtype=np.int32)
    vals = np.empty(total)
    at = 0
    while parts:  # move each part into the final arrays and drop it: peak ~ one copy of the entries
        pr, pc, pv = parts.pop(0)
        rows[at : at + pr.size], cols[at : at + pr.size], vals[at : at + pr.size] = pr, pc, pv
        at += pr.size
    K = scipy.sparse.coo_matrix(
        (vals, (rows, cols)), shape=(n, n)
    ).tocsr()  # entries are unique: no sums
    del rows, cols, vals
    K.sort_indices()
    return K


@njit(parallel=True, cache=True)
def _hex8_apply(
    solid: np.ndarray, Ke: np.ndarray, corners: np.ndarray, x: np.ndarray, y: np.ndarray
) -> None:  # pragma: no cover - numba
    """``y = K_0 x`` on the node grid, node by node (a gather: no write conflicts between
    threads)."""
    nx, ny, nz = solid.shape
    for i in prange(nx + 1):
        for j in range(ny + 1):
            for k in range(nz + 1):
                a0 = a1 = a2 = 0.0
                for c in range(8):  # the voxel whose corner c this node is
                    vi, vj, vk = i - corners[c, 0], j - corners[c, 1], k - corners[c, 2]
                    if (
                        vi < 0
                        or vj < 0
                        or vk < 0
                        or vi >= nx
                        or vj >= ny
                        or vk >= nz
                        or not solid[vi, vj, vk]
                    ):
                        continue
                    for d in range(8):
                        ii, jj, kk = vi + corners[d, 0], vj + corners[d, 1], vk + corners[d, 2]
                        for q in range(3):
                            xv = x[ii, jj, kk, q]
                            a0 += Ke[3 * c, 3 * d + q] * xv
                            a1 += Ke[3 * c + 1, 3 * d + q] * xv
                            a2 += Ke[3 * c + 2, 3 * d + q] * xv
                y[i, j, k, 0] = a0
                y[i, j, k, 1] = a1
                y[i, j, k, 2] = a2


class StiffnessOperator:
    """``K_0`` of a design on its free DOFs as a product, never assembled: what
    :func:`stiffness_free` gives, at no set-up cost (the assembly of the full corner block at
    fill 0.95 took 7-10 s, the judgement's largest set-up part; benchmarks/RESULTS.md,
    "Judged 3D runs faster: the short ramp") and no matrix held (~60 million entries there).

    Parameters
    ----------
    model : VoxelModel
    dofs : Dofs
        Its numbering (:func:`dofs_of`).

    Attributes
    ----------
    shape : (int, int)
        ``(n_free, n_free)``.
    """

    def __init__(self, model: VoxelModel, dofs: Dofs) -> None:
        self.model, self.dofs = model, dofs
        self.Ke = np.ascontiguousarray(
            hex8_stiffness(model.material.E, model.material.nu, model.l0)
        )
        self.shape = (dofs.n_free, dofs.n_free)
        self.dtype = np.dtype(np.float64)
        self._solid = np.ascontiguousarray(model.solid)
        self._corners = np.ascontiguousarray(CORNERS, dtype=np.int64)

    def diagonal(self) -> np.ndarray:
        """The diagonal on the free DOFs, (n,) [N/m] (:func:`hex8_diagonal`)."""
        return hex8_diagonal(self.model, self.dofs)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """``K_0 x`` for a free-DOF vector ``x``, (n,) -> (n,) [N]."""
        g = np.ascontiguousarray(self.dofs.to_grid(self.model, np.ravel(x)))
        y = np.empty_like(g)
        _hex8_apply(self._solid, self.Ke, self._corners, g, y)
        return self.dofs.from_grid(y)

    def operator(self, scale: float = 1.0) -> scipy.sparse.linalg.LinearOperator:
        """``K_0 / scale`` as a :class:`scipy.sparse.linalg.LinearOperator`."""
        return scipy.sparse.linalg.LinearOperator(
            self.shape, matvec=lambda x: self.matvec(x) / scale, dtype=np.float64
        )


def hex8_diagonal(model: VoxelModel, dofs: Dofs) -> np.ndarray:
    """The diagonal of the assembled small-strain stiffness on the free DOFs, (n,) [N/m]: the hex8
    diagonal entry (the same for every corner and component of a cubic voxel) times the solid
    voxels at the node."""
    Ke = hex8_stiffness(model.material.E, model.material.nu, model.l0)
    per_node = (
        np.repeat(model.solid_per_node.reshape(-1, 1), 3, axis=1)
        .reshape(model.node_shape + (3,))
        .astype(np.float64)
    )
    return Ke[0, 0] * dofs.from_grid(per_node)
