"""Conventions of the voxel model: coordinates, index maps, derived fields, validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxel import CORNERS, DESIGN, FIXED_VOID, STEEL, Material, VoxelModel
from voxel.model import mirror_field
from voxel.problems import cantilever, clamped_beam

from .conftest import model_from_solid


def test_node_coordinates_are_l0_times_grid_index() -> None:
    m = model_from_solid(np.ones((3, 4, 5), bool), l0=2.5e-3)
    X = m.node_coordinates()
    assert X.shape == (4, 5, 6, 3)
    for a, b, c in [(0, 0, 0), (3, 4, 5), (1, 2, 3), (2, 0, 5)]:
        np.testing.assert_array_equal(X[a, b, c], 2.5e-3 * np.array([a, b, c], float))
    np.testing.assert_allclose(m.voxel_centres()[1, 2, 3], 2.5e-3 * np.array([1.5, 2.5, 3.5]))


def test_corners_follow_vtk_hexahedron_order() -> None:
    # VTK_HEXAHEDRON: bottom quad (z = 0) counter-clockwise seen from +z, then the top quad
    # above it in the same order; so (p1 - p0) x (p3 - p0) points along +z.
    p = CORNERS.astype(float)
    assert np.cross(p[1] - p[0], p[3] - p[0])[2] > 0
    np.testing.assert_array_equal(p[4:] - p[:4], np.tile([0.0, 0.0, 1.0], (4, 1)))
    assert len({tuple(c) for c in CORNERS}) == 8


def test_voxel_nodes_are_the_corners_of_each_voxel() -> None:
    m = model_from_solid(np.ones((3, 2, 4), bool))
    X = m.node_coordinates().reshape(-1, 3)
    centres = m.voxel_centres().reshape(-1, 3)
    vn = m.voxel_nodes()
    assert vn.shape == (24, 8)
    offset = (X[vn] - centres[:, None, :]) / m.l0  # (V, 8, 3)
    expected = CORNERS - 0.5
    np.testing.assert_allclose(offset, np.broadcast_to(expected, offset.shape), atol=1e-12)


def test_node_voxels_inverts_voxel_nodes() -> None:
    m = model_from_solid(np.ones((3, 2, 4), bool))
    vn, nv = m.voxel_nodes(), m.node_voxels()
    for v in range(m.n_voxels):
        for k in range(8):
            assert nv[vn[v, k], k] == v
    # every (voxel, corner) pair appears once; the rest are -1 (outside the box)
    assert np.count_nonzero(nv >= 0) == 8 * m.n_voxels
    # an interior node has all 8 voxels, a box corner node exactly one
    assert np.all(nv[m.node_index(1, 1, 1)] >= 0)
    assert np.count_nonzero(nv[m.node_index(0, 0, 0)] >= 0) == 1


def test_solid_per_node_and_active_nodes_match_brute_force(rng: np.random.Generator) -> None:
    solid = rng.random((5, 4, 3)) < 0.4
    solid[0, 0, 0] = True
    m = model_from_solid(solid)
    count = np.zeros(m.node_shape, int)
    for a, b, c in np.argwhere(solid):
        count[a : a + 2, b : b + 2, c : c + 2] += 1
    np.testing.assert_array_equal(m.solid_per_node, count)
    np.testing.assert_array_equal(m.active_nodes, count > 0)
    assert m.n_active_nodes == np.count_nonzero(count)
    assert m.solid_count == solid.sum()


def test_counts_and_resultant_helpers() -> None:
    m = cantilever(6, 2, 2, P=3.0)
    assert m.design_count == np.count_nonzero(m.kind == DESIGN)
    assert m.design_solid_count == m.design_count  # all solid at the start
    np.testing.assert_allclose(m.load_resultant, [0.0, -3.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(
        m.external_force(2.0).reshape(-1, 3).sum(0), [0.0, -6.0, 0.0], atol=1e-15
    )


def test_material_lame_constants_closed_form() -> None:
    # steel: mu = 210/2.6 GPa, lam = 210*0.3/(1.3*0.4) GPa
    assert STEEL.mu == pytest.approx(80.769230769e9, rel=1e-10)
    assert STEEL.lam == pytest.approx(121.153846154e9, rel=1e-10)
    assert STEEL.wave_speed == pytest.approx(
        np.sqrt((STEEL.lam + 2 * STEEL.mu) / 7850.0), rel=1e-14
    )


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"E": 0.0}, "material.E"),
        ({"E": -1.0}, "material.E"),
        ({"nu": 0.5}, "material.nu"),
        ({"nu": -1.0}, "material.nu"),
        ({"rho": 0.0}, "material.rho"),
        ({"E": float("nan")}, "material.E"),
    ],
)
def test_material_rejects_bad_constants(kwargs: dict, field: str) -> None:
    base = {"E": 1e9, "nu": 0.3, "rho": 1000.0} | kwargs
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        Material(**base)


def _base() -> VoxelModel:
    return cantilever(4, 2, 2)


def _mutate(**changes):
    def make() -> VoxelModel:
        return dataclasses.replace(_base(), **changes)

    return make


def _loads_on_void() -> VoxelModel:
    solid = np.zeros((4, 4, 4), bool)
    solid[0, :, :] = True
    m = model_from_solid(solid)
    loads = m.loads.copy()
    loads[4, 4, 4, 1] = -1.0  # node (4, 4, 4) touches only voxel (3, 3, 3), which is void
    return m.replace(loads=loads)


@pytest.mark.parametrize(
    "make, field",
    [
        (_mutate(solid=np.ones((6, 2), bool)), "solid"),
        (_mutate(solid=np.ones((6, 2, 2), np.int8)), "solid"),
        (_mutate(kind=np.zeros((6, 2, 2), np.int64)), "kind"),
        (_mutate(kind=np.full((6, 2, 2), 7, np.int8)), "kind"),
        (_mutate(fixed=np.zeros((7, 3, 3, 2), bool)), "fixed"),
        (_mutate(loads=np.zeros((7, 3, 3, 3), np.float32)), "loads"),
        (_mutate(l0=0.0), "l0"),
        (_mutate(l0=-1e-3), "l0"),
        (_mutate(fixed=np.zeros((7, 3, 3, 3), bool)), "fixed"),
        (_mutate(loads=np.zeros((7, 3, 3, 3))), "loads"),
        (_loads_on_void, "loads"),
        (_mutate(solid=np.zeros((6, 2, 2), bool)), "solid"),
        (_mutate(symmetry=("x",)), "kind"),  # clamp block at x = 0 only
        (_mutate(symmetry=("q",)), "symmetry"),
    ],
)
def test_model_validation_names_the_field(make, field: str) -> None:
    with pytest.raises(ValueError, match=rf"^{field}\b"):
        make()


def test_fixed_solid_voxel_marked_void_is_rejected() -> None:
    m = _base()
    solid = m.solid.copy()
    solid[0, 0, :] = False  # part of the fixed-solid clamp block
    with pytest.raises(ValueError, match=r"^solid is False at fixed-solid voxel \(0, 0, 0\)"):
        m.with_solid(solid)


def test_fixed_void_voxel_marked_solid_is_rejected() -> None:
    m = _base()
    kind = m.kind.copy()
    kind[3, 0, :] = FIXED_VOID
    with pytest.raises(ValueError, match=r"^solid is True at fixed-void voxel"):
        m.replace(kind=kind)


def test_asymmetric_design_is_rejected_when_symmetry_is_declared() -> None:
    m = clamped_beam(scale=0.25)
    solid = m.solid.copy()
    solid[10, 5, :] = False  # left of mid-span only
    with pytest.raises(ValueError, match=r"^solid is not symmetric about the x mid-plane"):
        m.with_solid(solid)
    solid[m.shape[0] - 1 - 10, 5, :] = False  # its mirror image
    assert m.with_solid(solid).solid_count == m.solid_count - 4


def test_supports_on_void_nodes_are_ignored() -> None:
    m = clamped_beam(scale=0.25)
    solid = m.solid.copy()
    solid[10:12, 3:5, :] = False
    solid[m.shape[0] - 12 : m.shape[0] - 10, 3:5, :] = False
    m2 = m.with_solid(solid)  # z stays fixed on the nodes of the hole: allowed
    assert m2.fixed[11, 4, 1, 2] and not m2.active_nodes[11, 4, 1]
    assert not m2.effective_fixed[11, 4, 1, 2]
    assert m2.clamped_counts()[2] == m2.n_active_nodes


def test_with_solid_copies_and_arrays_are_read_only() -> None:
    m = _base()
    solid = m.solid.copy()
    solid[4, 1, :] = False
    m2 = m.with_solid(solid)
    solid[2, 0, 0] = False  # the caller's array is not the model's
    assert m2.solid[2, 0, 0] and m.solid[4, 1, 0]
    assert m2.solid_count == m.solid_count - 2
    with pytest.raises(ValueError):
        m2.solid[0, 0, 0] = False  # read-only
    with pytest.raises(ValueError):
        m2.active_nodes[0, 0, 0] = False


def test_mirror_field_flips_the_normal_component_of_vectors() -> None:
    v = np.zeros((3, 1, 1, 3))
    v[0, 0, 0] = [1.0, 2.0, 3.0]
    m = mirror_field(v, 0, vector=True)
    np.testing.assert_array_equal(m[2, 0, 0], [-1.0, 2.0, 3.0])
    np.testing.assert_array_equal(mirror_field(v, 0, vector=False)[2, 0, 0], [1.0, 2.0, 3.0])
