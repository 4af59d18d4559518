"""The HMPS removal energies (hmps.removal) against the energy of the design without the voxel."""

from __future__ import annotations

import numpy as np
import pytest

from hmps import HMPSBackend
from hmps.removal import removal_energies

from .conftest import model_from_solid

L0 = 1e-3


@pytest.mark.parametrize(("E_art_ratio", "volume"), [(0.1, "nodal"), (0.0, "uniform")])
def test_removal_energy_is_the_energy_the_design_loses(
    rng: np.random.Generator, E_art_ratio: float, volume: str
) -> None:
    """Each voxel's value equals ``(U + U_art)(u; S) - (U + U_art)(u; S - e)``, both energies by
    the backend itself (its lattice rebuilt without the voxel: bonds, A_i, volumes, vanished
    particles).  An irregular 6 x 4 x 3 design with holes and one-voxel members, a random
    displacement (strains ~1e-3, so the finite-deformation terms count)."""
    solid = rng.random((6, 4, 3)) < 0.65
    solid[:, 0, 0] = True
    m = model_from_solid(solid, L0)
    b = HMPSBackend(E_art_ratio=E_art_ratio, volume=volume)
    u = rng.normal(size=m.node_shape + (3,)) * 2e-3 * L0 * m.active_nodes[..., None]
    lat = b.lattice(m)
    got = removal_energies(lat, u, volume=volume, c_art=b.c_art(lat))

    def energy(s: np.ndarray) -> float:
        e = b.energies(model_from_solid(s, L0), u)
        return e["U"] + e["U_art"]

    whole = energy(solid)
    scale = max(abs(whole), 1e-300)
    for e in map(tuple, np.argwhere(solid)):
        without = solid.copy()
        without[e] = False
        want = whole - energy(without) if without.any() else whole
        # the two sides differ in summation order only: round-off ~1e-16 of the whole energy
        # per particle summed, so 1e-12 of it is far above round-off and far below any missed
        # bond (a bond's share is ~1e-2 of a particle's energy, ~1e-4 of the whole here)
        assert abs(got[e] - want) <= 1e-12 * scale, (e, got[e], want)
    assert np.all(got[~solid] == 0.0)


def test_removal_energy_predicts_the_compliance_change() -> None:
    """Against re-solving without each voxel (the truth the sensitivity stands for): on a 6 x 3 x 3
    cantilever at a small load (the linear regime), ``2 x`` the removal energy is the first-order
    compliance change, so it ranks the voxels by their true change closer than the shares do."""
    import dataclasses

    from scipy.stats import spearmanr

    from voxel.problems import cantilever

    m = dataclasses.replace(cantilever(6, 3, 3), symmetry=())
    truth = HMPSBackend(tol=1e-8)  # the compliance changes are ~1e-2 of C: solved far below them
    removal = HMPSBackend(sensitivity="removal")
    r = truth.solve(m, load_factor=1e-3)
    assert truth.design_energies(m, r) is r.element_energy  # the default ranks by the shares
    e = removal.design_energies(m, r)
    live = m.solid & (m.kind == 0)
    np.testing.assert_array_equal(e[~live], 0.0)
    cells = [tuple(c) for c in np.argwhere(live)]
    true = []
    for c in cells:
        s = m.solid.copy()
        s[c] = False
        true.append(
            truth.solve(m.with_solid(s), load_factor=1e-3, initial=r).compliance - r.compliance
        )
    rho_removal = spearmanr([e[c] for c in cells], true).statistic
    rho_shares = spearmanr([r.element_energy[c] for c in cells], true).statistic
    # measured 2026-12-17: removal 0.95, shares 0.82 (every voxel of a 3 x 3 bar is at a surface,
    # where the bonds a voxel takes with it decide); the second-order terms of a one-voxel
    # removal (a ninth of a cross-section) are what keeps the removal's below 1
    assert rho_removal > 0.9
    assert rho_removal > rho_shares + 0.05
    with pytest.raises(ValueError, match="sensitivity"):
        HMPSBackend(sensitivity="bogus")
