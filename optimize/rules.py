"""The CA-IESO update rules as pure functions over voxel arrays (docs/formulation.md §4).

Each rule takes and returns plain arrays; the driver (:mod:`optimize.driver`) strings them
together.  Ties are broken deterministically: a stable sort by value, then by voxel index.
Every rule acts on whole *mirror orbits* when the model is symmetric, so a symmetric design
stays exactly symmetric.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.ndimage

from voxel.model import AXES, DESIGN, FIXED_SOLID, mirror_field, voxels_touching
from voxel.topology import FACE


# -- sensitivity filter --------------------------------------------------------------------
def cone_kernel(r_b: float) -> np.ndarray:
    """Filter weights ``w = r_b - dist`` for voxel-centre distances ``dist < r_b`` (units of l0).

    Returns
    -------
    ndarray, shape (2R+1, 2R+1, 2R+1), R = ceil(r_b) - 1
    """
    R = max(0, math.ceil(r_b) - 1)
    d = np.arange(-R, R + 1, dtype=np.float64)
    dist = np.sqrt(d[:, None, None] ** 2 + d[None, :, None] ** 2 + d[None, None, :] ** 2)
    return np.where(dist < r_b, r_b - dist, 0.0)


def filter_sensitivity(alpha: np.ndarray, r_b: float) -> np.ndarray:
    """The r_b filter: ``sum_k w_ek alpha_k / sum_k w_ek`` over the voxels of the domain.

    Parameters
    ----------
    alpha : ndarray, shape (nx, ny, nz)
        Element sensitivities (strain energies, 0 for voids) [J].
    r_b : float
        Filter radius in units of l0 (paper 3).

    Returns
    -------
    ndarray, shape (nx, ny, nz)
        Filtered sensitivities; void voxels near the structure get a value (what CA uses).
    """
    w = cone_kernel(r_b)
    num = scipy.ndimage.correlate(alpha, w, mode="constant", cval=0.0)
    # kernel sum inside the domain
    den = scipy.ndimage.correlate(np.ones_like(alpha), w, mode="constant", cval=0.0)
    return num / den


# -- symmetry --------------------------------------------------------------------------------
def symmetrize(values: np.ndarray, axes: tuple[str, ...]) -> np.ndarray:
    """Average a voxel field over its mirror orbits (the mean of all mirror images)."""
    out = values.astype(np.float64)
    for name in axes:
        out = 0.5 * (out + mirror_field(out, AXES.index(name), vector=False))
    return out


def sensitivity(energy: np.ndarray, filter_radius: float, axes: tuple[str, ...]) -> np.ndarray:
    """The IESO sensitivity of each voxel: its element energy [J] filtered with radius ``r_b``
    (:func:`filter_sensitivity`) and averaged over the mirror orbits (:func:`symmetrize`), (nx, ny,
    nz)."""
    return symmetrize(filter_sensitivity(energy, filter_radius), axes)


def orbit_labels(shape: tuple[int, int, int], axes: tuple[str, ...]) -> np.ndarray:
    """Each voxel's orbit, named by the smallest flat voxel index in it, int64 (nx, ny, nz)."""
    idx = np.arange(int(np.prod(shape)), dtype=np.int64).reshape(shape)
    out = idx.copy()
    for name in axes:
        out = np.minimum(out, mirror_field(out, AXES.index(name), vector=False))
    return out


