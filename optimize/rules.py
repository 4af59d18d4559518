"""The CA-IESO update rules as pure functions over voxel arrays (docs/formulation.md §4).

Each rule takes and returns plain arrays (the stability rule: its memory, a
:class:`StabilityMemory`, in and out); the step (:func:`optimize.search.step`) strings them
together.  Ties are broken deterministically: a stable sort by value, then by voxel index.
Every rule acts on whole *mirror orbits* when the model is symmetric, so a symmetric design
stays exactly symmetric.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Protocol, TypeVar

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


# -- the stability rule (docs/optimize.md, "Finite deformation") ----------------------------------
#: A stable design whose lowest tangent eigenvalue at the design load is below this fraction of
#: the zero-load one is near-critical: its lowest mode is a buckling mode, and the stability
#: rule keeps its weight (measured on the quarter beam at 1329x: the stable designs that one
#: removal made unstable had 5.6e-5 to 0.011 against the zero-load 0.089).
NEAR_CRITICAL = 0.5
#: ... and such a design's buckling-mode weight decays by this factor per stable analysis
#: (0.5 when it is far from critical), so compliance regains the lead slowly.
NEAR_CRITICAL_DECAY = 0.9
#: Removal trials from one stable design that may fail (each one's voxels become tabu) before
#: the rule moves material instead: CA adds to the stable design and removal starts afresh.
MAX_FAILED_REMOVALS = 3


def union(*masks: np.ndarray | None) -> np.ndarray | None:
    """The union of the masks that are not None (None if all are)."""
    present = [x for x in masks if x is not None]
    return np.logical_or.reduce(present) if present else None


def scaled_energy(energy: np.ndarray, n_solid: int) -> np.ndarray:
    """Element energies [J] scaled to mean 1 over the ``n_solid`` solid voxels, (nx, ny, nz)."""
    # 1e-300: an all-zero field stays 0 instead of dividing by zero
    return energy * (n_solid / max(float(energy.sum()), 1e-300))


def eta_next(
    eta: float, stable: bool, lowest: float | None, mu_floor: float | None, weight: float
) -> float:
    """The buckling mode's weight after one judged design.

    Parameters
    ----------
    eta : float
        The weight before (dimensionless).
    stable : bool
        Whether the design carries the design load.
    lowest : float or None
        Its lowest eigenvalue of ``(K_t, K_0)`` at the design load (None: not computed).
    mu_floor : float or None
        The lowest one at zero load (read only when ``stable`` and ``lowest`` is given).
    weight : float
        ``[optimizer] stability_weight``: what each unstable design adds.

    Returns
    -------
    float
        Grown by ``weight`` when unstable; else halved when far from critical (the lowest mode
        is no buckling mode: compliance leads again), decayed by :data:`NEAR_CRITICAL_DECAY`
        when near-critical.
    """
    if not stable:
        return eta + weight
    if lowest is None or lowest >= NEAR_CRITICAL * mu_floor:
        return eta * 0.5  # far from critical (see the docstring)
    return eta * NEAR_CRITICAL_DECAY


def with_mode(energy: np.ndarray, eta: float, phi: np.ndarray | None, n_solid: int) -> np.ndarray:
    """``energy + eta phi n_solid``: the scaled energies plus the buckling mode's strain energy
    ``phi`` (scaled to sum 1, (nx, ny, nz)) at weight ``eta``; ``energy`` when there is none."""
    if phi is None or eta == 0.0:
        return energy
    return energy + eta * phi * n_solid


class StabilityMemory(Protocol):
    """What the stability rule remembers between designs (:class:`optimize.search.SearchState`
    has it; the rule returns a copy made with :func:`dataclasses.replace`)."""

    stable_solid: np.ndarray | None  # the last stable design analysed ...
    stable_alpha: np.ndarray | None  # ... and its sensitivity
    tabu: np.ndarray | None  # voxels whose removal made a stable design unstable
    tried_adds: np.ndarray | None  # voxels the exchanges from the last stable design added
    protected: np.ndarray | None  # voxels the last CA step added (kept through one removal)
    failed_removals: int  # consecutive removal trials from the last stable design that failed
    trial: bool  # the current design is a trial change of the last stable design
    min_stable: int | None  # fewest solid voxels of a stable design so far


M = TypeVar("M", bound=StabilityMemory)
#: ``remove(base, alpha, keep, halvings) -> (solid, note)``: IESO removal from ``base`` sparing
#: ``keep``, ``2^-halvings`` of the usual count, and the clean-up (:func:`optimize.search.remove`).
Remove = Callable[[np.ndarray, np.ndarray, "np.ndarray | None", int], tuple[np.ndarray, str]]
#: ``clean(solid, alpha, removed, base) -> (solid, note)``: unheld parts removed, removals that
#: would cut a load off refused (:func:`optimize.search.clean`).
Clean = Callable[[np.ndarray, np.ndarray, int, np.ndarray], tuple[np.ndarray, str]]


@dataclasses.dataclass(frozen=True)
class Moves:
    """The design moves the stability rule makes: the grid's ``kind`` and ``orbits``, the CA
    count ``n_add``, and the removal and clean-up with the model's connectivity."""

    kind: np.ndarray
    orbits: np.ndarray
    n_add: int
    remove: Remove
    clean: Clean


