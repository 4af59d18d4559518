"""The CalculiX / Abaqus deck (voxel.inp) and the calculix study (validation.calculix)."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import meshio
import numpy as np
import pytest

from voxel.config import load
from voxel.inp import NUMBER_WIDTH, InpError, deck, number, write_inp

from .conftest import cli

ROOT = Path(__file__).resolve().parents[1]


def _block(text: str, keyword: str) -> list[str]:
    """The data lines after the first line starting with ``keyword`` up to the next keyword."""
    lines = text.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.upper().startswith(keyword))
    out = []
    for ln in lines[i + 1 :]:
        if ln.startswith("*") or not ln.strip():
            break
        out.append(ln)
    return out


def _ids(lines: list[str]) -> list[int]:
    return [int(t) for ln in lines for t in ln.split(",") if t.strip()]


@pytest.mark.parametrize(
    "path, alpha",
    [
        ("examples/box/l_bracket.toml", 1.0),
        ("examples/cantilever.toml", 250.0),
        ("examples/box/stl_column.toml", 3.0),
    ],
)
def test_the_deck_holds_the_model(path: str, alpha: float) -> None:
    model = load(ROOT / path).build_model()
    text = deck(model, alpha, "linear")
    nodes, elements = _block(text, "*NODE,"), _block(text, "*ELEMENT")
    assert len(nodes) == model.n_active_nodes and len(elements) == model.solid_count
    fixed = model.effective_fixed.reshape(-1, 3)
    for c, name in enumerate("XYZ"):
        want = int(fixed[:, c].sum())
        got = len(_ids(_block(text, f"*NSET, NSET=FIX_{name}"))) if want else 0
        assert got == want, name
        assert (f"FIX_{name}, {c + 1}, {c + 1}" in text) == bool(want)
    loads = np.array([[float(t) for t in ln.split(",")] for ln in _block(text, "*CLOAD")])
    resultant = np.zeros(3)
    np.add.at(resultant, loads[:, 1].astype(int) - 1, loads[:, 2])
    # 13 significant digits a number: the resultant to 1e-12 of the largest load
    np.testing.assert_allclose(
        resultant,
        alpha * model.load_resultant,
        rtol=0,
        atol=1e-12 * np.abs(model.loads).max() * alpha * len(loads),
    )
    assert len(_ids(_block(text, "*NSET, NSET=LOADED"))) == int(
        model.loaded_nodes[model.active_nodes].sum()
    )
    assert all(len(ln) <= 132 for ln in text.splitlines())  # CalculiX's line limit


def test_meshio_reads_the_deck_back_as_the_voxel_mesh(tmp_path: Path) -> None:
    model = load(ROOT / "examples" / "box" / "l_bracket.toml").build_model()
    path = write_inp(tmp_path / "m.inp", model, 1.0, "nlgeom")
    mesh = meshio.read(path, file_format="abaqus")
    active = model.active_nodes.reshape(-1)
    coords = model.node_coordinates().reshape(-1, 3)[active]
    # 13 digits of mm-sized numbers
    np.testing.assert_allclose(mesh.points, coords, rtol=0, atol=1e-15)
    number_of = np.full(model.n_nodes, -1)
    number_of[active] = np.arange(int(active.sum()))
    hexes = np.concatenate([c.data for c in mesh.cells if c.type == "hexahedron"])
    np.testing.assert_array_equal(hexes, number_of[model.voxel_nodes()[model.solid.reshape(-1)]])
    # every hexahedron right-handed (C3D8's order: a positive Jacobian)
    p = mesh.points[hexes]
    vol = np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 3] - p[:, 0], p[:, 4] - p[:, 0]))
    assert (vol > 0).all()


@pytest.mark.parametrize(
    "x", [0.0, 1e-3, -2.5e-7, 1.0 / 3.0, -1.7976931348623157e308, 5e-324, -1e-300, 210e9]
)
def test_every_number_fits_calculix_20_characters(x: float) -> None:
    text = number(x)
    assert len(text) <= NUMBER_WIDTH
    assert float(text) == pytest.approx(x, rel=5e-13, abs=0)  # 13 significant digits


def test_bad_values_are_refused(tmp_path: Path) -> None:
    model = load(ROOT / "examples" / "cantilever.toml").build_model()
    for bad in ({"load_factor": 0.0}, {"load_factor": float("nan")}, {"step": "dynamic"}):
        with pytest.raises(InpError):
            deck(model, **({"load_factor": 1.0, "step": "linear"} | bad))
    with pytest.raises(InpError):
        number(float("inf"))
    p = cli(
        "export",
        str(ROOT / "examples" / "cantilever.toml"),
        "-o",
        "m.inp",
        "--load-factor",
        "-2",
        cwd=tmp_path,
    )
    _, err = p.communicate(timeout=600)
    assert (
        p.returncode == 2
        and err.strip().startswith("error:")
        and len(err.strip().splitlines()) == 1
    )
    p = cli(
        "export",
        str(ROOT / "examples" / "cantilever.toml"),
        "-o",
        "m.inp",
        "--step",
        "buckle",
        cwd=tmp_path,
    )
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    text = (tmp_path / "m.inp").read_text()
    assert "*BUCKLE" in text and re.search(r"units m, N, Pa", text)


def test_without_ccx_the_study_says_so_in_one_row(monkeypatch: pytest.MonkeyPatch) -> None:
    from validation import calculix

    monkeypatch.setattr(calculix.shutil, "which", lambda name: None)
    res = calculix.calculix_study("smoke")
    assert len(res.checks) == 1 and res.checks[0].kind == "info" and not res.failed


@pytest.mark.skipif(shutil.which("ccx") is None, reason="CalculiX (ccx) is not installed")
def test_calculix_agrees_with_the_fem_reference(tmp_path: Path) -> None:
    # nine decks and a *BUCKLE one (cantilever linear and at PL^2/EI = 1, 4; the quarter beam solid
    # and with
    # holes, 1x and finite; the padded 0.2 block at 1x and 10 000x): C and the field to 1e-6
    # (validation.calculix.TOL: twice the rounding of ccx's 7 printed digits; measured
    # 2026-12-24: at most 3.3e-7)
    from validation.calculix import calculix_study

    res = calculix_study("smoke", tmp_path)
    assert len(res.checks) == 19 and not res.failed, [c.record() for c in res.failed]
    # a real comparison: the printing's rounding shows
    assert max(c.ours for c in res.checks if c.kind != "info") > 1e-9
    # *BUCKLE on the quarter beam's small design: 1 026x against the judged bifurcation at 960x
    # (measured 2026-12-24: linear buckling ignores the pre-buckling deformation, +7 %); 20 %
    # would still catch a deck whose loads or stiffness were wrong (orders of magnitude)
    b = res.data["buckle"]
    assert b["judged_kind"] == "bifurcation" and b["ccx_factor"] == pytest.approx(
        b["judged_failure"], rel=0.2
    )
