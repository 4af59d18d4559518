"""The refined-FEM arbiter: refinement of supports and loads, the rate, the cantilever."""

from __future__ import annotations

import numpy as np
import pytest

from voxel import STEEL
from voxel.problems import cantilever, corner_block, pad_weights

from validation.arbiter import (
    _quarter_weights,
    arbiter,
    coarsen_energies,
    observed_rate,
    refine_loads,
    refine_model,
    refine_supports,
)
from validation.cantilever import L_LIN, B, timoshenko_tip


def test_supports_refine_as_the_builder_at_half_the_voxel():
    """The cantilever's clamped block refined twice is the builder's clamp at l0/2, node for
    node."""
    fine = refine_supports(cantilever().fixed, 2)
    assert np.array_equal(fine, cantilever(nx=40, ny=8, nz=8, l0=0.5e-3, clamp_voxels=4).fixed)


def test_a_held_node_stays_a_node_and_a_line_a_line():
    fixed = np.zeros((3, 3, 3, 3), dtype=bool)
    fixed[0, 0, 0] = True  # one node
    fixed[2, :, 0, 1] = True  # a line along y, component y only
    fine = refine_supports(fixed, 4)
    assert np.argwhere(fine[..., 0]).tolist() == [[0, 0, 0]]
    line = np.argwhere(fine[..., 1])
    # the node and the 9 fine nodes of the line
    assert len(line) == 1 + 9 and set(map(tuple, line[:, [0, 2]])) <= {
        (0, 0),
        (8, 0),
    }


@pytest.mark.parametrize("k", [2, 3, 4])
def test_a_pressure_pad_stays_the_same_pressure(k):
    """The block's 4 x 4 pad (weights 1/2, 1, ..., 1/2) refined k times is a uniform pressure over
    the
    same area: the 4k x 4k fine pad's weights, to round-off (1e-14 of the largest nodal load)."""
    m = corner_block(scale=0.2, load_width=4)
    top = refine_loads(m, k)[:, -1, :, 1]
    rows, cols = np.nonzero(top)
    pad = top[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
    expected = np.outer(pad_weights(4 * k), pad_weights(4 * k)) * m.loads[..., 1].sum()
    assert pad.shape == expected.shape
    np.testing.assert_allclose(pad, expected, rtol=0, atol=1e-14 * np.abs(expected).max())
    assert np.count_nonzero(refine_loads(m, k)) == pad.size  # nothing off the pad


def test_a_point_load_becomes_a_pressure_on_its_patch():
    """A point load at the centre of the block's top: a uniform pressure on the l0 x l0 round it
    (the consistent loads of a 2 x 2 patch of fine faces at k = 2), the total kept."""
    m = corner_block(scale=0.2, load_spread="node")
    fine = refine_loads(m, 2)[..., 1]
    top = fine[:, -1, :]
    P = m.loads[..., 1].sum()
    assert fine.sum() == pytest.approx(P, rel=1e-14)
    rows, cols = np.nonzero(top)
    np.testing.assert_allclose(
        top[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1],
        np.outer(pad_weights(2), pad_weights(2)) * P,
        rtol=1e-14,
    )


def test_quarter_weights_integrate_the_hats():
    for k in (1, 2, 3, 4, 5):
        w = _quarter_weights(k)
        assert w.sum() == pytest.approx(k / 2.0)  # the half edge's length in fine units
        # nothing past the half (odd k: its cut interval's far node)
        assert np.all(w[-(-k // 2) + 1 :] == 0.0) and np.all(w[: -(-k // 2) + 1] > 0.0)


def test_observed_rate_recovers_a_known_rate():
    h = np.array([1.0, 0.5, 1.0 / 3.0])
    for p in (1.0, 1.4, 2.0):
        assert observed_rate(h, 7.0 + 0.3 * h**p) == pytest.approx(p, rel=1e-9)
    assert np.isnan(observed_rate(h, np.array([1.0, 2.0, 1.5])))  # not monotone


def test_cantilever_arbiter_is_the_converged_fem():
    """The 20 x 4 x 4 cantilever's arbiter (k = 1, 2, 4, extrapolated) against the prototype's
    converged
    FEM of the same geometry, 0.987 of Timoshenko (the cantilever study's value, built by the
    problem
    at each h with its own tip loads): the arbiter's tip loads are the tributary pressures, which
    move the
    compliance by < 0.1 % at the tip; 0.003 is the tolerance of the study's own test."""
    m = cantilever()
    a = arbiter(m, (1, 2, 4))
    assert a.extrapolated and 1.5 < a.rate < 2.0  # hex8 with a clamped edge: 1.79 measured
    assert a.compliance_inf / timoshenko_tip(L_LIN, B, B, 1.0, STEEL.E, STEEL.nu) == pytest.approx(
        0.987, abs=0.003
    )
    # per-voxel energies: the sums over sub-elements add up to the strain energy, C / 2, at every k
    for k in a.ks:
        assert a.energy[k].sum() == pytest.approx(a.compliance[k] / 2.0, rel=1e-6)  # CG at 1e-10
    assert coarsen_energies(np.ones((4, 6, 2)), 2).tolist() == [
        [[8.0], [8.0], [8.0]],
        [[8.0], [8.0], [8.0]],
    ]


def test_refine_model_is_a_valid_model_with_the_same_symmetry():
    m = corner_block(scale=0.2, load_width=4)
    r = refine_model(m, 2)
    assert r.shape == (36, 12, 36) and r.symmetry == m.symmetry and r.l0 == m.l0 / 2
    with pytest.raises(ValueError, match="k must be an integer"):
        refine_model(m, 0)


def test_every_level_solves_the_same_loads():
    """k = 1 takes the tributary pressures too: a pad is unchanged, the cantilever's equal tip-node
    loads are not (a corner node's pressure is 4x an interior one's, spread 3/8 : 1/8 along each
    edge by the hats), the total and the mirror symmetry are kept."""
    pad = corner_block(scale=0.2, load_width=4)
    np.testing.assert_allclose(
        refine_model(pad, 1).loads, pad.loads, rtol=0, atol=1e-14 * np.abs(pad.loads).max()
    )
    c = cantilever()
    one = refine_model(c, 1).loads
    assert not np.allclose(one, c.loads) and one[..., 1].sum() == pytest.approx(
        c.loads[..., 1].sum(), rel=1e-14
    )
    tip = one[-1, :, :, 1]
    np.testing.assert_allclose(tip, tip[::-1, ::-1], rtol=1e-14)
    assert np.count_nonzero(one) == np.count_nonzero(c.loads)  # on the tip face only


def test_a_cached_arbiter_is_read_back_and_refused_for_another_model(tmp_path, monkeypatch):
    # a full-scale design's levels take many minutes: the study keeps them in its run folder
    import validation.arbiter as va

    m = cantilever()
    path = tmp_path / "arbiter.npz"
    a = va.cached_arbiter(m, (1, 2), path)
    monkeypatch.setattr(
        va, "arbiter", lambda *args, **kw: (_ for _ in ()).throw(AssertionError("solved again"))
    )
    b = va.cached_arbiter(m, (1, 2), path)  # read back: no solve
    assert b.compliance == a.compliance and np.array_equal(b.energy_inf, a.energy_inf)
    solid = m.solid.copy()
    solid[10, 0, :] = False  # a row of voxels gone (symmetric about z): another design
    other = m.with_solid(solid)
    with pytest.raises(AssertionError, match="solved again"):
        va.cached_arbiter(other, (1, 2), path)
