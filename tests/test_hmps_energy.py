"""The HMPS passes against the one definition of the energy (hmps.energy).

The force (pass 1 + pass 2) and the Hessian product (the linearised pass 1 + pass 2) are that
energy's derivatives written by hand; here they are checked against central differences of
``U + U_art`` evaluated from scratch by :func:`hmps.removal.particle_energies` (each particle's
bonds, ``A_i`` and ``H_i`` found anew, no fast-math), on a small 3D design with a hole and a
random displacement.  ``tests/test_hmps.py`` checks single force components against the
backend's own energy report and the tangent against differences of the force.
"""

from __future__ import annotations

import numpy as np
import pytest

from voxel import VoxelModel

from numerics.stiffness import dofs_of

from hmps import HMPSBackend
from hmps.removal import particle_energies

from .conftest import model_from_solid

L0 = 1e-3


def holed_model(rng: np.random.Generator) -> VoxelModel:
    """A 5 x 4 x 4 block with a 1 x 2 x 2 cavity and random voxels removed (one-sided fits)."""
    solid = rng.random((5, 4, 4)) < 0.85
    solid[2, 1:3, 1:3] = False  # the cavity
    solid[:, 0, 0] = True  # one piece along an edge
    return model_from_solid(solid, L0)


def energy(b: HMPSBackend, m: VoxelModel, u: np.ndarray) -> float:
    """``U + U_art`` [J] through :mod:`hmps.energy`, assembled independently of the passes."""
    lat = b.lattice(m)
    return float(particle_energies(lat, u, b.params.volume, b.c_art(lat)).sum())


@pytest.mark.parametrize("E_art_ratio", [0.0, 0.1])
def test_the_backends_energy_is_the_one_energy(
    rng: np.random.Generator, E_art_ratio: float
) -> None:
    m = holed_model(rng)
    b = HMPSBackend(E_art_ratio=E_art_ratio)
    u = rng.normal(size=m.node_shape + (3,)) * 2e-2 * L0 * m.active_nodes[..., None]
    e = b.energies(m, u)
    # the same functions, summed in another order (and with fast-math in the pass): round-off
    assert e["U"] + e["U_art"] == pytest.approx(energy(b, m, u), rel=1e-12)
    assert (e["U_art"] > 0.05 * e["U"]) == (E_art_ratio > 0)  # the U_art term counts here


@pytest.mark.parametrize("E_art_ratio", [0.0, 0.1])
def test_the_force_is_minus_the_gradient_of_the_energy(
    rng: np.random.Generator, E_art_ratio: float
) -> None:
    m = holed_model(rng)
    b = HMPSBackend(E_art_ratio=E_art_ratio)
    # strains ~2e-2
    u = rng.normal(size=m.node_shape + (3,)) * 2e-2 * L0 * m.active_nodes[..., None]
    f = b.internal_force(m, u)
    # Along a direction v (|v| ~ l0 per component) the energy is a quartic in h: the central
    # difference's truncation is exactly h^2/6 E'''[v,v,v], measured 3e-8 of f.v at h = 1e-5 and
    # 3e-10 at h = 1e-6 (it falls as h^2); its round-off ~ eps U / (h f.v) grows as 1/h, ~1e-9
    # at h = 1e-7.  1e-7 at h = 1e-6 is 100x above both and far below the artificial force's
    # share of f.v (3x f.v here at E_art_ratio = 0.1: dropping it fails, checked by hand).
    h = 1e-6
    for _ in range(3):
        v = rng.normal(size=u.shape) * L0 * m.active_nodes[..., None]
        fd = (energy(b, m, u + h * v) - energy(b, m, u - h * v)) / (2 * h)
        assert -float((f * v).sum()) == pytest.approx(fd, rel=1e-7)


@pytest.mark.parametrize("E_art_ratio", [0.0, 0.1])
def test_the_tangent_is_the_hessian_of_the_energy(
    rng: np.random.Generator, E_art_ratio: float
) -> None:
    m = holed_model(rng)
    b = HMPSBackend(E_art_ratio=E_art_ratio)
    dofs = dofs_of(m)
    # strains ~5e-2 (the geometric and the material nonlinearity both count), supports at rest
    u = rng.normal(size=m.node_shape + (3,)) * 5e-2 * L0 * m.active_nodes[..., None]
    u *= ~m.effective_fixed
    entries = dofs.from_grid(np.arange(m.n_nodes * 3).reshape(m.node_shape + (3,)))
    Kt = b.tangent_operator(m, u, entries)
    # The mixed central difference of the quartic energy along (v, w) is w.K v plus exactly
    # h^2/6 (E''''[v,v,v,w] + E''''[v,w,w,w]): measured 5e-7 of |w||K v| at h = 1e-3 and 5e-9
    # at h = 1e-4; its round-off ~ eps U / (h^2 |w||K v|) grows as 1/h^2, ~1e-10 at h = 1e-5.
    # 1e-6 at h = 1e-4 is 200x above both and far below the artificial term's share (1e-2 of
    # |w||K v| at E_art_ratio = 0.1: dropping it from the tangent fails, checked by hand).
    h = 1e-4
    for _ in range(2):
        v, w = rng.normal(size=(2, dofs.n_free)) * L0
        Kv = Kt(v)
        vg, wg = dofs.to_grid(m, v), dofs.to_grid(m, w)
        signs = ((1, 1), (1, -1), (-1, 1), (-1, -1))
        e = [energy(b, m, u + h * (sv * vg + sw * wg)) for sv, sw in signs]
        fd = (e[0] - e[1] - e[2] + e[3]) / (4 * h * h)
        assert abs(float(w @ Kv) - fd) <= 1e-6 * np.linalg.norm(w) * np.linalg.norm(Kv)