def stability_update(
    mem: M,
    solid: np.ndarray,
    alpha: np.ndarray,
    at_target: bool,
    stable: bool,
    moves: Moves,
    load_factor: float,
) -> tuple[M, np.ndarray, str, str]:
    """The stability rule's update (docs/optimize.md, "Finite deformation").

    * stable: this is now *the* stable design ``S`` (its sensitivity kept); at the target
      CA adds, above it IESO removes (sparing the voxels the last CA step added); either
      change is a *trial* of ``S``;
    * unstable, a trial of ``S``: the change broke it: back to ``S``, the voxels the trial
      removed become tabu (until a stable design at the target, or one smaller than any
      before), and the next-lowest ones are removed instead, half as many each retry; after
      :data:`MAX_FAILED_REMOVALS` failed trials in a row, an exchange (CA adds to ``S``, as
      many of the lowest are removed) moves material;
    * unstable before any stable design (the start design, or one CA growth has not yet
      made stable): CA adds, nothing is removed: the design grows until it is stable.

    After the first stable design the volume never rises above it: every trial is
    checked, and only a stable one is built on.

    Parameters
    ----------
    mem : StabilityMemory
        The rule's memory before.
    solid : ndarray of bool, shape (nx, ny, nz)
        The design just judged.
    alpha : ndarray, shape (nx, ny, nz)
        Its sensitivity.
    at_target, stable : bool
        Whether it is at the target volume, and carries the design load.
    moves : Moves
        The grid and the design moves.
    load_factor : float
        The design load factor (for the message of a design that cannot grow).

    Returns
    -------
    memory : StabilityMemory
        The memory after (a copy).
    solid : ndarray of bool
        The next design.
    note : str
        What the update did (the history's note).
    exhausted : str
        Why the rule has no change left to try ("" while it has: a non-empty one ends the run).
    """
    if stable:
        return _from_stable(mem, solid, alpha, at_target, moves)
    base = mem.stable_solid
    if mem.trial and base is not None:
        return _after_failed_trial(mem, solid, moves)
    grown, added = add_highest(alpha, solid, moves.kind, moves.n_add, moves.orbits)
    exhausted = ""
    if added == 0:
        exhausted = (
            f"the design fails before the design load {load_factor:g}x and no void design "
            "voxel next to it is left to add"
        )
    mem = dataclasses.replace(mem, protected=grown & ~solid, trial=False)
    note = f"CA added {added} (the design fails: it grows until it is stable)"
    return mem, grown, note, exhausted


