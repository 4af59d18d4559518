"""The linear voxel FEM's stiffness as a product on the free DOFs, never assembled.

Every solid voxel is the same cube with the same 24 x 24 element matrix ``K_e``
(:func:`fem_reference.assembly.element_stiffness`), so the assembled stiffness's row block
of a node depends only on which of its 8 surrounding voxels are solid: its 27 coupling
blocks (3 x 3 each) are the sums of the matching blocks of ``K_e`` over those voxels, as
:func:`fem_reference.assembly.block_stiffness` assembles them.  The 256 such stencils make a
table of 256 x 27 x 9 doubles (0.5 MB, held in cache); a node's type is the 8-bit mask of
its solid voxels (one byte a node).  The product :func:`hex8_product` is then a node-centric
gather: each free DOF's row is summed by one thread over the (up to 27) neighbouring nodes in
a fixed order, so there are no write conflicts and the result does not depend on the thread
count.  It reads the free-DOF vector directly through a node -> free-DOF map (int32, 12 bytes
a node) instead of the ~3 KB a voxel of a CSR matrix (81 entries a row).

Each row is summed one term at a time in increasing column order, as scipy's CSR product
sums a row of :func:`fem_reference.assembly.assemble_free`'s matrix (whose entries are the
same sums of ``K_e`` blocks in the same order), so the product is that of the assembled
matrix bit for bit and the GMG-CG iterates are those of the assembled path.
"""

from __future__ import annotations

import functools

import numba
import numpy as np

from voxel.model import CORNERS, VoxelModel

from numerics.stiffness import Dofs

#: The 27 node offsets ``{-1, 0, 1}^3`` in C order: offset ``(a, b, c)`` is slot
#: ``9 (a + 1) + 3 (b + 1) + (c + 1)`` of a stencil.
N_OFFSETS = 27
#: Node types: the 8-bit masks of a node's solid voxels (2^8 = 256).
N_TYPES = 256


@functools.lru_cache(maxsize=16)
def _stencil_table_cached(key: bytes) -> np.ndarray:
    Ke = np.frombuffer(key, dtype=np.float64).reshape(24, 24)
    T = np.zeros((N_TYPES, N_OFFSETS, 3, 3))
    for t in range(N_TYPES):
        for c, cc in enumerate(CORNERS):
            if not (t >> c) & 1:
                continue
            # the voxel at node - CORNERS[c] is solid: the node is its corner c
            for d, cd in enumerate(CORNERS):
                o = cd - cc + 1
                T[t, 9 * o[0] + 3 * o[1] + o[2]] += Ke[3 * c : 3 * c + 3, 3 * d : 3 * d + 3]
    T.setflags(write=False)
    return T


def stencil_table(Ke: np.ndarray) -> np.ndarray:
    """The assembled stiffness's row block of a node for each node type [N/m].

    Parameters
    ----------
    Ke : ndarray, shape (24, 24)
        The element matrix [N/m], rows and columns ``3 k + c`` (corner ``k`` of
        :data:`voxel.model.CORNERS`, component ``c``).

    Returns
    -------
    ndarray, shape (256, 27, 3, 3)
        ``T[t, o]``: the coupling of a node whose solid voxels are the bits of ``t`` (bit ``c``:
        the voxel at ``node - CORNERS[c]``) with its neighbour at offset slot ``o``.
    """
    return _stencil_table_cached(np.ascontiguousarray(Ke, dtype=np.float64).tobytes())


def node_types(model: VoxelModel) -> np.ndarray:
    """Each grid node's solid-voxel mask (bit ``c``: the voxel at ``node - CORNERS[c]``),
    shape (n_nodes,) uint8."""
    nx, ny, nz = model.shape
    out = np.zeros(model.node_shape, dtype=np.uint8)
    s = model.solid.astype(np.uint8)
    for c, cc in enumerate(CORNERS):
        sl = (slice(cc[0], cc[0] + nx), slice(cc[1], cc[1] + ny), slice(cc[2], cc[2] + nz))
        out[sl] |= s << np.uint8(c)
    return out.reshape(-1)


def free_map(model: VoxelModel, dofs: Dofs) -> np.ndarray:
    """Each grid node's free-DOF positions, shape (n_nodes, 3) int32; -1 where a component is
    supported or the node carries no material.

    Raises
    ------
    ValueError
        Past the 32-bit index range (2^31 free DOFs).
    """
    if dofs.n_free >= 2**31:
        raise ValueError(f"{dofs.n_free} free DOFs exceed the 32-bit index range")
    out = np.full((model.n_nodes, 3), -1, dtype=np.int32)
    out[dofs.grid_nodes] = dofs.free_index.reshape(-1, 3)
    return out


