"""Files: VTU round trip, PVD series, STL watertightness / orientation / volume, npz designs."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

import meshio
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from voxel import Response, io
from voxel.problems import cantilever, clamped_beam, corner_block

from .conftest import model_from_solid


def _fake_response(m, rng: np.random.Generator) -> Response:
    u = rng.normal(size=m.node_shape + (3,)) * 1e-6 * m.active_nodes[..., None]
    e = rng.random(m.shape) * m.solid
    return Response(
        u=u, element_energy=e, compliance=1.5, strain_energy=0.75, load_factor=1.0, converged=True
    )


@pytest.mark.parametrize("solid_only", [False, True])
def test_vtu_round_trip(tmp_path: Path, rng: np.random.Generator, solid_only: bool) -> None:
    m = cantilever(5, 2, 3).replace(symmetry=())
    solid = m.solid.copy()
    solid[3:5, 1, :] = False
    m = m.with_solid(solid)
    r = _fake_response(m, rng)
    path = io.write_vtu(tmp_path / "m.vtu", m, r, solid_only=solid_only)
    back = meshio.read(path)
    hexes = back.cells_dict["hexahedron"]
    if solid_only:
        keep_nodes = np.flatnonzero(m.active_nodes.ravel())
        keep_cells = np.flatnonzero(m.solid.ravel())
    else:
        keep_nodes = np.arange(m.n_nodes)
        keep_cells = np.arange(m.n_voxels)
    np.testing.assert_array_equal(back.points, m.node_coordinates().reshape(-1, 3)[keep_nodes])
    assert hexes.shape == (len(keep_cells), 8)
    np.testing.assert_array_equal(keep_nodes[hexes], m.voxel_nodes()[keep_cells])
    np.testing.assert_array_equal(back.point_data["displacement"], r.u.reshape(-1, 3)[keep_nodes])
    np.testing.assert_array_equal(back.point_data["load"], m.loads.reshape(-1, 3)[keep_nodes])
    np.testing.assert_array_equal(
        back.point_data["fixed"], m.effective_fixed.reshape(-1, 3)[keep_nodes]
    )
    np.testing.assert_array_equal(back.cell_data["solid"][0], m.solid.ravel()[keep_cells])
    np.testing.assert_array_equal(back.cell_data["kind"][0], m.kind.ravel()[keep_cells])
    np.testing.assert_array_equal(
        back.cell_data["element_energy"][0], r.element_energy.ravel()[keep_cells]
    )


def test_vtu_cells_have_positive_volume(tmp_path: Path) -> None:
    # VTK computes a hexahedron's volume from its node order; a wrong order gives <= 0.
    m = cantilever(2, 1, 1)
    back = meshio.read(io.write_vtu(tmp_path / "c.vtu", m))
    p = back.points[back.cells_dict["hexahedron"][0]]
    vol = np.dot(np.cross(p[1] - p[0], p[3] - p[0]), p[4] - p[0])
    assert vol == pytest.approx(m.l0**3, rel=1e-12)


def test_pvd_series(tmp_path: Path) -> None:
    m = cantilever(2, 1, 1)
    series = io.PVDSeries(tmp_path / "fields" / "series.pvd")
    for step in range(3):
        series.add(step, io.write_vtu(tmp_path / "fields" / f"step_{step:04d}.vtu", m))
    entries = io.read_pvd(tmp_path / "fields" / "series.pvd")
    assert entries == [(0.0, "step_0000.vtu"), (1.0, "step_0001.vtu"), (2.0, "step_0002.vtu")]
    assert not list((tmp_path / "fields").glob(".*tmp"))  # atomic writes leave nothing behind


def _edge_multiplicity(tris: np.ndarray, l0: float) -> tuple[Counter, Counter]:
    v = np.round(tris / l0 * 1e5).astype(np.int64)  # 1e-5 l0 grid: below the 1e-3 l0 vertex offsets
    directed = [tuple(map(tuple, v[t, [i, (i + 1) % 3]])) for t in range(len(v)) for i in range(3)]
    undirected = Counter(tuple(sorted(e)) for e in directed)
    return undirected, Counter(directed)


def _check_surface(m, path: Path) -> None:
    io.write_stl(path, m)
    normals, tris = io.read_stl(path)
    assert len(tris) > 0
    und, dire = _edge_multiplicity(tris, m.l0)
    # watertight: every edge in exactly two triangles; oriented: once in each direction
    assert set(und.values()) == {2}
    assert set(dire.values()) == {1}
    # stored normals are unit and agree with the winding
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    np.testing.assert_allclose(
        normals, cross / np.linalg.norm(cross, axis=1, keepdims=True), atol=1e-5
    )
    # outward: a point just outside each triangle's centroid is not in a solid voxel, one just
    # inside is (0.25 l0 steps stay inside the neighbouring voxel)
    centroid = tris.mean(axis=1) / m.l0
    out_pt = np.floor(centroid + 0.25 * normals).astype(int)
    in_pt = np.floor(centroid - 0.25 * normals).astype(int)
    padded = np.pad(m.solid, 1)
    assert not padded[tuple((out_pt + 1).T)].any()
    assert padded[tuple((in_pt + 1).T)].all()
    # enclosed volume (divergence theorem) = solid count x l0^3.  Vertices of non-manifold
    # points are moved by NONMANIFOLD_OFFSET l0; each move changes the volume by at most
    # offset x (star area <= 12 l0^2) / 3 = 4 offset l0^3.  float32 coordinates: ~1e-6 relative.
    vol = np.einsum("ij,ij->i", tris[:, 0], np.cross(tris[:, 1], tris[:, 2])).sum() / 6.0
    grid = tris / m.l0
    moved = np.unique(
        np.round(grid.reshape(-1, 3), 5)[
            np.abs(grid.reshape(-1, 3) - np.round(grid.reshape(-1, 3))).max(axis=1) > 1e-4
        ],
        axis=0,
    )
    bound = 4.0 * io.NONMANIFOLD_OFFSET * len(moved) + 1e-5 * m.solid_count
    assert abs(vol / m.l0**3 - m.solid_count) <= bound


@pytest.mark.parametrize(
    "make",
    [
        lambda: cantilever(6, 3, 2),
        lambda: clamped_beam(scale=0.25),
        lambda: corner_block(scale=0.2),
    ],
)
def test_stl_of_problems_is_closed_and_exact(tmp_path: Path, make) -> None:
    m = make()
    _check_surface(m, tmp_path / "s.stl")
    _, tris = io.read_stl(tmp_path / "s.stl")
    vol = np.einsum("ij,ij->i", tris[:, 0], np.cross(tris[:, 1], tris[:, 2])).sum() / 6.0
    # manifold: no offsets, float32 only
    assert vol == pytest.approx(m.solid_count * m.l0**3, rel=1e-6)


def test_stl_separates_voxels_touching_along_an_edge_or_a_corner(tmp_path: Path) -> None:
    edge = np.zeros((2, 2, 1), bool)
    edge[0, 0, 0] = edge[1, 1, 0] = True
    corner = np.zeros((2, 2, 2), bool)
    corner[0, 0, 0] = corner[1, 1, 1] = True
    # corner: two cubes, 6 faces x 2 triangles; edge: the 4 faces at the shared edge are
    # fans of 5 triangles through their sheet's midpoint copy: 8 x 2 + 4 x 5
    for solid, n_tri in ((edge, 36), (corner, 24)):
        m = model_from_solid(solid)
        _check_surface(m, tmp_path / "t.stl")
        _, tris = io.read_stl(tmp_path / "t.stl")
        assert len(tris) == n_tri


def test_stl_every_octant_pattern_of_a_vertex() -> None:
    # The surface near a grid vertex depends only on which of its 8 surrounding voxels are
    # solid, and near an edge on 4 of them: the 255 non-empty patterns of a 2 x 2 x 2 block
    # cover every local configuration the STL writer can meet.
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        for bits in range(1, 256):
            solid = np.array([(bits >> i) & 1 for i in range(8)], bool).reshape(2, 2, 2)
            _check_surface(model_from_solid(solid), Path(d) / "o.stl")


@settings(max_examples=60, deadline=None)
@given(arrays(np.bool_, st.tuples(st.integers(1, 4), st.integers(1, 4), st.integers(1, 4))))
def test_stl_of_random_designs_is_closed_and_outward(solid: np.ndarray) -> None:
    if not solid.any():
        return
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        _check_surface(model_from_solid(solid), Path(d) / "r.stl")


def test_stl_millimetre_unit(tmp_path: Path) -> None:
    m = cantilever(2, 1, 1)
    io.write_stl(tmp_path / "mm.stl", m, unit=1e-3)
    _, tris = io.read_stl(tmp_path / "mm.stl")
    assert tris.max() == pytest.approx(4.0)  # 2 clamp + 2 free voxels of 1 mm


def test_design_round_trip_and_mismatch(tmp_path: Path) -> None:
    m = clamped_beam(scale=0.25)
    solid = m.solid.copy()
    solid[5:7, 3:6, :] = False
    solid[m.shape[0] - 7 : m.shape[0] - 5, 3:6, :] = False
    m2 = m.with_solid(solid)
    path = io.save_design(tmp_path / "designs" / "step_0001.npz", m2, compliance=1.25e-6, step=1)
    d = io.load_design(path, m)
    np.testing.assert_array_equal(d.solid, m2.solid)
    assert d.l0 == m.l0 and d.meta == {"compliance": 1.25e-6, "step": 1}
    with pytest.raises(ValueError, match="does not match the model's"):
        io.load_design(path, clamped_beam(scale=0.5))
    with pytest.raises(ValueError, match="no such design file"):
        io.load_design(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a design file"):
        io.load_design(tmp_path / "junk.npz")
    with pytest.raises(ValueError, match="finite"):
        io.save_design(tmp_path / "nan.npz", m2, compliance=float("nan"))


def test_atomic_files_get_the_umask_mode(tmp_path: Path) -> None:
    path = io.save_design(tmp_path / "d.npz", cantilever(2, 1, 1))
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_response_rejects_nan() -> None:
    m = cantilever(2, 1, 1)
    u = np.zeros(m.node_shape + (3,))
    u[1, 1, 1, 1] = np.nan
    with pytest.raises(ValueError, match="u contains NaN"):
        Response(
            u=u,
            element_energy=np.zeros(m.shape),
            compliance=0.0,
            strain_energy=0.0,
            load_factor=1.0,
            converged=False,
        )
    with pytest.raises(ValueError, match="compliance is not finite"):
        Response(
            u=np.zeros_like(u),
            element_energy=np.zeros(m.shape),
            compliance=np.inf,
            strain_energy=0.0,
            load_factor=1.0,
            converged=False,
        )
