"""Initial designs: ``[optimizer] initial``, its readers and checks, the pre-cut shapes."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from voxel import io
from voxel.config import ConfigError, dumps, load, load_text
from voxel.initial import StartError, check_start, read_start
from voxel.model import DESIGN, FIXED_SOLID, mirror_field
from voxel.shapes import BLOCK_SHAPES
from voxel.topology import parts

from optimize import rules
from optimize.driver import _settings

ROOT = Path(__file__).resolve().parents[1]
BLOCK = '[model]\nproblem = "corner_block"\nscale = {scale}\nload_width = {width}\n'


def block(scale: float = 0.2, width: int = 2, optimizer: str = ""):  # noqa: ANN201
    text = BLOCK.format(scale=scale, width=width) + (
        f"[optimizer]\n{optimizer}\n" if optimizer else ""
    )
    return load_text(text, "<test>")


# -- the configuration -----------------------------------------------------------------------------
def test_initial_values_are_checked_when_read(tmp_path: Path) -> None:
    assert block().optimizer.initial == "full"
    assert block(optimizer='initial = "legs"').optimizer.initial == "legs"
    with pytest.raises(
        ConfigError,
        match=r"'wings' is not a start of problem 'corner_block'.*\"shell\", \"legs\", \"frustum\"",
    ):
        block(optimizer='initial = "wings"')
    with pytest.raises(ConfigError, match=r"a file must end in .npz, .vtu, .stl, not '.step'"):
        block(optimizer='initial = "part.step"')
    # the beam has no named shapes
    with pytest.raises(ConfigError, match="not a start of problem 'clamped_beam'"):
        load_text('[model]\nproblem = "clamped_beam"\n[optimizer]\ninitial = "legs"\n')
    # a relative path is the config folder's, written back absolute
    (tmp_path / "sub").mkdir()
    cfg_path = tmp_path / "sub" / "run.toml"
    cfg_path.write_text(BLOCK.format(scale=0.2, width=2) + '[optimizer]\ninitial = "start.npz"\n')
    cfg = load(cfg_path)
    assert cfg.optimizer.initial == str((tmp_path / "sub" / "start.npz").resolve())
    assert load_text(dumps(cfg)).optimizer.initial == cfg.optimizer.initial


def test_old_run_configs_read_as_starting_from_the_full_domain() -> None:
    """A resolved configuration written before ``initial`` existed defines the same run as one
    with its default (a resumed study must not rerun it)."""
    new = dumps(block())
    old = "\n".join(line for line in new.splitlines() if not line.startswith("initial ="))
    assert 'initial = "full"' in new and old != new
    assert _settings(old) == _settings(new)
    assert _settings(dumps(block(optimizer='initial = "legs"'))) != _settings(new)


# -- the readers: each gives back the very design written ----------------------------------------
def test_npz_vtu_stl_starts_read_back_the_design(tmp_path: Path) -> None:
    cfg = block()
    m = cfg.build_model()
    legs = m.with_solid(BLOCK_SHAPES["legs"](m))
    io.save_design(tmp_path / "d.npz", legs)
    io.write_vtu(tmp_path / "all.vtu", legs)
    io.write_vtu(tmp_path / "solid.vtu", legs, solid_only=True)
    io.write_stl(tmp_path / "d.stl", legs)
    for name, kind in (
        ("d.npz", "file"),
        ("all.vtu", "file"),
        ("solid.vtu", "file"),
        ("d.stl", "stl"),
    ):
        s = read_start(str(tmp_path / name), m, "corner_block")
        assert s.kind == kind and np.array_equal(s.solid, legs.solid), name


def test_another_grid_is_refused_by_every_reader(tmp_path: Path) -> None:
    m = block(0.2).build_model()
    other = block(0.25).build_model()
    io.save_design(tmp_path / "o.npz", other)
    io.write_vtu(tmp_path / "o.vtu", other)
    for name in ("o.npz", "o.vtu"):
        with pytest.raises(StartError, match="another grid"):
            read_start(str(tmp_path / name), m, "corner_block")
    coarse = load_text(BLOCK.format(scale=0.2, width=2) + "l0 = 2e-3\n").build_model()
    io.write_vtu(tmp_path / "l0.vtu", coarse)
    with pytest.raises(StartError, match="another grid: voxel edge 0.002 m"):
        read_start(str(tmp_path / "l0.vtu"), m, "corner_block")
    # a full export of a smaller box with the same voxel edge: its cells lie on the model's grid
    small_box = load_text(
        '[model]\nproblem = "box"\nshape = [10, 3, 3]\nl0 = 1e-3\n[[model.support]]\nvoxels = '
        "[[0, 1], [0, 3], [0, 3]]\n"
        '[[model.load]]\nface = "+x"\nforce = [0.0, -1.0, 0.0]\n'
    ).build_model()
    big_box = load_text(
        '[model]\nproblem = "box"\nshape = [12, 3, 3]\nl0 = 1e-3\n[[model.support]]\nvoxels = '
        "[[0, 1], [0, 3], [0, 3]]\n"
        '[[model.load]]\nface = "+x"\nforce = [0.0, -1.0, 0.0]\n'
    ).build_model()
    io.write_vtu(tmp_path / "box10.vtu", small_box)
    with pytest.raises(StartError, match="another grid: a 10 x 3 x 3-voxel box"):
        read_start(str(tmp_path / "box10.vtu"), big_box, "box")
    (tmp_path / "junk.vtu").write_text("not xml")
    with pytest.raises(StartError, match="not a VTU file"):
        read_start(str(tmp_path / "junk.vtu"), m, "corner_block")


def test_a_start_that_does_not_fit_is_one_clear_error() -> None:
    m = block().build_model()
    legs = BLOCK_SHAPES["legs"](m)
    fixed = m.kind == FIXED_SOLID
    cases = {
        "nothing solid": fixed,
        "fixed-solid voxels .* are void in it": legs
        & ~np.eye(1, legs.size, 0, dtype=bool).reshape(legs.shape),
        "not symmetric about the x mid-plane": legs
        | (np.indices(legs.shape)[0] == 3)
        & (np.indices(legs.shape)[1] == 0)
        & (np.indices(legs.shape)[2] == 9),
        "the load pad is cut off from the supports": fixed | (np.indices(legs.shape)[1] == 0),
    }
    for phrase, solid in cases.items():
        with pytest.raises(StartError, match=phrase):
            check_start(m, solid, "t")
    check_start(m, legs, "t")  # and the shape itself fits


def test_a_support_on_design_voxels_cut_off_is_named(tmp_path: Path) -> None:
    """A box whose clamp is on design voxels (not fixed solid): a start void there cuts it off."""
    text = (
        '[model]\nproblem = "box"\nshape = [12, 3, 3]\nl0 = 1e-3\n'
        "[[model.support]]\nvoxels = [[0, 1], [0, 3], [0, 3]]\n"
        "[[model.support]]\nvoxels = [[11, 12], [0, 3], [0, 3]]\n"
        "[[model.load]]\nvoxels = [[5, 7], [2, 3], [0, 3]]\nforce = [0.0, -1.0, 0.0]\npad = false\n"
    )
    m = load_text(text).build_model()
    solid = np.ones(m.shape, dtype=bool)
    solid[11] = False  # voxel layer 10 still holds the clamp's nodes at x = 11: not cut
    check_start(m, solid, "t")
    solid[10] = False
    with pytest.raises(
        StartError,
        match=(
            r"a support is cut off: no solid voxel touches the supported nodes of voxels x "
            r"10\.\.11"
        ),
    ):
        check_start(m, solid, "t")


def test_a_support_is_seen_beside_a_plane_constraint() -> None:
    """A plane box fixes z on every node: that constraint does not hide a clamp cut off."""
    text = (
        '[model]\nproblem = "box"\nshape = [12, 3, 1]\nl0 = 1e-3\n'
        '[[model.support]]\nvoxels = [[0, 12], [0, 3], [0, 1]]\nfix = "z"\n'
        "[[model.support]]\nvoxels = [[0, 1], [0, 3], [0, 1]]\n"
        "[[model.support]]\nvoxels = [[11, 12], [0, 3], [0, 1]]\n"
        "[[model.load]]\nvoxels = [[5, 7], [2, 3], [0, 1]]\nforce = [0.0, -1.0, 0.0]\npad = false\n"
    )
    m = load_text(text).build_model()
    solid = np.ones(m.shape, dtype=bool)
    solid[10:] = False
    with pytest.raises(StartError, match=r"a support is cut off: .* x 10\.\.11"):
        check_start(m, solid, "t")


def test_a_loaded_node_with_no_solid_voxel_is_a_cut_pad() -> None:
    text = (
        '[model]\nproblem = "box"\nshape = [12, 3, 3]\nl0 = 1e-3\n'
        "[[model.support]]\nvoxels = [[0, 1], [0, 3], [0, 3]]\n"
        '[[model.load]]\nface = "+x"\nforce = [0.0, -1.0, 0.0]\npad = false\n'
    )
    m = load_text(text).build_model()
    solid = np.ones(m.shape, dtype=bool)
    solid[10:] = False
    with pytest.raises(
        StartError, match="the load pad is cut off: 16 loaded nodes have no solid voxel"
    ):
        check_start(m, solid, "t")


# -- the pre-cut shapes -------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(BLOCK_SHAPES))
@pytest.mark.parametrize("scale,width", [(0.2, 2), (0.5, 4)])
def test_shapes_keep_supports_and_pad_and_are_symmetric(
    name: str, scale: float, width: int
) -> None:
    m = block(scale, width).build_model()
    s = BLOCK_SHAPES[name](m)
    assert np.all(s[m.kind == FIXED_SOLID])
    for axis in (0, 2):
        assert np.array_equal(s, mirror_field(s, axis, vector=False))
    assert np.array_equal(s, s.swapaxes(0, 2))  # and the x-z diagonal
    p = parts(m, s)
    assert p.n_parts == 1 and rules.loads_held(
        p.held_voxels(), m.kind, rules.loaded_voxels(m.loads)
    )
    check_start(m, s, name)


def test_shape_volumes_match_their_geometry() -> None:
    """Each rule's voxel count against the solid it describes, on the full block (94 x 30 x 94).

    Tolerances: a voxelised body is exact on average (centres inside), its error a fraction of
    the half-voxel layer over its surface, S / (2 V) per voxel: 2 % for the frustum (its steps
    cancel along the slopes; S/(2V) ~ 0.05), 8 % for the legs (10-voxel struts, S/(2V) = 0.2; their
    overlap at the hub under the pad also takes ~2 % off) and for the 5-voxel shell (S/(2V) = 0.2).
    Measured: 0.1 %, 2.9 %, 3.1 %."""
    m = block(1.0, 6).build_model()
    n, ny = m.shape[0], m.shape[1]
    design = m.kind == DESIGN
    count = {k: int(np.count_nonzero(f(m) & design)) for k, f in BLOCK_SHAPES.items()}
    # frustum: top side 2 (3 + 1) = 8 voxels, base n, height ny; minus the columns' share inside it
    a, b = 8.0, float(n)
    # the columns cut the base corners (about half their height)
    frustum = ny / 3.0 * (a * a + b * b + a * b) - 4 * 4 * ny * 0.5
    assert count["frustum"] == pytest.approx(frustum, rel=0.02)
    # legs: four cylinders of diameter 10 from (0, 25, 0) to the column foot (45, 5, 45), folded
    # |dx|, |dz|
    d = math.ceil(ny / 3)
    L = math.dist((0.0, ny - d / 2, 0.0), (n / 2 - 2, d / 2, n / 2 - 2))
    assert count["legs"] == pytest.approx(4 * math.pi * d * d / 4 * L, rel=0.08)
    # shell: thickness t over the dome's area inside the box and above the floor
    t = max(2, math.ceil(ny / 6))
    R = (n / 2 - 2) * math.sqrt(2)
    xs = np.arange(n) + 0.5 - n / 2
    X, Z = np.meshgrid(xs, xs, indexing="ij")
    r2 = X**2 + Z**2
    ys = ny * (1 - r2 / R**2)
    inside = (ys > 0) & (ys < ny)
    # the dome's area per voxel column
    area = np.sum(np.sqrt(1 + (2 * ny * np.sqrt(r2) / R**2) ** 2)[inside])
    assert count["shell"] == pytest.approx(t * area, rel=0.08)


# -- the command line --------------------------------------------------------------------------
def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "optimize.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_show_lists_the_start_and_run_refuses_a_bad_one(tmp_path: Path) -> None:
    (tmp_path / "c.toml").write_text(
        BLOCK.format(scale=0.2, width=2)
        + (
            '[solver]\nbackend = "hmps"\nload_factor = 100.0\n[optimizer]\nvolume_ratio = '
            '0.1\ninitial = "frustum"\n'
        )
    )
    p = cli("show", "c.toml", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "start: pre-cut shape frustum: 776 of 1 832" in p.stdout.replace("1832", "1 832")
    io.save_design(tmp_path / "other.npz", block(0.25).build_model())
    p = cli("run", "c.toml", "--from", "other.npz", "-o", "r", cwd=tmp_path)
    assert p.returncode == 2 and p.stdout == "" and len(p.stderr.strip().splitlines()) == 1, (
        p.stderr
    )
    assert (
        p.stderr.startswith("error: --from other.npz: another grid:")
        and "Traceback" not in p.stderr
    )
    assert not (tmp_path / "r" / "history.csv").exists()  # refused before any analysis