def _from_stable(
    mem: M, solid: np.ndarray, alpha: np.ndarray, at_target: bool, moves: Moves
) -> tuple[M, np.ndarray, str, str]:
    """:func:`stability_update` of a stable design: remember it, then a trial change of it."""
    # the tabu and tried exchanges are forgotten when the rule has made progress: at the
    # target, any new stable design; above it, only a stable design smaller than every
    # one before (measured, full beam with a pad at 1.6x: forgetting them at every new
    # stable design above the target cycled with period ~10 at 0.2016-0.2036 volume for
    # 50 steps, the same 44-voxel removal failing at 1.010x each time)
    n_solid = int(np.count_nonzero(solid))
    changed = mem.stable_solid is None or not np.array_equal(mem.stable_solid, solid)
    forget = changed and (at_target or mem.min_stable is None or n_solid < mem.min_stable)
    tabu, tried = (None, None) if forget else (mem.tabu, mem.tried_adds)
    least = n_solid if mem.min_stable is None else min(mem.min_stable, n_solid)
    mem = dataclasses.replace(
        mem,
        tabu=tabu,
        tried_adds=tried,
        min_stable=least,
        stable_solid=solid.copy(),
        stable_alpha=alpha,
        failed_removals=0,
        trial=True,
    )
    if at_target:
        grown, added = add_highest(alpha, solid, moves.kind, moves.n_add, moves.orbits)
        return dataclasses.replace(mem, protected=grown & ~solid), grown, f"CA added {added}", ""
    out, note = moves.remove(solid, alpha, union(mem.tabu, mem.protected), 0)
    mem = dataclasses.replace(mem, protected=None)
    if np.array_equal(out, solid):  # every removal is tabu or just added
        return exchange(mem, solid, moves)
    return mem, out, note, ""


def _after_failed_trial(mem: M, solid: np.ndarray, moves: Moves) -> tuple[M, np.ndarray, str, str]:
    """:func:`stability_update` of a failed trial: back to the stable design, the trial's
    removals tabu, and a smaller removal (or, after too many, an exchange)."""
    base = mem.stable_solid
    culprit = base & ~solid
    tabu = mem.tabu
    if culprit.any():
        tabu = culprit if tabu is None else tabu | culprit
    mem = dataclasses.replace(mem, tabu=tabu, failed_removals=mem.failed_removals + 1)
    if mem.failed_removals < MAX_FAILED_REMOVALS:
        out, note = moves.remove(
            base, mem.stable_alpha, union(mem.tabu, mem.protected), mem.failed_removals
        )
        if np.any(base & ~out):
            tabu_note = f"{int(culprit.sum())} voxels tabu"
            return mem, out, f"back to the last stable design, {tabu_note}; {note}", ""
    return exchange(mem, base, moves)


def exchange(mem: M, base: np.ndarray, moves: Moves) -> tuple[M, np.ndarray, str, str]:
    """Removals from the stable design ``base`` keep failing (or none is left): move
    material instead, CA adding voxels not tried before and removing as many.

    Returns what :func:`stability_update` does; ``exhausted`` is non-empty when no untried
    exchange is left (then the design is ``base`` again)."""
    tried = mem.tried_adds if mem.tried_adds is not None else np.zeros_like(base)
    alpha = mem.stable_alpha
    grown, added = add_highest(alpha, base, moves.kind, moves.n_add, moves.orbits, exclude=tried)
    new = grown & ~base
    mem = dataclasses.replace(mem, failed_removals=0, tried_adds=tried | new)
    keep = union(new, mem.tabu)
    solid, removed = remove_lowest(alpha, grown, moves.kind, added, moves.orbits, keep=keep)
    solid, note = moves.clean(solid, alpha, removed, grown)
    if added == 0 or removed < added or np.array_equal(solid, base):
        why = (
            "every change of the last stable design that the rule tries fails (no untried "
            "exchange is left)"
        )
        return mem, base.copy(), "back to the last stable design: no untried change is left", why
    note = (
        "back to the last stable design, whose removals keep failing: exchange, "
        f"CA added {added}, {note}"
    )
    return mem, solid, note, ""