@numba.njit(cache=True, parallel=True)
def _hex8_product(
    T: np.ndarray, types: np.ndarray, fmap: np.ndarray, nshape: tuple, x: np.ndarray, y: np.ndarray
) -> None:  # pragma: no cover - numba
    """``y = K x`` on the free DOFs (see :func:`hex8_product`); one node slab a thread."""
    NX, NY, NZ = nshape
    for i in numba.prange(NX):
        i_lo, i_hi = max(i - 1, 0), min(i + 1, NX - 1)
        for j in range(NY):
            j_lo, j_hi = max(j - 1, 0), min(j + 1, NY - 1)
            for k in range(NZ):
                n = (i * NY + j) * NZ + k
                f0, f1, f2 = fmap[n, 0], fmap[n, 1], fmap[n, 2]
                if f0 < 0 and f1 < 0 and f2 < 0:
                    continue
                t = types[n]
                k_lo, k_hi = max(k - 1, 0), min(k + 1, NZ - 1)
                s0 = 0.0
                s1 = 0.0
                s2 = 0.0
                for ii in range(i_lo, i_hi + 1):
                    for jj in range(j_lo, j_hi + 1):
                        o0 = (ii - i + 1) * 9 + (jj - j + 1) * 3 - k + 1
                        m0 = (ii * NY + jj) * NZ
                        for kk in range(k_lo, k_hi + 1):
                            m = m0 + kk
                            o = o0 + kk
                            g = fmap[m, 0]
                            x0 = x[g] if g >= 0 else 0.0
                            g = fmap[m, 1]
                            x1 = x[g] if g >= 0 else 0.0
                            g = fmap[m, 2]
                            x2 = x[g] if g >= 0 else 0.0
                            # one term at a time, columns in increasing order: the sums of
                            # scipy's CSR product of the assembled matrix, term for term
                            # (a void coupling or a supported column adds an exact 0)
                            s0 += T[t, o, 0, 0] * x0
                            s0 += T[t, o, 0, 1] * x1
                            s0 += T[t, o, 0, 2] * x2
                            s1 += T[t, o, 1, 0] * x0
                            s1 += T[t, o, 1, 1] * x1
                            s1 += T[t, o, 1, 2] * x2
                            s2 += T[t, o, 2, 0] * x0
                            s2 += T[t, o, 2, 1] * x1
                            s2 += T[t, o, 2, 2] * x2
                if f0 >= 0:
                    y[f0] = s0
                if f1 >= 0:
                    y[f1] = s1
                if f2 >= 0:
                    y[f2] = s2


def hex8_product(
    T: np.ndarray,
    types: np.ndarray,
    fmap: np.ndarray,
    nshape: tuple[int, int, int],
    x: np.ndarray,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """``K x`` for a free-DOF vector, ``K`` the condensed assembled stiffness [N]: the bits of
    scipy's CSR product of :func:`fem_reference.assembly.assemble_free` (each row summed one
    term at a time in increasing column order, void couplings and supported columns adding
    exact zeros), whatever the thread count.

    Parameters
    ----------
    T : ndarray, shape (256, 27, 3, 3)
        :func:`stencil_table` [N/m].
    types : ndarray of uint8, shape (n_nodes,)
        :func:`node_types`.
    fmap : ndarray of int32, shape (n_nodes, 3)
        :func:`free_map`.
    nshape : tuple of int
        The node grid (nx + 1, ny + 1, nz + 1).
    x : ndarray, shape (n_free,)
        Displacements [m].
    out : ndarray, shape (n_free,), optional
        Written in place if given (every entry is written).
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.empty_like(x) if out is None else out
    _hex8_product(T, types, fmap, tuple(int(s) for s in nshape), x, y)
    return y


class HexStiffness:
    """The condensed stiffness ``K`` of a linear voxel model as a product, never assembled.

    The product of :func:`fem_reference.assembly.assemble_free`'s matrix bit for bit (see
    :func:`hex8_product`), at 13 bytes a node instead of ~3 KB a voxel.

    Parameters
    ----------
    model : VoxelModel
    dofs : Dofs
        Its free-DOF numbering (:func:`numerics.stiffness.dofs_of`).
    Ke : ndarray, shape (24, 24)
        The element matrix [N/m] (:func:`fem_reference.assembly.element_stiffness`).

    Attributes
    ----------
    shape : (int, int)
        ``(n_free, n_free)``.
    fmap : ndarray of int32, shape (n_nodes, 3)
        :func:`free_map`.
    """

    def __init__(self, model: VoxelModel, dofs: Dofs, Ke: np.ndarray) -> None:
        self.Ke = np.ascontiguousarray(Ke, dtype=np.float64)
        self.table = stencil_table(self.Ke)
        self.types = node_types(model)
        self.fmap = free_map(model, dofs)
        self.nshape = tuple(int(s) for s in model.node_shape)
        self.shape = (dofs.n_free, dofs.n_free)
        self.dtype = np.dtype(np.float64)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """``K x``, (n_free,) -> (n_free,) [m -> N]."""
        return hex8_product(self.table, self.types, self.fmap, self.nshape, x)

    __call__ = matvec

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        return self.matvec(x)


__all__ = [
    "HexStiffness",
    "free_map",
    "hex8_product",
    "node_types",
    "stencil_table",
]
