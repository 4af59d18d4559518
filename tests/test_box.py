"""Users' own problems: ``problem = "box"``, its checks, STL domains, the examples."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from voxel import DESIGN, io
from voxel.config import ConfigError, dumps, load, load_text
from voxel.problems import arch, cantilever, clamped_beam, corner_block
from voxel.stl import read_stl, voxelize, write_stl

from fem_reference import LinearFEMBackend

from optimize.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "box"


@pytest.mark.parametrize(
    ("name", "builtin"),
    [
        ("clamped_beam", clamped_beam),
        ("corner_block", corner_block),
        ("cantilever", cantilever),
        ("arch", arch),
    ],
)
def test_each_builtin_problem_has_an_identical_box_twin(name: str, builtin) -> None:  # noqa: ANN001
    m, ref = load(EXAMPLES / f"{name}.toml").build_model(), builtin()
    for key in ("solid", "kind", "fixed", "loads"):
        # bit for bit: the same weights, the same order of operations
        assert np.array_equal(getattr(m, key), getattr(ref, key)), key
    assert m.symmetry == ref.symmetry and m.l0 == ref.l0 and m.shape == ref.shape


def test_a_box_config_survives_its_resolved_copy(tmp_path: Path) -> None:
    # config.resolved.toml of a box run must read back as the same problem (resume depends on it)
    cfg = load(EXAMPLES / "stl_column.toml")
    again = load_text(dumps(cfg), str(tmp_path / "config.resolved.toml"))
    a, b = cfg.build_model(), again.build_model()
    assert all(
        np.array_equal(getattr(a, k), getattr(b, k)) for k in ("solid", "kind", "fixed", "loads")
    )


BASE = """[model]
problem = "box"
shape = [10, 4, 2]
symmetry = {sym}
{extra}
[[model.support]]
voxels = {sup}
fix = "xyz"
[[model.load]]
nodes = {load}
force = [0.0, -1.0, 0.0]
"""


def _err(**kw: str) -> str:
    args = {
        "sym": "[]",
        "extra": "",
        "sup": "[[0, 1], [0, 4], [0, 2]]",
        "load": "[[10, 10], [0, 4], [0, 2]]",
    } | kw
    with pytest.raises(ConfigError) as e:
        load_text(BASE.format(**args), "t.toml").build_model()
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("t.toml: ")
    return msg


def test_every_check_names_the_table_and_entry() -> None:
    load_text(
        BASE.format(
            sym="[]", extra="", sup="[[0, 1], [0, 4], [0, 2]]", load="[[10, 10], [0, 4], [0, 2]]"
        )
    ).build_model()  # the good one
    assert "[[model.support]] #1: voxels[x] = [0, 12] is outside" in _err(
        sup="[[0, 12], [0, 4], [0, 2]]"
    )
    assert "[[model.support]] #1: voxels[y] = [2, 2] is empty" in _err(
        sup="[[0, 1], [2, 2], [0, 2]]"
    )
    assert "[[model.load]] #1: nodes[x] = [11, 11] is outside" in _err(
        load="[[11, 11], [0, 4], [0, 2]]"
    )
    # a load on nodes of no solid voxel (the void end), a support touching only void voxels
    assert "[[model.load]] #1: it loads no node of a solid voxel" in _err(
        extra="[[model.void]]\nvoxels = [[8, 10], [0, 4], [0, 2]]",
        load="[[10, 10], [0, 4], [0, 2]]",
    )
    assert "[[model.support]] #1: its region touches no solid voxel" in _err(
        extra="[[model.void]]\nvoxels = [[0, 2], [0, 4], [0, 2]]"
    )
    # a mechanism: a clamp of the y component only leaves the bar free to slide and turn
    text = BASE.format(
        sym="[]", extra="", sup="[[0, 1], [0, 4], [0, 2]]", load="[[10, 10], [0, 4], [0, 2]]"
    ).replace('fix = "xyz"', 'fix = "y"')
    with pytest.raises(ConfigError, match="rigid-body freedom"):
        load_text(text).build_model()
    # symmetry claimed but absent: the support at one end only
    assert "[[model.support]] #1: not mirror-symmetric about the x mid-plane" in _err(sym='["x"]')
    # symmetric: a support at each end and a load at mid-span
    ok = (
        BASE.format(
            sym='["x"]', extra="", sup="[[0, 1], [0, 4], [0, 2]]", load="[[5, 5], [4, 4], [0, 2]]"
        )
        + "[[model.support]]\nvoxels = [[9, 10], [0, 4], [0, 2]]\n"
    )
    assert load_text(ok).build_model().symmetry == ("x",)
    with pytest.raises(ConfigError, match=r"\[\[model.load\]\] #1: not mirror-symmetric"):
        load_text(ok.replace("[[5, 5], [4, 4]", "[[4, 4], [4, 4]")).build_model()
    # parse errors name the entry too
    with pytest.raises(ConfigError, match=r"\[\[model.load\]\] #1: unknown key 'forse'"):
        load_text(
            BASE.format(
                sym="[]",
                extra="",
                sup="[[0, 1], [0, 4], [0, 2]]",
                load="[[10, 10], [0, 4], [0, 2]]",
            ).replace("force", "forse")
        )
    with pytest.raises(ConfigError, match=r"\[\[model.support\]\] #1: give exactly one region key"):
        load_text(
            BASE.format(
                sym="[]",
                extra="",
                sup="[[0, 1], [0, 4], [0, 2]]\nbox = [[0, 1], [0, 1], [0, 1]]",
                load="[[10, 10], [0, 4], [0, 2]]",
            )
        )


def test_show_prints_the_resolved_supports_and_loads_and_export_writes_them(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    assert main(["show", str(EXAMPLES / "l_bracket.toml")]) == 0
    out = capsys.readouterr().out
    assert "support #1          voxels x 0..15 y 39..39 z 0..1: fixes xyz on 102 nodes" in out
    # the support rows count the nodes the summary's "clamped components" counts: those of solid
    # voxels
    assert (
        "support #2          voxels x 0..39 y 0..39 z 0..1: fixes z on 3 315 nodes (of 5 043 in "
        "its region"
        in out
        and "z 3 315" in out
    )
    assert (
        "load #1             nodes x 40..40 y 12..16 z 0..2: (0, -1, 0) N on 15 nodes, tent, padded"
        in out
    )
    assert "void #1" in out and "1152 voxels, passive" in out
    vtu = tmp_path / "l.vtu"
    assert main(["export", str(EXAMPLES / "l_bracket.toml"), "-o", str(vtu)]) == 0
    import meshio

    mesh = meshio.read(vtu)
    assert (
        mesh.point_data["load"][:, 1].sum() == pytest.approx(-1.0)
        and mesh.point_data["fixed"].sum() > 0
    )


# -- STL domains -----------------------------------------------------------------------------
def _box_mesh(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    c = np.array(
        [
            [lo[0], lo[1], lo[2]],
            [hi[0], lo[1], lo[2]],
            [hi[0], hi[1], lo[2]],
            [lo[0], hi[1], lo[2]],
            [lo[0], lo[1], hi[2]],
            [hi[0], lo[1], hi[2]],
            [hi[0], hi[1], hi[2]],
            [lo[0], hi[1], hi[2]],
        ]
    )
    faces = [
        (0, 3, 2),
        (0, 2, 1),
        (4, 5, 6),
        (4, 6, 7),
        (0, 1, 5),
        (0, 5, 4),
        (2, 3, 7),
        (2, 7, 6),
        (1, 2, 6),
        (1, 6, 5),
        (0, 4, 7),
        (0, 7, 3),
    ]
    return c[np.array(faces)]


def _sphere_mesh(r: float, centre: np.ndarray, n: int = 48) -> np.ndarray:
    th = np.linspace(0, np.pi, n + 1)
    ph = np.linspace(0, 2 * np.pi, 2 * n + 1)
    p = lambda i, j: (
        centre
        + r
        * np.array([np.sin(th[i]) * np.cos(ph[j]), np.sin(th[i]) * np.sin(ph[j]), np.cos(th[i])])
    )  # noqa: E731
    tri = []
    for i in range(n):
        for j in range(2 * n):
            a, b, c, d = p(i, j), p(i + 1, j), p(i + 1, j + 1), p(i, j + 1)
            if i > 0:
                tri.append([a, b, d])
            if i < n - 1:
                tri.append([b, c, d])
    return np.array(tri)


def test_stl_voxelisation_of_a_cube_and_a_sphere(tmp_path: Path) -> None:
    l0 = 1e-3
    # a cube on voxel faces, its face diagonals on voxel-centre columns: exactly 6 x 5 x 4 voxels
    path = tmp_path / "cube.stl"
    write_stl(path, _box_mesh(np.zeros(3), np.array([6e-3, 5e-3, 4e-3])))
    tri = read_stl(path)
    inside, vol = voxelize(tri, (8, 7, 6), l0, np.array([-1e-3, -1e-3, -1e-3]))
    # float32 STL
    assert (
        inside.sum() == 120
        and inside[1:7, 1:6, 1:5].all()
        and vol == pytest.approx(120e-9, rel=1e-6)
    )
    # a sphere of radius k l0: counting voxels by their centres errs by at most half a voxel layer
    # over the surface, |dV| <= A l0 / 2, i.e. a relative error <= 3 / (2 k) (docs/problems.md)
    for k in (4.0, 8.0, 12.5):
        r = k * l0
        tri = _sphere_mesh(r, np.full(3, r))
        n = int(math.ceil(2 * k))
        inside, vol = voxelize(tri, (n, n, n), l0, np.zeros(3))
        err = inside.sum() * l0**3 / vol - 1
        assert abs(err) <= 1.5 / k, (k, err)
        assert vol == pytest.approx(4 / 3 * math.pi * r**3, rel=0.01)  # the 48-band mesh itself
    # as a config: the voxel count and the volume error are reported
    write_stl(tmp_path / "ball.stl", _sphere_mesh(6e-3, np.full(3, 6e-3)))
    cfg = load_text(
        '[model]\nproblem = "box"\ndomain = "ball.stl"\nl0 = 1e-3\n[[model.support]]\nbox = [[0, '
        "0.012], [0, 0.002], [0, 0.012]]\n"
        "[[model.load]]\npoint = [0.006, 0.012, 0.006]\nforce = [0, -1, 0]\n",
        str(tmp_path / "ball.toml"),
    )
    m = cfg.build_model()
    assert m.shape == (12, 12, 12) and (m.kind[~m.solid] == 2).all()
    from voxel.box import domain_report

    assert "voxels inside ball.stl" in domain_report(cfg.model.params) and "%" in domain_report(
        cfg.model.params
    )


def test_a_damaged_or_missing_stl_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "bad.stl").write_bytes(b"solid x\n facet garbage\n")
    for name in ("bad.stl", "missing.stl"):
        with pytest.raises(ConfigError, match=name):
            load_text(
                f'[model]\nproblem = "box"\ndomain = "{name}"\n[[model.support]]\nvoxels = [[0, '
                '1], [0, 1], [0, 1]]\n[[model.load]]\nface = "+x"\nforce = [1, 0, 0]\n',
                str(tmp_path / "c.toml"),
            ).build_model()


# -- the examples, with both backends and the optimiser --------------------------------------
def _design_iou(a: np.ndarray, b: np.ndarray, design: np.ndarray) -> float:
    return float((a & b & design).sum() / ((a | b) & design).sum())


def test_l_bracket_designs_by_hmps_and_fem_agree(tmp_path: Path) -> None:
    runs = {}
    for backend in ("hmps", "fem-linear"):
        out = tmp_path / backend
        assert (
            main(["run", str(EXAMPLES / "l_bracket.toml"), "-o", str(out), "--backend", backend])
            == 0
        )
        runs[backend] = io.load_design(out / "best.npz").solid
    m = load(EXAMPLES / "l_bracket.toml").build_model()
    # measured 0.80 and +3.6 % (2026-12-15): HMPS's sensitivities differ from FEM's by a few per
    # cent (docs/validation), which moves single voxels of the members; 5 % is the bar
    # on compliance, 0.75 leaves the IoU a margin under what was measured
    assert _design_iou(runs["hmps"], runs["fem-linear"], m.kind == DESIGN) >= 0.75
    fem = LinearFEMBackend()
    ratio = (
        fem.solve(m.with_solid(runs["hmps"])).compliance
        / fem.solve(m.with_solid(runs["fem-linear"])).compliance
    )
    assert abs(ratio - 1) <= 0.05, ratio


@pytest.mark.parametrize("name", ["bridge", "stl_column", "cantilever", "arch", "mbb"])
@pytest.mark.parametrize("backend", ["hmps", "fem-linear"])
def test_every_small_example_runs_with_both_backends(
    tmp_path: Path, name: str, backend: str
) -> None:
    out = tmp_path / "run"
    # IESO to the example's target (--steps 0: with hmps, CA steps would make it a judged run,
    # minutes)
    assert (
        main(
            [
                "run",
                str(EXAMPLES / f"{name}.toml"),
                "-o",
                str(out),
                "--backend",
                backend,
                "--steps",
                "0",
            ]
        )
        == 0
    )
    assert (out / "best.npz").exists()


def test_an_stl_run_started_from_a_relative_path_resumes_from_anywhere(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the resolved configuration names the STL by its absolute path, and a resume compares the
    # model in that canonical form (it would otherwise see a "changed" [model] and refuse)
    monkeypatch.chdir(ROOT)
    out = tmp_path / "run"
    assert main(["run", "examples/box/stl_column.toml", "-o", str(out), "--steps", "0"]) == 0
    monkeypatch.chdir(tmp_path)
    (out / "best.npz").unlink()
    assert main(["resume", str(out)]) == 0 and (out / "best.npz").exists()


@pytest.mark.parametrize("backend", ["hmps", "fem-linear"])
def test_the_full_scale_beam_twin_analyses_with_both_backends(
    backend: str, capsys: pytest.CaptureFixture
) -> None:
    # the full-scale twins are the built-ins' models (tested equal above), whose CA-IESO runs are
    # tested at smaller scales; one analysis of the beam twin with each backend checks the box
    # path end to end at full size (the block twin's would take ~30 s, so it is only built)
    assert main(["analyze", str(EXAMPLES / "clamped_beam.toml"), "--backend", backend]) == 0
    assert "converged         True" in capsys.readouterr().out


def test_review_findings_overlapping_loads_stl_rounding_and_bad_meshes(tmp_path: Path) -> None:
    # symmetric loads whose sum differs from its mirror image in the last bits are accepted
    text = (
        '[model]\nproblem = "box"\nshape = [10, 3, 1]\nsymmetry = '
        '["x"]\n[[model.support]]\nvoxels = [[0, 1], [0, 3], [0, 1]]\n'
        "[[model.support]]\nvoxels = [[9, 10], [0, 3], [0, 1]]\n[[model.load]]\nface = "
        '"+y"\nforce = [0, -0.1, 0]\nspread = "even"\n'
        "[[model.load]]\nnodes = [[0, 6], [3, 3], [0, 1]]\nforce = [0, -0.7, "
        "0]\n[[model.load]]\nnodes = [[4, 10], [3, 3], [0, 1]]\nforce = [0, -0.7, 0]\n"
    )
    assert load_text(text).build_model().symmetry == ("x",)
    # a region at the STL's own coordinates finds its nodes although the STL stores float32
    write_stl(tmp_path / "cube.stl", _box_mesh(np.full(3, 0.1), np.full(3, 0.11)))
    cfg = (
        '[model]\nproblem = "box"\ndomain = "cube.stl"\nl0 = 1e-3\n[[model.support]]\nbox = '
        "[[0.1, 0.11], [0.1, 0.101], [0.1, 0.11]]\n"
        "[[model.load]]\nbox = [[0.1, 0.11], [0.11, 0.11], [0.1, 0.11]]\nforce = [0, -1, 0]\n"
    )
    m = load_text(cfg, str(tmp_path / "c.toml")).build_model()
    assert m.shape == (10, 10, 10) and np.count_nonzero(m.loads[..., 1]) == 121
    # a malformed ASCII STL (meshio exits on it) and an open mesh are one-line errors
    (tmp_path / "two.stl").write_text(
        "solid s\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 "
        "0\nendloop\nendfacet\nendsolid s\n"
    )
    # the bottom face missing
    write_stl(tmp_path / "open.stl", _box_mesh(np.zeros(3), np.full(3, 4e-3))[2:])
    for name, what in (("two.stl", "not a readable STL"), ("open.stl", "not closed")):
        bad = (
            cfg.replace("cube.stl", name)
            .replace("0.1, 0.11", "0, 0.004")
            .replace("0.1, 0.101", "0, 0.001")
            .replace("0.11, 0.11", "0.004, 0.004")
        )
        with pytest.raises(ConfigError, match=what):
            load_text(bad, str(tmp_path / "c.toml")).build_model()


def test_a_point_far_outside_is_a_one_line_error() -> None:
    # 1e308 m over l0 overflows to inf: refused as outside the domain, not an OverflowError
    text = BASE.format(
        sym="[]", extra="", sup="[[0, 1], [0, 4], [0, 2]]", load="[[10, 10], [0, 4], [0, 2]]"
    ).replace("nodes = [[10, 10], [0, 4], [0, 2]]", "point = [1e308, 0, 0]")
    with pytest.raises(
        ConfigError, match=r"\[\[model.load\]\] #1: point x = 1e\+308 m is outside the domain"
    ):
        load_text(text).build_model()


MBB = EXAMPLES / "mbb.toml"


def test_supports_take_nodes_points_and_faces() -> None:
    # the MBB half-beam's symmetry plane is one face entry, its roller one line of nodes
    m = load(MBB).build_model()
    nx, ny, nz = m.shape
    held = m.fixed
    # the -x face, x only
    assert held[0, :, :, 0].all() and held[..., 0].sum() == (ny + 1) * (nz + 1)
    # the roller: the node line x = 60, y = 0
    assert held[..., 1].sum() == nz + 1 and held[nx, 0, :, 1].all()
    assert held[..., 2].all()  # plane model: -z and +z faces, every node
    # a node support differs from a voxel support: the corner voxel as a region holds its 8 nodes
    as_voxels = MBB.read_text().replace(
        "nodes = [[60, 60], [0, 0], [0, 1]]", "voxels = [[59, 60], [0, 1], [0, 1]]"
    )
    assert load_text(as_voxels).build_model().fixed[..., 1].sum() == 8
    # a point support: the nearest node (one node; z still held by the faces)
    point = MBB.read_text().replace(
        "nodes = [[60, 60], [0, 0], [0, 1]]", "point = [0.0601, 0.0, 0.0]"
    )
    f = load_text(point).build_model().fixed[..., 1]
    assert f.sum() == 1 and f[nx, 0, 0]
    # fixed_solid on a node region: the solid voxels touching its nodes
    solid = MBB.read_text().replace('fix = "y"', 'fix = "y"\nfixed_solid = true')
    assert load_text(solid).build_model().kind[nx - 1, 0, 0] == 1  # FIXED_SOLID


def test_node_supports_have_one_line_errors() -> None:
    text = MBB.read_text()
    cases = [
        (
            text.replace("nodes = [[60, 60], [0, 0], [0, 1]]", "point = [0.07, 0.0, 0.0]"),
            r"\[\[model.support\]\] #2: point x = 0.07 m is outside the domain",
        ),
        (
            text.replace(
                "nodes = [[60, 60], [0, 0], [0, 1]]", "nodes = [[60, 61], [0, 0], [0, 1]]"
            ),
            r"\[\[model.support\]\] #2: nodes\[x\] = \[60, 61\] is outside",
        ),
        # a face whose every node is void: the -x column of voxels made passive void
        (
            text + "[[model.void]]\nvoxels = [[0, 1], [0, 20], [0, 1]]\n",
            r"\[\[model.support\]\] #1: face -x has no node of a solid voxel",
        ),
        # a roller on void nodes: the corner voxel void
        (
            text + "[[model.void]]\nvoxels = [[59, 60], [0, 1], [0, 1]]\n",
            r"\[\[model.support\]\] #2: 2 of its 2 nodes belong to no solid voxel",
        ),
        (
            text.replace('face = "-x"\nfix = "x"', 'face = "x"\nfix = "x"'),
            r"\[\[model.support\]\] #1: face must be one of",
        ),
        (
            text.replace(
                'face = "-x"\nfix = "x"',
                'face = "-x"\nnodes = [[0, 0], [0, 20], [0, 1]]\nfix = "x"',
            ),
            r"#1: give exactly one region key",
        ),
    ]
    for bad, match in cases:
        with pytest.raises(ConfigError, match=match):
            load_text(bad).build_model()
