"""Geometric multigrid on the voxel grid: a preconditioner that costs a few force passes.

The voxel grid is structured, so a multigrid hierarchy needs no matrix on the fine level and
no aggregation: coarse voxels of 2 x 2 x 2 fine ones (2 x 2 x 1 along an axis too thin to
coarsen), trilinear interpolation between the node grids, and on every coarse level the
Galerkin operator ``P^T K_0 P`` of the fine small-strain hexahedral stiffness, which on
nested trilinear grids is *element-local*: a coarse voxel's 24 x 24 matrix is the sum over
the fine voxels it holds of ``rho_f W_f^T K_e W_f`` (``W_f`` the trilinear weights of the
coarse corners at the fine voxel's corners).  So each coarse level costs one dense product
``(coarse voxels, fine voxels per coarse voxel) @ (fine voxels per coarse voxel, 576)``,
whatever the design's holes, and stores a 27-point node stencil (27 x 3 x 3 per node).

The fine level's operator is the caller's (:class:`VoxelMultigrid` ``operator``): HMPS's
exact Hessian product (0.84 of a force pass), cheaper than any assembled ``K_0`` product.
Smoothing is Chebyshev on ``D^-1 A`` (``D``: the hex8 ``K_0`` diagonal on the fine level,
the stencil's own diagonal on the coarse ones) over
``[lambda_max / CHEB_RATIO, lambda_max]``, with ``lambda_max`` from a few Lanczos steps;
the coarsest level is a sparse Cholesky-like LU.  The V-cycle is symmetric positive definite
(same polynomial before and after the coarse correction), so it preconditions CG.

Supports on the coarse grids: a coarse node's component is held where any held node of the
finer grid lies in its interpolation support, so a coarse correction never moves a support;
a coarse node that carries no material (zero diagonal) is dropped.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from voxel.model import CORNERS, VoxelModel

from .stiffness import OFFSETS, Dofs, hex8_diagonal, hex8_stiffness, stiffness_free

log = logging.getLogger(__name__)

#: Chebyshev smoothing interval ``[lambda_max / CHEB_RATIO, lambda_max]`` (the usual choice
#: for elasticity: the upper part of the spectrum is what the coarse grid cannot represent).
CHEB_RATIO = 30.0
#: Safety factor on the Lanczos estimate of ``lambda_max`` (the estimate is from below;
#: Chebyshev amplifies what lies above its interval).
LMAX_SAFETY = 1.1
#: Lanczos steps for the fine level's ``lambda_max`` (each one a Hessian product).  Measured on
#: ``K_0`` of the full beam, 8 steps against 80 (benchmarks/RESULTS.md, "Measurements cited by
#: the code"): 2.81 / 2.86 solid, 3.16 / 3.27 and 3.47 / 3.63 at fill 0.84 and 0.69, within
#: LMAX_SAFETY; 8 power iterations had given 2.75 and 2.86 at those fills, below the spectrum by
#: more than the safety factor, and the CG took 119 and 500+ iterations there instead of 92
#: and 323.
LANCZOS_STEPS = 8
#: ... and for a coarse level's (stencil products: cheap).
COARSE_LANCZOS = 20
#: Chebyshev degree of each smoothing.  Each degree costs two fine operator products per
#: V-cycle; measured on the full beam at 18 000x (2 threads, 3 runs each; benchmarks/RESULTS.md,
#: "Measurements cited by the code"): degree 1, 32 CG iterations, 0.59-0.62 s; degree 2, 26
#: iterations, 0.63-0.87 s; the full block at 1x: 19 iterations, 3.3 s against 12, 3.6-4.1 s.
DEGREE = 1
#: Chebyshev degree on the first coarse level and on the deeper ones.  Their stencil products
#: are cheap (the full block's first coarse level, 110 k DOFs: 6-8 ms against 30 ms for a fine
#: Hessian product; the deeper levels 8x less each), and strong coarse smoothing is what keeps
#: the V-cycle's quality on the plate-like beam, whose coarse voxels grow flat (2^L x 2^L x 1).
#: Measured at 1x (2 threads; benchmarks/RESULTS.md, "Measurements cited by the code"), CG
#: iterations per solve for the clamped beam at scale 0.5 / 1 / 2 with one degree on every
#: coarse level: 1, 10 / 16 / 28; 2, 8 / 10 / 17; 4, 7 / 8 / 11; 6, 7 / 8 / 9; with (3, 6):
#: 7 / 8 / 10.  Wall time, fastest of 2-4 runs: full beam at 18 000x, 6: 0.51 s (16 CG), (3, 6):
#: 0.51 s (20), 1: 0.57 s (32); full block at 1x and 10 000x, 6: 3.31 / 4.80 s, (2, 6):
#: 3.09 / 4.31 s, (3, 6): 2.98 / 4.49 s.
COARSE_DEGREE = (3, 6)
#: Storage of the smoothed coarse levels' stencils (products accumulate in float64).  Their
#: apply streams 243 coefficients per node and is memory-bound on these machines (~4 GB/s a
#: core): the full block's first coarse level took 5.6 ms in float32 against 8.7 ms in
#: float64 (best of 7; medians 9.0 / 15.5 ms).  Rounding a preconditioner's coefficients to
#: 6e-8 changes neither the equilibrium (HMPS's own residual is tested) nor, measurably, the
#: CG count; the directly solved coarsest level keeps float64.
STENCIL_DTYPE = np.float32
#: Coarsen until a level has at most this many free DOFs; it is then solved directly.
COARSEST_DOFS = 3_000
#: An axis is coarsened while its voxel count is at least this.
MIN_AXIS = 4


@dataclass
class _Level:
    nshape: tuple[int, int, int]  # nodes
    factors: tuple[int, int, int]  # coarsening from the level above (1 or 2 per axis)
    mask: np.ndarray  # (n_nodes, 3) 1.0 on free active DOFs, 0.0 elsewhere
    # (n_nodes, 27, 3, 3) [N/m] as assembled; None on the fine level and once typed
    stencil: np.ndarray | None
    dinv: np.ndarray  # inverse diagonal, (n_nodes, 3) (fine level: (n_free,))
    lmax: float = math.nan
    prolong: tuple = ()  # _transfer tables: this level's field onto the next finer level's grid
    restrict: tuple = ()  # _transfer tables: the next finer level's field onto this level's grid
    table: np.ndarray | None = (
        None  # (n_types, 27, 3, 3) STENCIL_DTYPE: the distinct stencils the cycle applies
    )
    index: np.ndarray | None = None  # (n_nodes,) int64: each node's row of ``table``
    types: np.ndarray | None = (
        # (n_nodes,) int64: the node's solid-neighbour bits (0-255), -1 next to a partly solid
        # coarse voxel
        None
    )


def _stored_stencil(lev: _Level) -> np.ndarray:
    """The (n_nodes, 27, 3, 3) stencil a coarse level applies (its typed table expanded)."""
    return lev.table[lev.index] if lev.table is not None else lev.stencil  # type: ignore[index, return-value]


def _trilinear_weights(F: tuple[int, int, int]) -> np.ndarray:
    """Weights of a coarse voxel's 8 corners at the corners of each fine voxel it holds.

    Returns shape (F0 F1 F2, 8 fine corners, 8 coarse corners), fine voxels in C order.
    """
    f = np.array(list(np.ndindex(*F)), dtype=np.float64)  # (nloc, 3)
    xi = (f[:, None, :] + CORNERS[None, :, :]) / np.asarray(F, dtype=np.float64)  # (nloc, 8, 3)
    # (nloc, 8, 8, 3)
    w = np.where(CORNERS[None, None, :, :] == 1, xi[:, :, None, :], 1.0 - xi[:, :, None, :])
    return w.prod(axis=-1)


@functools.lru_cache(maxsize=8)
def _galerkin_basis(F: tuple[int, int, int], E: float, nu: float, l0: float) -> np.ndarray:
    """``W_f^T K_e W_f`` for each fine voxel position ``f`` in a coarse voxel, (nloc, 576) [N/m]."""
    W = _trilinear_weights(F)
    K4 = hex8_stiffness(E, nu, l0).reshape(8, 3, 8, 3)
    B = np.einsum("nak,aibj->nkibj", W, K4, optimize=True)
    B = np.einsum("nkibj,nbl->nkilj", B, W, optimize=True)  # (nloc, 8, 3, 8, 3)
    out = np.ascontiguousarray(B.reshape(W.shape[0], 576))
    out.setflags(write=False)
    return out


def coarse_element_matrices(
    rho: np.ndarray, F: tuple[int, int, int], E: float, nu: float, l0: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int]]:
    """Galerkin matrices of the coarse voxels of ``F`` fine voxels per axis: one shared by
    every fully solid coarse voxel, one for each of the others.

    Parameters
    ----------
    rho : ndarray, shape (nx, ny, nz)
        Fine voxel stiffness factors (1 solid, 0 void).
    F : tuple of int
        Fine voxels per coarse voxel along each axis.
    E, nu : float
        Young's modulus [Pa] and Poisson's ratio.
    l0 : float
        Fine voxel edge [m].

    Returns
    -------
    Kc : ndarray, shape (p, 24, 24)
        The matrices [N/m]: ``Kc[0]`` the solid coarse voxel's, then one per partly solid one.
    pattern : ndarray of int64, shape (m,)
        Each coarse voxel's row of ``Kc``.
    which : ndarray of int64, shape (m,)
        Their flat indices in the coarse voxel grid.
    cshape : tuple of int
        The coarse voxel grid.
    """
    cshape = tuple(-(-s // f) for s, f in zip(rho.shape, F))
    padded = np.zeros(tuple(c * f for c, f in zip(cshape, F)))
    padded[: rho.shape[0], : rho.shape[1], : rho.shape[2]] = rho
    R = (
        padded.reshape(cshape[0], F[0], cshape[1], F[1], cshape[2], F[2])
        .transpose(0, 2, 4, 1, 3, 5)
        .reshape(-1, F[0] * F[1] * F[2])
    )
    which = np.flatnonzero(R.sum(axis=1) > 0.0)
    rows = R[which]
    partial = np.flatnonzero(rows.min(axis=1) < 1.0)
    pattern = np.zeros(len(which), dtype=np.int64)
    pattern[partial] = 1 + np.arange(len(partial))
    patterns = np.vstack([np.ones((1, rows.shape[1])), rows[partial]])
    Kc = (patterns @ _galerkin_basis(tuple(F), E, nu, l0)).reshape(-1, 24, 24)
    return Kc, pattern, which, cshape  # type: ignore[return-value]


@numba.njit(cache=True, parallel=True)
def _assemble_stencil(
    Kc: np.ndarray,
    pattern: np.ndarray,
    which: np.ndarray,
    slab_start: np.ndarray,
    vshape: tuple,
    nshape: tuple,
    corners: np.ndarray,
    S: np.ndarray,
) -> None:  # pragma: no cover - numba
    """Add element matrices ``Kc[pattern[e]]`` into the node stencil ``S`` (n_nodes, 27, 3, 3).

    ``which`` is sorted, so the elements of voxel slab ``i`` (first index) are
    ``slab_start[i]:slab_start[i + 1]``; slabs of one parity share no node, so each parity is
    one parallel loop (the sums per node keep a fixed order: any thread count, the same S).
    """
    ny, nz = vshape[1], vshape[2]
    NY, NZ = nshape[1], nshape[2]
    n_slabs = slab_start.size - 1
    for parity in range(2):
        for h in numba.prange((n_slabs - parity + 1) // 2):
            i = 2 * h + parity
            for e in range(slab_start[i], slab_start[i + 1]):
                v = which[e]
                ke = pattern[e]
                j, k = (v // nz) % ny, v % nz
                for a in range(8):
                    na = ((i + corners[a, 0]) * NY + (j + corners[a, 1])) * NZ + (k + corners[a, 2])
                    for b in range(8):
                        off = (
                            (corners[b, 0] - corners[a, 0] + 1) * 9
                            + (corners[b, 1] - corners[a, 1] + 1) * 3
                            + (corners[b, 2] - corners[a, 2] + 1)
                        )
                        for p in range(3):
                            for q in range(3):
                                S[na, off, p, q] += Kc[ke, 3 * a + p, 3 * b + q]


@numba.njit(cache=True, parallel=True)
def _stencil_apply(
    T: np.ndarray, index: np.ndarray, x: np.ndarray, mask: np.ndarray, nshape: tuple, y: np.ndarray
) -> None:  # pragma: no cover - numba
    """``y = mask * (S x)`` on a node grid, node ``n``'s stencil ``T[index[n]]``; ``x``, ``y`` and
    ``mask`` of shape (n_nodes, 3)."""
    NX, NY, NZ = nshape
    for i in numba.prange(NX):
        i_lo, i_hi = max(i - 1, 0), min(i + 1, NX - 1)
        for j in range(NY):
            j_lo, j_hi = max(j - 1, 0), min(j + 1, NY - 1)
            for k in range(NZ):
                k_lo, k_hi = max(k - 1, 0), min(k + 1, NZ - 1)
                n = (i * NY + j) * NZ + k
                t = index[n]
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
                            x0, x1, x2 = x[m, 0], x[m, 1], x[m, 2]
                            s0 += T[t, o, 0, 0] * x0 + T[t, o, 0, 1] * x1 + T[t, o, 0, 2] * x2
                            s1 += T[t, o, 1, 0] * x0 + T[t, o, 1, 1] * x1 + T[t, o, 1, 2] * x2
                            s2 += T[t, o, 2, 0] * x0 + T[t, o, 2, 1] * x1 + T[t, o, 2, 2] * x2
                y[n, 0] = mask[n, 0] * s0
                y[n, 1] = mask[n, 1] * s1
                y[n, 2] = mask[n, 2] * s2


@numba.njit(cache=True, parallel=True)
def _chebyshev_step(
    x: np.ndarray,
    r: np.ndarray,
    d: np.ndarray,
    Ad: np.ndarray,
    dinv: np.ndarray,
    c1: float,
    c2: float,
) -> None:  # pragma: no cover - numba
    """One Chebyshev step in place, on flat arrays: ``x += d; r -= A d; d = c1 d + c2 D^-1 r``
    (five numpy passes and their temporaries in one: 0.21 of 1.46 s in 50 V-cycles on the full
    beam was numpy's vector arithmetic)."""
    for i in numba.prange(x.shape[0]):
        x[i] += d[i]
        ri = r[i] - Ad[i]
        r[i] = ri
        d[i] = c1 * d[i] + c2 * (dinv[i] * ri)


@numba.njit(cache=True, parallel=True)
def _transfer(
    src: np.ndarray,
    src_shape: tuple,
    ix: np.ndarray,
    wx: np.ndarray,
    iy: np.ndarray,
    wy: np.ndarray,
    iz: np.ndarray,
    wz: np.ndarray,
    mask: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - numba
    """A separable grid transfer: ``out[I, J, K] = mask * sum w_x w_y w_z src[ix, iy, iz]``.

    ``ix[I]`` / ``wx[I]`` (one row per output index along x, shape (n_out, width)) are the
    source indices and weights along x (:func:`_axis_tables`), likewise y and z; ``src`` and
    ``out`` are node fields of shape (n_nodes, 3).
    """
    SY, SZ = src_shape[1], src_shape[2]
    NX, NY, NZ = ix.shape[0], iy.shape[0], iz.shape[0]
    for I in numba.prange(NX):
        for J in range(NY):
            for K in range(NZ):
                s0 = 0.0
                s1 = 0.0
                s2 = 0.0
                for a in range(ix.shape[1]):
                    for b in range(iy.shape[1]):
                        wab = wx[I, a] * wy[J, b]
                        if wab == 0.0:
                            continue
                        m0 = (ix[I, a] * SY + iy[J, b]) * SZ
                        for c in range(iz.shape[1]):
                            w = wab * wz[K, c]
                            m = m0 + iz[K, c]
                            s0 += w * src[m, 0]
                            s1 += w * src[m, 1]
                            s2 += w * src[m, 2]
                n = (I * NY + J) * NZ + K
                out[n, 0] = mask[n, 0] * s0
                out[n, 1] = mask[n, 1] * s1
                out[n, 2] = mask[n, 2] * s2


def _axis_tables(
    n_fine: int, n_coarse: int, factor: int
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Trilinear interpolation along one axis of node grids, as :func:`_transfer` tables.

    Returns ``(prolong, restrict)``: ``prolong`` (index, weight) arrays of shape (n_fine, 2)
    ((n_fine, 1) for an axis not coarsened, whose tables are the identity),
    the coarse nodes each fine node interpolates (fine ``2I`` is coarse ``I``; ``2I + 1`` is
    half ``I`` and half ``I + 1``); ``restrict`` of shape (n_coarse, 3), their transpose.
    Unused slots have weight 0 and index 0.
    """
    if factor == 1:
        one = (np.arange(n_fine)[:, None], np.ones((n_fine, 1)))
        return one, one
    P = np.zeros((n_fine, n_coarse))
    for i in range(n_fine):
        P[i, i // 2] += 1.0 if i % 2 == 0 else 0.5
        if i % 2 == 1:
            P[i, i // 2 + 1] += 0.5

    def table(A: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
        idx = np.zeros((A.shape[0], width), dtype=np.int64)
        w = np.zeros((A.shape[0], width))
        for r in range(A.shape[0]):
            nz = np.flatnonzero(A[r])
            idx[r, : nz.size], w[r, : nz.size] = nz, A[r, nz]
        return idx, w

    return table(P, 2), table(P.T, 3)


def _coarse_fixed(
    fixed: np.ndarray, F: tuple[int, int, int], cn: tuple[int, int, int]
) -> np.ndarray:
    """Coarse node components held where a held fine node lies in their support.

    ``fixed`` (fine nodes..., 3) bool; along an axis coarsened by 2, coarse node ``I`` holds
    what any of the fine nodes ``2I - 1, 2I, 2I + 1`` holds.  Returns (cn..., 3) bool.
    """
    out = fixed
    for a in range(3):
        if F[a] == 1:
            continue
        n = cn[a]
        f = np.moveaxis(out, a, 0)
        pad = np.zeros((2 * n + 1,) + f.shape[1:], dtype=bool)  # fine nodes -1 .. 2n - 1
        pad[1 : f.shape[0] + 1] = f
        pooled = pad[0 : 2 * n : 2] | pad[1 : 2 * n + 1 : 2] | pad[2 : 2 * n + 1 : 2]
        out = np.moveaxis(pooled, 0, a)
    return np.ascontiguousarray(out[: cn[0], : cn[1], : cn[2]])


class VoxelMultigrid:
    """A geometric multigrid V-cycle approximating ``K^-1`` on a model's free DOFs.

    Parameters
    ----------
    model : VoxelModel
    dofs : Dofs
        The free-DOF numbering of the vectors :meth:`solve` takes
        (:func:`numerics.stiffness.dofs_of`).
    operator : callable, optional
        The fine level's ``v -> K v`` on the free DOFs, shape (n,) -> (n,) [N/m]; it may be set
        or replaced later (:meth:`bind`); :meth:`solve` needs one.
    degree : int, optional
        Chebyshev degree of each fine-level smoothing (before and after the coarse correction;
        :data:`DEGREE` if not given).
    lmax : float, optional
        ``lambda_max`` of the fine ``D^-1 K`` (with its safety factor), e.g. another design's
        :attr:`fine_lmax`; estimated at the first :meth:`solve` when not given.
    lmax_source : VoxelModel, optional
        The design ``lmax`` was estimated on (kept as :attr:`lmax_source`, so that a chain of
        designs can tell how far it has drifted from it).
    coarsest : int
        Coarsen until a level has at most this many free DOFs (that level is solved directly).

    Attributes
    ----------
    kind : str
        ``"gmg"``, or ``"gmg (reused lambda_max)"`` when ``lmax`` was given.
    setup_s : float
        Hierarchy set-up time [s] (the fine ``lambda_max`` is estimated at the first
        :meth:`solve` and added then).
    sizes : list of int
        Free DOFs per level, fine first.
    """

    def __init__(
        self,
        model: VoxelModel,
        dofs: Dofs,
        operator: Callable[[np.ndarray], np.ndarray] | None = None,
        degree: int | None = None,
        lmax: float | None = None,
        lmax_source: VoxelModel | None = None,
        coarsest: int = COARSEST_DOFS,
    ) -> None:
        t0 = time.perf_counter()
        self.model = model
        self.dofs = dofs
        self.n = dofs.n_free
        self.degree = DEGREE if degree is None else int(degree)
        self.coarse_degree = COARSE_DEGREE
        self._free_flat = (3 * dofs.grid_nodes[:, None] + np.arange(3)).ravel()[dofs.free]
        self._n_nodes = model.n_nodes
        rho = model.solid.astype(np.float64)
        diag0 = hex8_diagonal(model, dofs)  # the fine level's Jacobi scaling
        mask0 = np.zeros((model.n_nodes, 3))
        mask0.reshape(-1)[self._free_flat] = 1.0
        fine = _Level(
            model.node_shape,
            (1, 1, 1),
            mask0,
            None,
            1.0 / diag0,
            math.nan if lmax is None else float(lmax),
        )
        self.levels: list[_Level] = [fine]
        self._coarsen(model, rho, coarsest)
        self._operator = operator
        self.kind = "gmg" if lmax is None else "gmg (reused lambda_max)"
        #: The design the fine ``lambda_max`` was estimated on (this one once estimated here).
        self.lmax_source: VoxelModel | None = lmax_source if lmax is not None else None
        self._coarse_solver(self.levels[-1])  # from the float64 stencil
        for lev in self.levels[1:-1]:
            if lev.stencil is not None:
                lev.table, lev.index = _typed_stencil(lev.stencil, lev.types)
                lev.stencil = None
            lev.lmax = LMAX_SAFETY * self._lambda_max(
                lambda v, lev=lev: self._apply(lev, v), lev.dinv, lev.mask, COARSE_LANCZOS
            )
        self.sizes = [self.n] + [int(lev.mask.sum()) for lev in self.levels[1:]]
        self.setup_s = time.perf_counter() - t0
        log.debug(
            "%s: geometric multigrid, levels %s free DOFs, set-up %.2f s",
            model.name,
            self.sizes,
            self.setup_s,
        )

    def _coarsen(self, model: VoxelModel, rho: np.ndarray, coarsest: int) -> None:
        """Append the coarse levels to :attr:`levels`: Galerkin stencils of the design's
        element-local products (``rho``: its solid voxels as 0/1, ``(nx, ny, nz)``), halving
        each axis at least :data:`MIN_AXIS` voxels long, until a level has at most ``coarsest``
        free DOFs or no axis halves."""
        E, nu = model.material.E, model.material.nu
        # only the supports: void nodes carry nothing into the element-local Galerkin product,
        # and holding them (as a first version did) spread holds over every coarse node near a
        # hole and emptied the coarse space (full beam at fill 0.73: CG 369 -> 84 without them)
        fixed = model.effective_fixed.copy()
        F = [1, 1, 1]
        n_free = self.n
        vshape = model.shape
        while n_free > coarsest:
            step = tuple(2 if s >= MIN_AXIS else 1 for s in vshape)
            if step == (1, 1, 1):
                break
            F = [f * s for f, s in zip(F, step)]
            Kc, pattern, which, cshape = coarse_element_matrices(rho, tuple(F), E, nu, model.l0)
            nshape = tuple(c + 1 for c in cshape)
            nn = int(np.prod(nshape))
            S = np.zeros((nn, 27, 3, 3))
            slab_start = np.searchsorted(which // (cshape[1] * cshape[2]), np.arange(cshape[0] + 1))
            _assemble_stencil(Kc, pattern, which, slab_start, cshape, nshape, CORNERS, S)
            del Kc
            diag = np.einsum("nii->ni", S[:, 13])
            fixed = _coarse_fixed(fixed, step, nshape) | (diag.reshape(nshape + (3,)) <= 0.0)  # type: ignore[arg-type]
            mask = (~fixed).reshape(-1, 3).astype(np.float64)
            dinv = np.where(mask > 0, 1.0 / np.where(diag > 0, diag, 1.0), 0.0)
            lev = _Level(nshape, step, mask, S, dinv)  # type: ignore[arg-type]
            lev.types = _node_types(pattern, which, cshape, nshape)  # type: ignore[arg-type]
            tables = [_axis_tables(self.levels[-1].nshape[a], nshape[a], step[a]) for a in range(3)]
            lev.prolong = tuple(x for t in tables for x in t[0])
            lev.restrict = tuple(x for t in tables for x in t[1])
            prev = self.levels[-1]
            if prev.stencil is not None and len(self.levels) > 1:
                # the level before is not the coarsest: its float64 stencil (1 944 bytes a node
                # of it, 243 a fine node at the first coarse level) becomes its typed table now
                # rather than after the whole hierarchy is built (the same table either way)
                prev.table, prev.index = _typed_stencil(prev.stencil, prev.types)
                prev.stencil = None
            self.levels.append(lev)
            n_free = int(mask.sum())
            vshape = cshape  # type: ignore[assignment]

    # -- set-up -------------------------------------------------------------------------------
    def bind(self, operator: Callable[[np.ndarray], np.ndarray] | None) -> None:
        """Set the fine level's operator (the ``lambda_max`` estimate is kept: the tangent of
        another state of the same design has nearly the same one, within LMAX_SAFETY); None
        lets go of the last one (and of the arrays it holds)."""
        self._operator = operator

    @property
    def fine_lmax(self) -> float | None:
        """The fine level's ``lambda_max`` of ``D^-1 K`` in use (safety factor included), or None
        before the first solve."""
        v = self.levels[0].lmax
        return v if math.isfinite(v) else None

    def _coarse_solver(self, lev: _Level) -> None:
        free = np.flatnonzero(lev.mask.reshape(-1) > 0)
        if lev.stencil is None:  # the fine level is the coarsest: no hierarchy (tiny model)
            K = stiffness_free(self.model, self.dofs)
            free_map = None
        else:
            K = _stencil_matrix(lev.stencil, lev.nshape)[free][:, free]
            free_map = free
        self._lu = scipy.sparse.linalg.splu(
            K.tocsc(),
            permc_spec="MMD_AT_PLUS_A",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )
        self._lu_free = free_map

    def _lambda_max(
        self,
        op: Callable[[np.ndarray], np.ndarray],
        dinv: np.ndarray,
        mask: np.ndarray | None,
        steps: int,
    ) -> float:
        """The largest eigenvalue of ``D^-1 A`` by ``steps`` Lanczos steps on the similar
        ``D^-1/2 A D^-1/2`` (the largest Ritz value: from below, and far closer than as many
        power iterations on designs with holes, whose spectrum's top is crowded)."""
        # fixed seed: the estimate (and so the solve) is reproducible
        rng = np.random.default_rng(7)
        s = np.sqrt(dinv)
        q = rng.standard_normal(dinv.shape) * (1.0 if mask is None else mask)
        q /= np.linalg.norm(q)
        q_prev = np.zeros_like(q)
        alpha: list[float] = []
        beta: list[float] = []
        b = 0.0
        for _ in range(steps):
            w = s * op(s * q)
            a = float(np.vdot(q, w))
            w -= a * q + b * q_prev
            alpha.append(a)
            b = float(np.linalg.norm(w))
            if not b > 1e-14 * abs(a):  # an invariant subspace: the Ritz values are exact
                break
            beta.append(b)
            q_prev, q = q, w / b
        k = len(alpha)
        T = np.diag(alpha) + np.diag(beta[: k - 1], 1) + np.diag(beta[: k - 1], -1)
        return float(np.linalg.eigvalsh(T)[-1])

    # -- the cycle ----------------------------------------------------------------------------
    def _apply(self, lev: _Level, x: np.ndarray) -> np.ndarray:
        y = np.empty_like(x)
        _stencil_apply(lev.table, lev.index, x, lev.mask, lev.nshape, y)
        return y

    def _op(self, k: int) -> Callable[[np.ndarray], np.ndarray]:
        if k == 0:
            if self._operator is None:
                raise RuntimeError("VoxelMultigrid: no fine operator bound")
            return self._operator
        lev = self.levels[k]
        return lambda v: self._apply(lev, v)

    def _chebyshev(
        self,
        op: Callable[[np.ndarray], np.ndarray],
        dinv: np.ndarray,
        b: np.ndarray,
        x: np.ndarray | None,
        lmax: float,
        degree: int,
    ) -> np.ndarray:
        """Chebyshev smoothing of ``A x = b`` on ``[lmax / CHEB_RATIO, lmax]`` of ``D^-1 A``,
        from ``x`` (updated in place) or from zero; the vector updates in one fused kernel."""
        lmin = lmax / CHEB_RATIO
        theta, delta = 0.5 * (lmax + lmin), 0.5 * (lmax - lmin)
        sigma = theta / delta
        rho = 1.0 / sigma
        if x is None:
            r = b.copy()
            x = np.zeros_like(b)
        else:
            r = b - op(x)
        d = dinv * r / theta
        xf, rf, df, dv = x.reshape(-1), r.reshape(-1), d.reshape(-1), dinv.reshape(-1)
        for k in range(degree):
            if k + 1 == degree:
                xf += df
                break
            Ad = op(d)
            rho_new = 1.0 / (2.0 * sigma - rho)
            _chebyshev_step(xf, rf, df, Ad.reshape(-1), dv, rho_new * rho, 2.0 * rho_new / delta)
            rho = rho_new
        return x

    def _cycle(self, k: int, b: np.ndarray) -> np.ndarray:
        lev = self.levels[k]
        if k == len(self.levels) - 1:
            if self._lu_free is None:
                return self._lu.solve(b)
            x = np.zeros(b.size)
            x[self._lu_free] = self._lu.solve(np.ascontiguousarray(b.reshape(-1)[self._lu_free]))
            return x.reshape(b.shape)
        op = self._op(k)
        deg = self.degree if k == 0 else self.coarse_degree[min(k, 2) - 1]
        x = self._chebyshev(op, lev.dinv, b, None, lev.lmax, deg)
        r = b - op(x)
        nxt = self.levels[k + 1]
        rg = self._to_grid(r) if k == 0 else r
        rc = np.empty((int(np.prod(nxt.nshape)), 3))
        _transfer(rg, lev.nshape, *nxt.restrict, nxt.mask, rc)
        ec = self._cycle(k + 1, rc)
        eg = np.empty((int(np.prod(lev.nshape)), 3))
        _transfer(ec, nxt.nshape, *nxt.prolong, lev.mask, eg)
        x = x + (self._from_grid(eg) if k == 0 else eg)
        return self._chebyshev(op, lev.dinv, b, x, lev.lmax, deg)

    def _to_grid(self, x: np.ndarray) -> np.ndarray:
        g = np.zeros(3 * self._n_nodes)
        g[self._free_flat] = x
        return g.reshape(-1, 3)

    def _from_grid(self, g: np.ndarray) -> np.ndarray:
        return g.reshape(-1)[self._free_flat]

    def solve(self, r: np.ndarray) -> np.ndarray:
        """One V-cycle: ``z ~ K^-1 r``, ``r`` of shape (n,) [N] -> [m]."""
        r = np.ascontiguousarray(r, dtype=np.float64)
        if len(self.levels) == 1:
            return self._lu.solve(r)
        fine = self.levels[0]
        if not math.isfinite(fine.lmax):
            t0 = time.perf_counter()
            fine.lmax = LMAX_SAFETY * self._lambda_max(self._op(0), fine.dinv, None, LANCZOS_STEPS)
            self.lmax_source = self.model
            self.setup_s += time.perf_counter() - t0
        return self._cycle(0, r)


def _node_types(
    pattern: np.ndarray,
    which: np.ndarray,
    cshape: tuple[int, int, int],
    nshape: tuple[int, int, int],
) -> np.ndarray:
    """Each coarse node's stencil type: which of its 8 coarse voxels are fully solid (bit ``k``
    for the voxel at corner offset ``CORNERS[k]`` below the node), or -1 next to a partly solid
    one.  Nodes of one type share their stencil: it is the sum of the same solid voxel
    matrix over the same corners.
    """
    inner = np.full(cshape, -1, dtype=np.int64)
    inner.reshape(-1)[which] = pattern
    P = np.full(tuple(c + 2 for c in cshape), -1, dtype=np.int64)
    P[1:-1, 1:-1, 1:-1] = inner
    bits = np.zeros(nshape, dtype=np.int64)
    partial = np.zeros(nshape, dtype=bool)
    for k, (a, b, c) in enumerate(CORNERS):
        nb = P[a : a + nshape[0], b : b + nshape[1], c : c + nshape[2]]
        bits |= (nb == 0).astype(np.int64) << k
        partial |= nb >= 1
    return np.where(partial, -1, bits).reshape(-1)


def _typed_stencil(S: np.ndarray, types: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct stencils of a level (``STENCIL_DTYPE``) and each node's row among them.

    A node of solid type (``types >= 0``) shares the stencil of the first node of its type;
    a node next to a partly solid coarse voxel keeps its own.  On solid regions the cycle
    then streams a few rows from cache instead of 243 coefficients a node from memory.
    """
    shared = np.flatnonzero(types >= 0)
    keys, first, inverse = np.unique(types[shared], return_index=True, return_inverse=True)
    own = np.flatnonzero(types < 0)
    table = np.concatenate([S[shared[first]], S[own]]).astype(STENCIL_DTYPE)
    index = np.empty(len(types), dtype=np.int64)
    index[shared] = inverse.reshape(-1)
    index[own] = len(keys) + np.arange(len(own))
    return table, index


def _stencil_matrix(S: np.ndarray, nshape: tuple[int, int, int]) -> scipy.sparse.csr_matrix:
    """The node stencil as a sparse matrix on all 3 n_nodes DOFs."""
    nn = int(np.prod(nshape))
    idx = np.arange(nn).reshape(nshape)
    rows, cols, vals = [], [], []
    for o, off in enumerate(OFFSETS):
        src = tuple(slice(max(0, -d), s - max(0, d)) for d, s in zip(off, nshape))
        dst = tuple(slice(max(0, d), s - max(0, -d)) for d, s in zip(off, nshape))
        i = idx[src].ravel()
        j = idx[dst].ravel()
        blk = S[i, o]  # (m, 3, 3)
        # row component p
        r = np.broadcast_to(3 * i[:, None, None] + np.arange(3)[None, :, None], blk.shape)
        # column component q
        c = np.broadcast_to(3 * j[:, None, None] + np.arange(3)[None, None, :], blk.shape)
        keep = blk != 0.0
        rows.append(r[keep])
        cols.append(c[keep])
        vals.append(blk[keep])
    return scipy.sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * nn, 3 * nn)
    )