def orbits_in_order(
    values: np.ndarray, mask: np.ndarray, orbits: np.ndarray, descending: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Orbits wholly inside ``mask``, sorted by value (then orbit name), and their sizes.

    Returns
    -------
    names, sizes : ndarray of int64
        Orbit names (smallest flat voxel index, see :func:`orbit_labels`) and member counts.
    """
    o = orbits.ravel()
    m = mask.ravel()
    names, inverse, sizes = np.unique(o, return_inverse=True, return_counts=True)
    inside = np.bincount(inverse, weights=m.astype(np.float64), minlength=len(names)) == sizes
    val = np.zeros(len(names))
    val[inverse] = values.ravel()  # symmetric input: every member carries the same value
    keep = np.flatnonzero(inside)
    key = -val[keep] if descending else val[keep]
    order = keep[np.lexsort((names[keep], key))]
    return names[order], sizes[order]


def _select(names: np.ndarray, sizes: np.ndarray, count: int) -> tuple[np.ndarray, int]:
    """Take orbits in order while they fit in ``count`` voxels (skipping one that would
    overshoot)."""
    taken = []
    total = 0
    for name, size in zip(names, sizes):
        if total + size <= count:
            taken.append(name)
            total += int(size)
            if total == count:
                break
    return np.array(taken, dtype=np.int64), total


# -- IESO removal ------------------------------------------------------------------------------
def removal_count(n_current: int, n_target: int, rate: float, mode: str, n_design: int) -> int:
    """How many design voxels to remove this step: ``ceil(rate N)``, never below the target.

    ``mode = "relative"``: N is the current solid design count (the paper's IESO);
    ``"absolute"``: N is the design domain size (a fixed number per step).
    """
    base = n_current if mode == "relative" else n_design
    return max(0, min(math.ceil(rate * base), n_current - n_target))


def remove_lowest(
    values: np.ndarray,
    solid: np.ndarray,
    kind: np.ndarray,
    count: int,
    orbits: np.ndarray,
    keep: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Remove up to ``count`` solid design voxels of lowest ``values``, whole orbits at a time.

    ``keep`` (bool, (nx, ny, nz)): voxels that may not be removed this time (the ones the
    last CA step added, under the stability rule).

    Returns
    -------
    solid : ndarray of bool
        The new design (a copy).
    removed : int
        Voxels removed (``count`` unless no fitting orbit was left).
    """
    mask = solid & (kind == DESIGN) if keep is None else solid & (kind == DESIGN) & ~keep
    names, sizes = orbits_in_order(values, mask, orbits, descending=False)
    take, total = _select(names, sizes, count)
    out = solid.copy()
    out[np.isin(orbits, take)] = False
    return out, total


def smallest_removable_orbit(solid: np.ndarray, kind: np.ndarray, orbits: np.ndarray) -> int:
    """Size of the smallest orbit of solid design voxels (0 if none): the design is at the
    target once fewer than this many voxels are left above it."""
    _, sizes = orbits_in_order(
        np.zeros(solid.shape), solid & (kind == DESIGN), orbits, descending=False
    )
    return int(sizes.min()) if len(sizes) else 0


# -- CA addition -----------------------------------------------------------------------------
def ca_candidates(solid: np.ndarray, kind: np.ndarray) -> np.ndarray:
    """Void design voxels with at least one solid face neighbour, bool (nx, ny, nz)."""
    grown = scipy.ndimage.binary_dilation(solid, structure=FACE)
    return grown & ~solid & (kind == DESIGN)


def add_highest(
    values: np.ndarray,
    solid: np.ndarray,
    kind: np.ndarray,
    count: int,
    orbits: np.ndarray,
    exclude: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Add up to ``count`` CA candidates of highest ``values``, whole orbits at a time
    (``exclude``: voxels that may not be added this time)."""
    cand = ca_candidates(solid, kind) if exclude is None else ca_candidates(solid, kind) & ~exclude
    names, sizes = orbits_in_order(values, cand, orbits, descending=True)
    take, total = _select(names, sizes, count)
    out = solid.copy()
    out[np.isin(orbits, take)] = True
    return out, total


# -- connectivity -----------------------------------------------------------------------------
def loads_held(held: np.ndarray, kind: np.ndarray, loaded_voxels: np.ndarray) -> bool:
    """Whether every load pad voxel belongs to a held part."""
    pads = loaded_voxels & (kind == FIXED_SOLID)
    return bool(np.all(held[pads]))


def loaded_voxels(loads: np.ndarray) -> np.ndarray:
    """Voxels touching a loaded node, bool (nx, ny, nz)."""
    return voxels_touching(np.any(loads != 0.0, axis=-1))


# -- the corridor start (the stability rule's second start) ---------------------------------------
def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each of ``points`` (N, 3) to the segment from ``a`` to ``b`` (3,), the same
    units."""
    ab = b - a
    t = np.clip((points - a) @ ab / max(float(ab @ ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def corridor_start(
    kind: np.ndarray, loads: np.ndarray, fixed: np.ndarray, n_target: int, orbits: np.ndarray
) -> np.ndarray:
    """The design of ``n_target`` design voxels nearest the straight corridors from the load to the
    supports.

    The corridors are the segments from the centre of the loaded voxels to the nearest voxel
    of each *anchor*: each fixed-solid part that touches a supported node (the clamps of the
    beam, the columns of the block), or, where no fixed-solid part does, each face-connected
    group of voxels touching a supported node.  Design voxels are taken by their centre's
    distance to the nearest corridor, whole mirror orbits at a time, nearest first, until the
    target: bands of even width from the load to the anchors (the clamped beam's top girder,
    the block's top grillage from the pad to the column tops).  Such a design carries the load
    in bending and, once it sags, in tension: it has no arch to snap (measured,
    benchmarks/RESULTS.md: the quarter beam's 3-row girder at 0.197 volume is stable at 2.324x
    the small design's failure load, where the arches the rule had made from the small design
    failed at 2.0x down to 0.213 volume).

    Parameters
    ----------
    kind : ndarray of int8, shape (nx, ny, nz)
    loads, fixed : ndarrays, shape (nx+1, ny+1, nz+1, 3)
        The model's nodal loads [N] and supported components.
    n_target : int
        Design voxels to take (whole orbits: at most this many).
    orbits : ndarray of int64, shape (nx, ny, nz)
        :func:`orbit_labels` of the model (the corridors of a symmetric model are symmetric,
        so taking whole orbits keeps the start symmetric).

    Returns
    -------
    ndarray of bool, shape (nx, ny, nz)
        The fixed-solid voxels and the chosen design voxels.
    """
    fixed_solid = kind == FIXED_SOLID
    centres = np.indices(kind.shape).reshape(3, -1).T + 0.5  # voxel centres in units of l0
    supported = voxels_touching(np.any(fixed, axis=-1))
    labels, _ = scipy.ndimage.label(fixed_solid, structure=FACE)
    anchors = [labels == k for k in np.unique(labels[supported & fixed_solid]) if k > 0]
    if not anchors:
        groups, n = scipy.ndimage.label(supported, structure=FACE)
        anchors = [groups == k for k in range(1, n + 1)]
    load_centre = centres[loaded_voxels(loads).ravel()].mean(axis=0)
    dist = np.full(len(centres), np.inf)
    for part in anchors:
        pts = centres[part.ravel()]
        near = pts[np.argmin(np.linalg.norm(pts - load_centre, axis=1))]
        dist = np.minimum(dist, _segment_distance(centres, load_centre, near))
    names, sizes = orbits_in_order(
        dist.reshape(kind.shape), kind == DESIGN, orbits, descending=False
    )
    take, _ = _select(names, sizes, n_target)
    return fixed_solid | np.isin(orbits, take)
