"""The HMPS lattice of a voxel model: particles, bonds, weights, volumes, A_i^{-1}.

Particles sit on the active nodes (docs/formulation.md §2).  Because every particle is a node of
the regular grid, a neighbour is a fixed *offset* on that grid: the lattice stores, per
particle, a bit mask over a stencil of offsets instead of a neighbour list.  Node arrays
live on a *padded* grid (the node grid with ``R = floor(r_e / l0)`` extra layers on every
side), so ``j = g + off[k]`` is always a valid index and needs no bounds check; padded and
inactive nodes hold zeros.  The padded grid is stored with the model's *longest* axis
fastest (for the 184 x 60 x 2 beam: x), and particles are ordered by padded-grid index and
cut into chunks of consecutive nodes, which is what lets the kernels stream neighbours
contiguously (see :mod:`hmps.kernels`).

Bonds only through material *[decision]*: an offset ``d`` from node ``n`` is a bond if the
points ``n + t d`` for ``t = 1/4, 1/2, 3/4`` each lie in the closure of a solid voxel (for
``r_e = 2.1 l0``: an edge needs one of its up to 4 voxels solid, a face diagonal one of its
2 voxels, a body diagonal its voxel, a 2-step bond both its edges), so two members one
voxel apart never stick together.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass

import numpy as np

from voxel.model import VoxelModel

log = logging.getLogger(__name__)

#: Smallest influence radius accepted, in units of l0 (paper: "r_e is set to 1.5 times the
#: particle spacing or more"; smaller radii leave too few neighbours and are unstable).
MIN_RE = 1.5
#: A_i is rejected when its smallest eigenvalue is below this fraction of its largest
#: (a single-voxel corner particle, the worst case of the lattice, has a ratio of ~0.2).
A_CONDITION_LIMIT = 1e-8
#: Sample points of the bonds-through-material rule, as fractions of the bond.
BOND_SAMPLES = (0.25, 0.5, 0.75)
#: Particles whose bound ``det A / (tr A)^3 <= lambda_min / lambda_max`` is at most this get
#: their exact eigenvalues checked against A_CONDITION_LIMIT (the bound is 0.02-0.04 on regular
#: particles and ~0.02 at a single-voxel corner; 1e-6 is far above both the limit and det's
#: round-off, ~1e-15 of tr^3).
SCREEN = 1e-6
#: Particles per block of the lattice build's float work (the moment inverses, 144 bytes a
#: particle; the float bond table, 256): 65 536 rows are 25 MiB, where the 2.2 million particles
#: of the block at twice the paper's resolution took 0.85 GiB at once.  A multiple of BLAS's
#: row blocking, so that the blocked sums are the whole table's (checked on 280 000 particles).
ROWS = 65_536


class LatticeError(ValueError):
    """A model the particle lattice cannot represent (e.g. r_e too small)."""


def stencil(r_e: float) -> np.ndarray:
    """Integer offsets ``d`` with ``0 < |d| <= r_e`` (units of l0), sorted by length then
    lexicographically.

    Returns
    -------
    ndarray of int64, shape (K, 3)
        32 offsets for r_e = 2.1: 6 at 1, 12 at sqrt 2, 8 at sqrt 3, 6 at 2.
    """
    R = int(math.floor(r_e + 1e-12))
    offs = [
        d
        for d in itertools.product(range(-R, R + 1), repeat=3)
        if 0 < sum(c * c for c in d) <= r_e * r_e + 1e-9
    ]
    offs.sort(key=lambda d: (sum(c * c for c in d), d))
    return np.array(offs, dtype=np.int64).reshape(-1, 3)


def weight(r: np.ndarray, r_e: float, kind: str) -> np.ndarray:
    """Bond weight w(|r0|) for lengths ``r`` in units of l0.

    ``"mps"``: ``r_e/r - 1`` (the MPS kernel, default); ``"quadratic"``: ``(r_e/r)^2 - 1``.
    """
    if kind == "mps":
        return r_e / r - 1.0
    if kind == "quadratic":
        return (r_e / r) ** 2 - 1.0
    raise LatticeError(f"weight must be 'mps' or 'quadratic', got {kind!r}")


def _closure_offsets(p: np.ndarray) -> list[tuple[int, int, int]]:
    """Voxel offsets (relative to a node) whose closed voxel contains the point ``p`` (node
    units)."""
    per_axis = []
    for c in p:
        if abs(c - round(c)) < 1e-12:
            per_axis.append((int(round(c)) - 1, int(round(c))))
        else:
            per_axis.append((int(math.floor(c)),))
    return list(itertools.product(*per_axis))


@dataclass(frozen=True, eq=False)
class Lattice:
    """Particles and bonds of one design (rebuilt whenever the design changes).

    Attributes
    ----------
    model : VoxelModel
    r_e : float
        Influence radius in units of l0.
    pad : int
        Padding layers ``R`` of the padded node grid.
    grid_shape : tuple of int
        Padded node grid shape ``(nx+1+2R, ny+1+2R, nz+1+2R)`` (model axis order).
    strides : ndarray of int64, shape (3,)
        Flat-index stride of each model axis on the padded grid (the longest axis has 1).
    offsets : ndarray of int64, shape (K, 3)
        The stencil (:func:`stencil`), padded to a multiple of :data:`hmps.kernels.GROUP` with
        zero offsets of zero weight that never bond; ``n_stencil`` are real.
    n_stencil : int
        Number of real stencil offsets (32 for r_e = 2.1).
    off : ndarray of uint64, shape (K,)
        Flat padded-grid index offsets of the stencil (two's complement for negative ones).
    r0 : ndarray of float64, shape (K, 3)
        Reference bond vectors ``l0 d`` [m].
    wk : ndarray of float64, shape (K,)
        Weight of each stencil offset.
    node : ndarray of int64, shape (N, 3)
        Node-grid index ``(a, b, c)`` of each particle.
    gidx : ndarray of uint64, shape (N,)
        Padded-grid flat index of each particle, increasing.
    chunk_i, chunk_len, chunk_g : ndarray of uint64, int64, uint64, shape (C,)
        First particle, length (<= :data:`hmps.kernels.CHUNK`) and first grid index of
        each chunk of consecutive grid nodes.
    mask : ndarray of uint64, shape (N, ceil(K/64))
        Bond bits: bit ``k`` of particle ``i`` is set if ``i`` bonds with ``i + offsets[k]``.
    Ainv : ndarray of float64, shape (9, N)
        ``A_i^{-1}`` [1/m^2], row-major 3x3 per column, ``A_i = sum_j w_ij r0_ij (x) r0_ij``.
    M : ndarray of float64, shape (3, N)
        ``sum_j w_ij r0_ij`` [m] (zero for a particle with a full, symmetric neighbourhood).
    volume : ndarray of float64, shape (N,)
        Particle volumes ``V_i`` [m^3].
    n_i : ndarray of float64, shape (N,)
        Initial particle number density ``sum_j w_ij``.
    n0 : float
        ``max_i n_i`` (paper eq. 22).
    S : float
        ``sum_j w_ij |r0_ij|^2`` of a full interior neighbourhood [m^2] (24.536 l0^2 at 2.1).
    lam_mps : float
        ``sum |r0|^2 w / sum w`` of a full neighbourhood [m^2] (1.7017 l0^2 at 2.1).
    n_bonds : int
        Number of bonds (each pair once).
    """

    model: VoxelModel
    r_e: float
    pad: int
    grid_shape: tuple[int, int, int]
    strides: np.ndarray
    offsets: np.ndarray
    n_stencil: int
    off: np.ndarray
    r0: np.ndarray
    wk: np.ndarray
    node: np.ndarray
    gidx: np.ndarray
    chunk_i: np.ndarray
    chunk_len: np.ndarray
    chunk_g: np.ndarray
    mask: np.ndarray
    Ainv: np.ndarray
    M: np.ndarray
    volume: np.ndarray
    n_i: np.ndarray
    n0: float
    S: float
    lam_mps: float
    n_bonds: int

    @property
    def n_particles(self) -> int:
        """Number of particles (active nodes)."""
        return int(self.gidx.shape[0])

    @property
    def n_grid(self) -> int:
        """Number of padded-grid nodes."""
        return int(np.prod(self.grid_shape))

    def bonded(self) -> np.ndarray:
        """Bond table, bool, shape (N, K): ``bonded[i, k]`` iff ``i`` bonds with ``i +
        offsets[k]``."""
        K = len(self.wk)
        k = np.arange(K)
        return ((self.mask[:, k >> 6] >> (k & 63).astype(np.uint64)) & np.uint64(1)).astype(bool)

    def to_grid(self, values: np.ndarray) -> np.ndarray:
        """Scatter per-particle values, shape (N,) or (N, c), onto the padded grid: (G,) or (c,
        G)."""
        g = self.gidx.astype(np.int64)
        if values.ndim == 1:
            out = np.zeros(self.n_grid, dtype=values.dtype)
            out[g] = values
            return out
        out = np.zeros((values.shape[1], self.n_grid), dtype=values.dtype)
        out[:, g] = values.T
        return out

    def from_grid(self, grid: np.ndarray) -> np.ndarray:
        """Per-particle values of a padded-grid array (c, G): shape (N, c)."""
        return grid[:, self.gidx.astype(np.int64)].T

    def node_field_to_particles(self, field: np.ndarray) -> np.ndarray:
        """Take a node-grid field (nx+1, ny+1, nz+1, ...) at the particles: shape (N, ...)."""
        return field[self.node[:, 0], self.node[:, 1], self.node[:, 2]]

    def particles_to_node_field(self, values: np.ndarray) -> np.ndarray:
        """Place per-particle values (N, ...) on the node grid (zeros at inactive nodes)."""
        out = np.zeros(self.model.node_shape + values.shape[1:], dtype=values.dtype)
        out[self.node[:, 0], self.node[:, 1], self.node[:, 2]] = values
        return out


def _strides_longest_fastest(gshape: tuple[int, ...]) -> np.ndarray:
    """Flat strides of a grid stored with its longest axis fastest (ties: the later axis)."""
    order = sorted(range(3), key=lambda a: (gshape[a], a))  # slowest ... fastest
    strides = np.zeros(3, dtype=np.int64)
    step = 1
    for a in reversed(order):
        strides[a] = step
        step *= gshape[a]
    return strides


def _chunks(gflat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split sorted grid indices into runs of consecutive values, each at most CHUNK long."""
    from .kernels import CHUNK

    breaks = np.flatnonzero(np.diff(gflat) != 1) + 1
    starts = np.r_[0, breaks]
    ends = np.r_[breaks, len(gflat)]
    pieces = -(-(ends - starts) // CHUNK)  # ceil
    run = np.repeat(np.arange(len(starts)), pieces)
    k = np.arange(pieces.sum()) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    ci = starts[run] + k * CHUNK
    cl = np.minimum(CHUNK, ends[run] - ci)
    return ci.astype(np.int64), cl.astype(np.int64)


def _bond_grid(model: VoxelModel, true_offsets: np.ndarray, K: int, R: int) -> np.ndarray:
    """Which bonds exist, on the node grid: (nx+1, ny+1, nz+1, K) bool, one stencil offset at
    a time (vectorised over nodes); a bond joins two active nodes and runs through solid
    voxels at every :data:`BOND_SAMPLES` point (docs/formulation.md §2); the padding offsets
    ``k >= len(true_offsets)`` have none."""
    nshape = model.node_shape
    active = model.active_nodes
    sp = R + 1  # solid padded by R+1 voxels: every candidate voxel index is in range
    solid_p = np.pad(model.solid, sp, constant_values=False)
    active_p = np.pad(active, R, constant_values=False)
    nx1, ny1, nz1 = nshape
    bonded_grid = np.zeros(nshape + (K,), dtype=bool)
    for k, d in enumerate(true_offsets):
        ok = (
            active
            & active_p[
                R + d[0] : R + d[0] + nx1, R + d[1] : R + d[1] + ny1, R + d[2] : R + d[2] + nz1
            ]
        )
        for t in BOND_SAMPLES:
            hit = np.zeros(nshape, dtype=bool)
            for c in _closure_offsets(t * d.astype(np.float64)):
                a, b, e = sp + c[0], sp + c[1], sp + c[2]
                hit |= solid_p[a : a + nx1, b : b + ny1, e : e + nz1]
            ok &= hit
        bonded_grid[..., k] = ok
    return bonded_grid


def _moment_inverse(A: np.ndarray, screen: np.ndarray, node: np.ndarray) -> np.ndarray:
    """``A_i^-1`` of every particle as (9, N) structure-of-arrays, after the conditioning test.

    Parameters
    ----------
    A : ndarray, shape (N, 3, 3)
        The moment matrices [m^2].
    screen : ndarray, shape (N,)
        ``det A / (tr A)^3`` from :func:`hmps.kernels.lattice_moments` (small for a nearly
        singular ``A_i``: the screen before the exact eigenvalues).
    node : ndarray, shape (N, 3)
        Each particle's node (for the error).

    Raises
    ------
    LatticeError
        If some ``A_i`` has eigenvalue ratio at most :data:`A_CONDITION_LIMIT`.
    """
    # exact eigenvalues only where the bound det/tr^3 <= ratio does not already clear the limit
    # (SCREEN: regular particles sit at 0.02-0.04, and det's round-off is ~1e-15 of tr^3)
    doubt = np.flatnonzero(screen <= SCREEN)
    if doubt.size:
        eig = np.linalg.eigvalsh(A[doubt])
        bad = eig[:, 0] <= A_CONDITION_LIMIT * eig[:, 2]
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            i = int(doubt[j])
            raise LatticeError(
                f"particle at node {tuple(int(v) for v in node[i])} has an ill-conditioned moment "
                "matrix A_i "
                f"(eigenvalue ratio {eig[j, 0] / eig[j, 2]:.2e} <= {A_CONDITION_LIMIT:g}); its "
                "neighbours are (nearly) coplanar"
            )
    out = np.empty((9, A.shape[0]))
    for lo in range(0, A.shape[0], ROWS):
        out[:, lo : lo + ROWS] = np.linalg.inv(A[lo : lo + ROWS]).reshape(-1, 9).T
    return out


def _weighted_sums(
    bonded: np.ndarray, wk: np.ndarray, r0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``M = sum_j w_ij r0_ij`` as (3, N) [m] and ``n_i = sum_j w_ij`` as (N,), from the bond
    table ``bonded`` (N, K) bool, :data:`ROWS` particles at a time.

    The sums are BLAS products of the float bond table, as they were when the whole table was
    converted at once (8 bytes a bond: the build's largest array).  Their order matters: in a
    summation in stencil order an interior particle's ``M``, which the symmetric pairs cancel,
    is left at ~1e-19 m instead of 0, and the arch's snap ramp took 83 Newton iterations
    instead of 73 (tests/test_fast_judgement.py).
    """
    n = bonded.shape[0]
    M = np.empty((3, n))
    n_i = np.empty(n)
    for lo in range(0, n, ROWS):
        bf = bonded[lo : lo + ROWS].astype(np.float64)
        M[:, lo : lo + ROWS] = ((bf * wk) @ r0).T
        n_i[lo : lo + ROWS] = bf @ wk
    return M, n_i


def _padded_stencil(
    true_offsets: np.ndarray, r_e: float, weight_kind: str, group: int
) -> tuple[np.ndarray, np.ndarray]:
    """The stencil offsets (K, 3) int64 and their weights (K,), padded to a multiple of the
    kernels' unrolled ``group`` with zero offsets of zero weight."""
    n_true = len(true_offsets)
    lengths = np.sqrt((true_offsets**2).sum(axis=1).astype(np.float64))
    K = -(-n_true // group) * group
    offsets = np.zeros((K, 3), dtype=np.int64)
    offsets[:n_true] = true_offsets
    wk = np.zeros(K)
    wk[:n_true] = weight(lengths, r_e, weight_kind)
    return offsets, wk


def _volumes(model: VoxelModel, node: np.ndarray, volume: str) -> np.ndarray:
    """Particle volumes [m^3] of the nodes ``node`` (N, 3): ``"nodal"``, the solid voxels at the
    node / 8 x l0^3; ``"uniform"``, l0^3."""
    l0 = model.l0
    if volume == "nodal":
        return (
            model.solid_per_node[node[:, 0], node[:, 1], node[:, 2]].astype(np.float64)
            / 8.0
            * l0**3
        )
    return np.full(len(node), l0**3)


def build_lattice(
    model: VoxelModel, r_e: float = 2.1, weight_kind: str = "mps", volume: str = "nodal"
) -> Lattice:
    """Build the particle lattice of ``model``.

    Parameters
    ----------
    model : VoxelModel
    r_e : float
        Influence radius in units of l0, >= 1.5.
    weight_kind : {"mps", "quadratic"}
        Bond weight function.
    volume : {"nodal", "uniform"}
        ``"nodal"`` *[decision, default]*: ``V_i = (solid voxels at node i)/8 l0^3``;
        ``"uniform"`` *[paper]*: ``V_i = l0^3``.

    Raises
    ------
    LatticeError
        For ``r_e < 1.5``, an unknown option, or an ill-conditioned ``A_i``.
    """
    if not (isinstance(r_e, (int, float)) and math.isfinite(r_e)) or r_e < MIN_RE:
        raise LatticeError(
            f"r_e must be >= {MIN_RE} l0 (fewer neighbours make HMPS unstable), got {r_e!r}"
        )
    if volume not in ("nodal", "uniform"):
        raise LatticeError(f"volume must be 'nodal' or 'uniform', got {volume!r}")
    from .kernels import GROUP, lattice_moments

    l0 = model.l0
    true_offsets = stencil(r_e)
    n_true = len(true_offsets)
    offsets, wk = _padded_stencil(true_offsets, r_e, weight_kind, GROUP)
    K = len(wk)
    R = int(math.floor(r_e + 1e-12))
    nshape = model.node_shape
    gshape = tuple(n + 2 * R for n in nshape)
    strides = _strides_longest_fastest(gshape)

    active = model.active_nodes
    node = np.argwhere(active).astype(np.int64)
    gflat = ((node + R) * strides).sum(axis=1)
    order = np.argsort(gflat, kind="stable")
    node, gflat = node[order], gflat[order]
    bonded = _bond_grid(model, true_offsets, K, R)[node[:, 0], node[:, 1], node[:, 2]]  # (N, K)
    gidx = gflat.astype(np.uint64)
    chunk_i, chunk_len = _chunks(gflat)
    off = (offsets * strides).sum(axis=1).astype(np.int64).astype(np.uint64)  # wraps negatives
    nwords = (K + 63) // 64
    mask = np.zeros((len(node), nwords), dtype=np.uint64)
    r0 = offsets.astype(np.float64) * l0
    A9 = np.empty((len(node), 9))
    screen = np.empty(len(node))
    lattice_moments(np.ascontiguousarray(bonded), wk, r0, A9, mask, screen)
    Ainv = _moment_inverse(A9.reshape(-1, 3, 3), screen, node)
    del A9
    M, n_i = _weighted_sums(bonded, wk, r0)

    vol = _volumes(model, node, volume)
    S = float((wk * (r0**2).sum(axis=1)).sum())  # dummies have w = 0
    lam_mps = S / float(wk.sum())
    n_bonds = int(np.count_nonzero(bonded)) // 2
    del bonded
    what = (len(node), n_bonds, K, gshape)
    log.debug("lattice: %d particles, %d bonds, %d stencil offsets, padded grid %s", *what)
    chunk_g = gidx[chunk_i]
    frozen = (offsets, off, r0, wk, node, gidx, chunk_i, chunk_len, chunk_g, mask, Ainv, M)
    for arr in frozen + (vol, n_i, strides):
        arr.setflags(write=False)
    return Lattice(
        model=model,
        r_e=float(r_e),
        pad=R,
        grid_shape=gshape,  # type: ignore[arg-type]
        strides=strides,
        offsets=offsets,
        n_stencil=n_true,
        off=off,
        r0=r0,
        wk=wk,
        node=node,
        gidx=gidx,
        chunk_i=chunk_i.astype(np.uint64),
        chunk_len=chunk_len,
        chunk_g=chunk_g,
        mask=mask,
        Ainv=Ainv,
        M=M,
        volume=vol,
        n_i=n_i,
        n0=float(n_i.max()),
        S=S,
        lam_mps=lam_mps,
        n_bonds=n_bonds,
    )
