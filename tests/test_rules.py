"""CA-IESO update rules against brute force and invariants."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voxel import DESIGN, FIXED_SOLID
from voxel.model import AXES, mirror_field
from voxel.problems import clamped_beam, corner_block
from voxel.topology import parts

from optimize import rules


def brute_force_filter(alpha: np.ndarray, r_b: float) -> np.ndarray:
    out = np.zeros_like(alpha)
    idx = list(itertools.product(*(range(n) for n in alpha.shape)))
    for e in idx:
        num = den = 0.0
        for k in idx:
            d = np.sqrt(sum((a - b) ** 2 for a, b in zip(e, k)))
            if d < r_b:
                num += (r_b - d) * alpha[k]
                den += r_b - d
        out[e] = num / den
    return out


@pytest.mark.parametrize("r_b", [1.0, 1.5, 2.0, 3.0])
def test_filter_equals_the_double_loop(rng: np.random.Generator, r_b: float) -> None:
    alpha = rng.random((5, 4, 3)) * (rng.random((5, 4, 3)) < 0.7)
    np.testing.assert_allclose(
        rules.filter_sensitivity(alpha, r_b), brute_force_filter(alpha, r_b), rtol=1e-13
    )
    # r_b = 1: only the voxel itself
    assert np.array_equal(rules.filter_sensitivity(alpha, 1.0), alpha)


def _symmetric(
    rng: np.random.Generator, shape: tuple[int, int, int], axes: tuple[str, ...]
) -> np.ndarray:
    return rules.symmetrize(rng.random(shape), axes)


def _is_symmetric(a: np.ndarray, axes: tuple[str, ...]) -> bool:
    return all(np.array_equal(mirror_field(a, AXES.index(n), False), a) for n in axes)


@pytest.mark.parametrize(
    "make", [lambda: clamped_beam(scale=0.25), lambda: corner_block(scale=0.2)]
)
def test_every_rule_keeps_a_symmetric_design_exactly_symmetric(
    rng: np.random.Generator, make
) -> None:  # noqa: ANN001
    m = make()
    axes = m.symmetry
    orbits = rules.orbit_labels(m.shape, axes)
    alpha = _symmetric(rng, m.shape, axes)
    f = rules.filter_sensitivity(alpha, 3.0)
    # the filter commutes with mirrors only to round-off (correlate sums the images in
    # different orders); the driver's orbit average after it makes the field exact again
    for n in axes:
        np.testing.assert_allclose(mirror_field(f, AXES.index(n), False), f, rtol=1e-14)
    assert _is_symmetric(rules.symmetrize(f, axes), axes)
    assert _is_symmetric(rules.symmetrize(rng.random(m.shape), axes), axes)
    solid = m.solid
    for _ in range(4):
        solid, removed = rules.remove_lowest(alpha, solid, m.kind, 60, orbits)
        assert removed <= 60 and _is_symmetric(solid, axes)
    grown, added = rules.add_highest(alpha, solid, m.kind, 30, orbits)
    assert added <= 30 and _is_symmetric(grown, axes)
    assert _is_symmetric(rules.ca_candidates(solid, m.kind), axes)


def test_removal_count_and_exact_landing(rng: np.random.Generator) -> None:
    assert rules.removal_count(1000, 200, 0.05, "relative", 2000) == 50
    assert rules.removal_count(1000, 200, 0.05, "absolute", 2000) == 100
    assert rules.removal_count(230, 200, 0.05, "relative", 2000) == 12  # ceil(11.5)
    # only what the target allows
    assert rules.removal_count(210, 200, 0.05, "relative", 2000) == 10
    assert rules.removal_count(200, 200, 0.05, "relative", 2000) == 0
    # no symmetry: every orbit is one voxel, removal lands exactly
    m = clamped_beam(scale=0.25).replace(symmetry=())
    orbits = rules.orbit_labels(m.shape, ())
    alpha = rng.random(m.shape)
    solid, removed = rules.remove_lowest(alpha, m.solid, m.kind, 37, orbits)
    assert removed == 37 and m.solid_count - solid.sum() == 37
    # exactly the 37 lowest design values went
    design = (m.kind == DESIGN).ravel()
    lowest = np.argsort(np.where(design, alpha.ravel(), np.inf), kind="stable")[:37]
    assert (
        not solid.ravel()[lowest].any()
        and solid.ravel()[~np.isin(np.arange(m.n_voxels), lowest)].all()
    )
    # x-mirror orbits of 2: an odd request lands one short (never below the target)
    sym = clamped_beam(scale=0.25)
    orbits2 = rules.orbit_labels(sym.shape, sym.symmetry)
    _, removed2 = rules.remove_lowest(
        rules.symmetrize(alpha, ("x",)), sym.solid, sym.kind, 37, orbits2
    )
    assert removed2 == 36
    assert rules.smallest_removable_orbit(sym.solid, sym.kind, orbits2) == 2


def test_ties_are_broken_by_voxel_index() -> None:
    m = clamped_beam(scale=0.25).replace(symmetry=())
    orbits = rules.orbit_labels(m.shape, ())
    solid, _ = rules.remove_lowest(np.zeros(m.shape), m.solid, m.kind, 5, orbits)
    gone = np.flatnonzero(~solid.ravel())
    first_design = np.flatnonzero((m.kind == DESIGN).ravel())[:5]
    np.testing.assert_array_equal(gone, first_design)


def test_ca_candidates_are_voids_next_to_the_structure() -> None:
    m = clamped_beam(scale=0.25)
    solid = m.solid.copy()
    solid[10:14, 4:9, :] = False
    solid[m.shape[0] - 14 : m.shape[0] - 10, 4:9, :] = False
    cand = rules.ca_candidates(solid, m.kind)
    # brute force: void design voxels with a solid face neighbour
    p = np.pad(solid, 1)
    nb = np.zeros_like(solid)
    for ax in range(3):
        for sh in (1, -1):
            nb |= np.roll(p, sh, axis=ax)[1:-1, 1:-1, 1:-1]
    np.testing.assert_array_equal(cand, nb & ~solid & (m.kind == DESIGN))
    assert cand.sum() == 2 * (2 * (4 + 5) - 4) * 2  # the rim of each 4 x 5 hole, both layers


def test_connectivity_finds_the_unheld_parts() -> None:
    m = clamped_beam(scale=0.25)
    solid = m.solid.copy()
    solid[6:8, :, :] = False
    solid[m.shape[0] - 8 : m.shape[0] - 6, :, :] = (
        False  # two cuts: the middle, with the load pad, floats
    )
    found = parts(m, solid)
    held = found.held_voxels()
    assert found.n_parts == 3 and held[:6].all() and held[-6:].all() and not held[8:-8].any()
    assert not rules.loads_held(held, m.kind, rules.loaded_voxels(m.loads))
    # z is fixed on every node of the plane beam, yet the floating middle is not held (x, y, rot z
    # free)
    assert found.free_modes[found.labels[20, 5, 0]] == 3


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_removal_and_addition_never_touch_fixed_voxels(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m = corner_block(scale=0.15)
    orbits = rules.orbit_labels(m.shape, m.symmetry)
    alpha = rules.symmetrize(rng.random(m.shape), m.symmetry)
    solid, _ = rules.remove_lowest(alpha, m.solid, m.kind, int(rng.integers(1, 200)), orbits)
    assert solid[m.kind == FIXED_SOLID].all()
    grown, _ = rules.add_highest(alpha, solid, m.kind, int(rng.integers(1, 100)), orbits)
    assert (grown >= solid).all() and (grown[m.kind != DESIGN] == solid[m.kind != DESIGN]).all()


def test_the_corridor_start_joins_the_load_to_the_supports() -> None:
    """The second start (:func:`optimize.rules.corridor_start`): on the clamped beam the voxels
    nearest the segments from the top pad to the clamps are the top rows (a girder); on the
    corner block, bands in the top layers from the pad to the four columns; each symmetric, at
    most the target, and holding the load."""
    beam = clamped_beam(scale=0.25, load_edge="top")
    n = int(np.ceil(0.2 * beam.design_count))
    s = rules.corridor_start(
        beam.kind, beam.loads, beam.fixed, n, rules.orbit_labels(beam.shape, beam.symmetry)
    )
    design = s & (beam.kind == DESIGN)
    assert n - 4 < design.sum() <= n  # whole orbits of 4 (x and z mirrors)
    # the top three rows of the design domain are full, nothing below the fourth row
    assert design[:, -3:, :][beam.kind[:, -3:, :] == DESIGN].all() and not design[:, :-4, :].any()
    assert rules.loads_held(
        parts(beam, s).held_voxels(), beam.kind, rules.loaded_voxels(beam.loads)
    )
    block = corner_block(scale=0.25)
    n = int(np.ceil(0.05 * block.design_count))
    s = rules.corridor_start(
        block.kind, block.loads, block.fixed, n, rules.orbit_labels(block.shape, block.symmetry)
    )
    assert n - 4 < (s & (block.kind == DESIGN)).sum() <= n
    for axis in (0, 2):  # the block's mirror planes
        assert np.array_equal(s, mirror_field(s, axis, vector=False))
    assert rules.loads_held(
        parts(block, s).held_voxels(), block.kind, rules.loaded_voxels(block.loads)
    )
    # bands, not a blob: the voxels sit near the top (the pad and the column tops are at the top)
    ys = np.nonzero(s & (block.kind == DESIGN))[1]
    assert ys.min() >= block.shape[1] - 4
