"""The paper's problems: sizes, supports, loads (direction, place, resultant), pads, symmetry."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from voxel import DESIGN, FIXED_SOLID, STEEL
from voxel.model import AXES, mirror_field
from voxel.problems import cantilever, clamped_beam, corner_block
from voxel.registry import PROBLEMS, build_model


def _loaded(m):
    return [tuple(int(i) for i in idx) for idx in np.argwhere(m.loaded_nodes)]


def test_clamped_beam_full_scale() -> None:
    m = clamped_beam()
    assert m.shape == (184, 60, 2) and m.n_voxels == 22080
    assert m.l0 == 1e-3 and m.material == STEEL and m.symmetry == ("x",)
    # force direction: only -y, total 15 N, at node column 92 of the bottom edge,
    # spread 1/4, 1/2, 1/4 through the thickness
    np.testing.assert_array_equal(m.loads[..., 0], 0.0)
    np.testing.assert_array_equal(m.loads[..., 2], 0.0)
    np.testing.assert_allclose(m.load_resultant, [0.0, -15.0, 0.0], rtol=0, atol=1e-14)
    assert _loaded(m) == [(92, 0, 0), (92, 0, 1), (92, 0, 2)]
    np.testing.assert_allclose(m.loads[92, 0, :, 1], [-3.75, -7.5, -3.75], rtol=1e-15)
    # clamps: node columns 0..2 and 182..184, all components: 6 x 61 x 3 nodes
    assert m.clamped_counts() == (6 * 61 * 3, 6 * 61 * 3, 185 * 61 * 3)
    assert m.fixed[:3, :, :, :2].all() and m.fixed[182:, :, :, :2].all()
    assert not m.fixed[3:182, :, :, :2].any()
    # fixed solid: the two 2 x 60 x 2 blocks + the 2 x 1 x 2 load pad
    fs = m.kind == FIXED_SOLID
    assert fs.sum() == 2 * 2 * 60 * 2 + 4
    assert fs[:2].all() and fs[-2:].all() and fs[91:93, 0, :].all()
    assert m.solid.all()


def test_clamped_beam_top_edge_and_scaling() -> None:
    m = clamped_beam(load_edge="top")
    assert _loaded(m) == [(92, 60, 0), (92, 60, 1), (92, 60, 2)]
    assert (m.kind[91:93, 59, :] == FIXED_SOLID).all()
    q = clamped_beam(scale=0.25)
    assert q.shape == (46, 15, 2)  # 2 round(92/4) = 46, round(60/4) = 15, thickness kept
    assert (q.kind[:2] == FIXED_SOLID).all() and (
        q.kind[2, :, :] == DESIGN
    ).all()  # 2-voxel blocks kept
    assert _loaded(q) == [(23, 0, 0), (23, 0, 1), (23, 0, 2)]
    np.testing.assert_allclose(q.load_resultant, [0.0, -15.0, 0.0], atol=1e-14)


def test_clamped_beam_load_pad() -> None:
    """``load_width``: P as a uniform pressure over w voxels about mid-span, on solid voxels."""
    point, pad = clamped_beam(load_edge="top"), clamped_beam(load_edge="top", load_width=8)
    assert pad.shape == point.shape and "pad 8" in pad.name and "pad" not in point.name
    np.testing.assert_allclose(pad.load_resultant, [0.0, -15.0, 0.0], rtol=0, atol=1e-13)
    # node lines 88..96 of the top edge, weights (1/2, 1, ..., 1, 1/2) / 8 along x, the
    # through-thickness tent (1/4, 1/2, 1/4): an end line carries 15 / 16 N, an inner one 15 / 8
    lines = sorted({i for i, _, _ in _loaded(pad)})
    assert lines == list(range(88, 97)) and {j for _, j, _ in _loaded(pad)} == {60}
    np.testing.assert_allclose(pad.loads[88, 60, :, 1].sum(), -15.0 / 16, rtol=1e-14)
    np.testing.assert_allclose(
        pad.loads[92, 60, :, 1], -15.0 / 8 * np.array([0.25, 0.5, 0.25]), rtol=1e-14
    )
    # the voxels touching a loaded node are fixed solid: 87..96 of the top row (the point load: 91,
    # 92)
    assert (
        np.all(pad.kind[87:97, 59] == FIXED_SOLID)
        and pad.kind[86, 59, 0] == DESIGN
        and pad.kind[97, 59, 0] == DESIGN
    )
    assert np.all(pad.kind[91:93, 59] == FIXED_SOLID) and point.kind[90, 59, 0] == DESIGN
    # mirror-symmetric, like every problem
    np.testing.assert_allclose(mirror_field(pad.loads, 0, vector=True), pad.loads, atol=1e-15)
    # width 0 is the point load itself, and an odd or over-wide pad is refused
    np.testing.assert_array_equal(clamped_beam(load_edge="top", load_width=0).loads, point.loads)
    for bad in (3, 200):
        with pytest.raises(ValueError, match="load_width"):
            clamped_beam(load_width=bad)


def test_corner_block_load_pad() -> None:
    """``load_width``: P as a uniform pressure over w x w top voxels; w = 2 is the tent."""
    tent = corner_block(scale=0.3)
    np.testing.assert_array_equal(corner_block(scale=0.3, load_width=2).loads, tent.loads)
    pad = corner_block(scale=0.3, load_width=6)  # 28 x 9 x 28, centre node 14
    assert "pad 6" in pad.name and "pad" not in tent.name
    np.testing.assert_allclose(pad.load_resultant, [0.0, -25.0, 0.0], rtol=0, atol=1e-13)
    # nodes 11..17 in x and z on the top face; the consistent nodal loads of a uniform
    # pressure 25 N / 36 voxel faces: an inner node carries a full face (25/36 N), an edge
    # node half, a corner node a quarter
    assert {(i, j, k) for i, j, k in _loaded(pad)} == {
        (i, 9, k) for i in range(11, 18) for k in range(11, 18)
    }
    np.testing.assert_allclose(-pad.loads[14, 9, 14, 1], 25.0 / 36, rtol=1e-14)
    np.testing.assert_allclose(-pad.loads[11, 9, 14, 1], 25.0 / 72, rtol=1e-14)
    np.testing.assert_allclose(-pad.loads[17, 9, 17, 1], 25.0 / 144, rtol=1e-14)
    # the voxels touching a loaded node are fixed solid: 10..17 in x and z of the top layer
    assert (
        np.all(pad.kind[10:18, 8, 10:18] == FIXED_SOLID)
        and pad.kind[9, 8, 14] == DESIGN
        and pad.kind[14, 7, 14] == DESIGN
    )
    for ax in (0, 2):
        np.testing.assert_allclose(mirror_field(pad.loads, ax, vector=True), pad.loads, atol=1e-15)
    for bad in (3, 26):  # odd; wider than the 24 voxels between the columns
        with pytest.raises(ValueError, match="load_width"):
            corner_block(scale=0.3, load_width=bad)


def test_corner_block_full_scale() -> None:
    m = corner_block()
    assert m.shape == (94, 30, 94) and m.n_voxels == 265080
    assert m.symmetry == ("x", "z")
    np.testing.assert_allclose(m.load_resultant, [0.0, -25.0, 0.0], atol=1e-13)
    assert np.all(m.loads[..., [0, 2]] == 0.0) and np.all(m.loads[..., 1] <= 0.0)
    # 3 x 3 top nodes around the centre (47, 30, 47), weights (1/4,1/2,1/4)^2
    assert sorted(_loaded(m)) == [(x, 30, z) for x in (46, 47, 48) for z in (46, 47, 48)]
    assert m.loads[47, 30, 47, 1] == pytest.approx(-25.0 / 4)
    assert m.loads[46, 30, 46, 1] == pytest.approx(-25.0 / 16)
    # four 2 x 30 x 2 clamped columns: 4 x (3 x 31 x 3) nodes, every component
    assert m.clamped_counts() == (4 * 3 * 31 * 3,) * 3
    for xs in (slice(0, 2), slice(92, 94)):
        for zs in (slice(0, 2), slice(92, 94)):
            assert (m.kind[xs, :, zs] == FIXED_SOLID).all()
    # fixed solid = columns + the 4 x 1 x 4 pad under the 3 x 3 loaded nodes
    assert np.count_nonzero(m.kind == FIXED_SOLID) == 4 * 2 * 30 * 2 + 16


def test_corner_block_single_node_load() -> None:
    m = corner_block(scale=0.5, load_spread="node")
    assert m.shape == (48, 15, 48)
    assert _loaded(m) == [(24, 15, 24)]
    assert m.loads[24, 15, 24, 1] == -25.0
    assert np.count_nonzero(m.kind == FIXED_SOLID) == 4 * 2 * 15 * 2 + 4


def test_cantilever() -> None:
    m = cantilever(20, 4, 4, P=2.0)
    assert m.shape == (22, 4, 4)
    assert m.clamped_counts() == (3 * 5 * 5,) * 3  # node columns 0..2 of the 2-voxel block
    tip = m.loads[22, :, :, 1]
    np.testing.assert_allclose(tip, -2.0 / 25)  # evenly over the 5 x 5 tip-face nodes
    np.testing.assert_allclose(m.load_resultant, [0.0, -2.0, 0.0], atol=1e-15)
    assert _loaded(m) == [(22, b, c) for b in range(5) for c in range(5)]
    assert (m.kind[:2] == FIXED_SOLID).all() and (m.kind[21] == FIXED_SOLID).all()
    assert (m.kind[2:21] == DESIGN).all()


@pytest.mark.parametrize(
    "make",
    [
        clamped_beam,
        corner_block,
        cantilever,
        lambda: clamped_beam(0.5, "top"),
        lambda: corner_block(0.3),
    ],
)
def test_every_problem_is_symmetric_about_its_planes(make) -> None:
    m = make()
    for name in m.symmetry:
        ax = AXES.index(name)
        np.testing.assert_array_equal(mirror_field(m.kind, ax, False), m.kind)
        np.testing.assert_array_equal(mirror_field(m.fixed, ax, False), m.fixed)
        np.testing.assert_allclose(mirror_field(m.loads, ax, True), m.loads, atol=1e-15)


def test_asymmetric_load_is_detected() -> None:
    m = clamped_beam(scale=0.25)
    loads = m.loads.copy()
    loads[23, 0, :, 1] = 0.0
    loads[22, 0, :, 1] = -5.0  # off the symmetry plane
    with pytest.raises(ValueError, match="^loads are not symmetric about the x mid-plane"):
        m.replace(loads=loads)
    fixed = m.fixed.copy()
    fixed[10, 5, 1, 0] = True
    with pytest.raises(ValueError, match="^fixed is not symmetric"):
        m.replace(fixed=fixed)


def test_scale_too_small_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="scale=0.01 gives nx=2"):
        clamped_beam(scale=0.01)
    with pytest.raises(ValueError, match="scale must be > 0"):
        corner_block(scale=-1.0)
    with pytest.raises(ValueError, match="load_edge"):
        clamped_beam(load_edge="left")


@pytest.mark.parametrize("name", [n for n, p in PROBLEMS.items() if p.factory is not None])
def test_param_classes_match_factory_signatures(name: str) -> None:
    entry = PROBLEMS[name]
    sig = inspect.signature(entry.factory)
    fields = {f.name: f.default for f in dataclasses.fields(entry.params)}
    factory = {k: p.default for k, p in sig.parameters.items() if k != "material"}
    assert fields == factory
    assert build_model(name).n_voxels == entry.factory().n_voxels


def test_a_problem_type_is_added_in_one_place() -> None:
    # config, show and the run folder's identity reach a problem only through its
    # registry entry; a new problem with its own hooks (here a beam whose one key is a depth)
    # parses, builds, shows and writes back without touching voxel/config.py
    from voxel.config import dumps, load_text
    from voxel.registry import Problem, register

    @dataclasses.dataclass(frozen=True)
    class Deep:
        depth: int

    def parser(table: dict, base: str) -> Deep:
        if set(table) != {"depth"} or not isinstance(table["depth"], int) or table["depth"] < 2:
            raise ValueError("[model]: depth must be an integer >= 2")
        return Deep(table["depth"])

    register(
        Problem(
            "deep",
            None,
            Deep,
            lambda p: (22, p.depth, 4),
            parser=parser,
            dumper=lambda p: ["[model]", 'problem = "deep"', f"depth = {p.depth}"],
            builder=lambda p, mat: cantilever(ny=p.depth, material=mat),
            describer=lambda p, m: [("depth", str(p.depth))],
        )
    )
    try:
        cfg = load_text('[model]\nproblem = "deep"\ndepth = 6\n')
        assert cfg.build_model().shape == (22, 6, 4) == cfg.model_shape()
        # round trip through config.resolved.toml
        assert load_text(dumps(cfg)).model.params == Deep(6)
        with pytest.raises(ValueError, match=r"<string>: \[model\]: depth must be an integer >= 2"):
            load_text('[model]\nproblem = "deep"\ndepth = 1\n')
        with pytest.raises(ValueError, match="already registered"):
            register(Problem("box", None, Deep, lambda p: (1, 1, 1)))
    finally:
        del PROBLEMS["deep"]  # the registry as it was
