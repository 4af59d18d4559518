"""The command line: outputs and exit codes, as a user sees them (real subprocesses)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import meshio
import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "optimize.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_show_clamped_beam() -> None:
    p = run("show", "examples/clamped_beam.toml")
    assert p.returncode == 0, p.stderr
    assert "184 x 60 x 2 = 22 080" in p.stdout
    assert "load resultant      (0, -15, 0) N" in p.stdout
    assert "clamped components  x 1 098, y 1 098, z 33 855" in p.stdout


def test_show_corner_block_and_demo() -> None:
    p = run("show", "examples/corner_block.toml")
    assert (
        p.returncode == 0 and "94 x 30 x 94 = 265 080" in p.stdout and "(0, -25, 0) N" in p.stdout
    )
    demo = run("show")
    assert (
        demo.returncode == 0
        and "46 x 15 x 2 = 1 380" in demo.stdout
        and "<built-in demo>" in demo.stdout
    )


def _one_line_error(p: subprocess.CompletedProcess) -> str:
    assert p.returncode == 2
    assert p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), p.stderr
    assert "Traceback" not in p.stderr
    return lines[0]


def test_missing_config_exits_2_with_one_line(tmp_path: Path) -> None:
    line = _one_line_error(run("show", "missing.toml", cwd=tmp_path))
    assert "missing.toml: no such configuration file" in line


def test_negative_modulus_exits_2_with_one_line(tmp_path: Path) -> None:
    cfg = tmp_path / "e.toml"
    cfg.write_text('[model]\nproblem = "clamped_beam"\n[material]\nE = -1\n')
    line = _one_line_error(run("show", str(cfg)))
    assert "[material] E: must be a number in (0, inf), got -1" in line


def test_invalid_toml_exits_2_with_one_line(tmp_path: Path) -> None:
    cfg = tmp_path / "t.toml"
    cfg.write_text("[model\n")
    assert "not valid TOML" in _one_line_error(run("show", str(cfg)))


def test_export_vtu_and_stl(tmp_path: Path) -> None:
    vtu, stl = tmp_path / "beam.vtu", tmp_path / "beam.stl"
    assert run("export", "examples/cantilever.toml", "-o", str(vtu)).returncode == 0
    assert meshio.read(vtu).cells_dict["hexahedron"].shape == (352, 8)
    p = run("export", "-o", str(stl), "--stl-unit", "mm")
    assert p.returncode == 0 and stl.stat().st_size == 84 + 50 * int.from_bytes(
        stl.read_bytes()[80:84], "little"
    )


def test_export_bad_extension_and_bad_design(tmp_path: Path) -> None:
    assert "must end in .vtu, .stl or .inp" in _one_line_error(
        run("export", "-o", str(tmp_path / "x.obj"))
    )
    bad = tmp_path / "d.npz"
    bad.write_bytes(b"junk")
    assert "not a design file" in _one_line_error(run("show", "--design", str(bad)))


def test_usage_errors_exit_2() -> None:
    assert run().returncode == 2  # no subcommand
    assert run("frobnicate").returncode == 2


def test_console_scripts_are_declared() -> None:
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"hmps-topopt": "optimize.cli:main", "hmps-validate": "validation.cli:main"}


@pytest.mark.parametrize("flag", ["--version", "--help"])
def test_version_and_help(flag: str) -> None:
    p = run(flag)
    assert p.returncode == 0 and "hmps-topopt" in p.stdout


def test_analyze_prints_results_and_writes_vtu(tmp_path: Path) -> None:
    out = tmp_path / "demo.vtu"
    p = run("analyze", "--load-factor", "2", "-o", str(out))
    assert p.returncode == 0, p.stderr
    for label in (
        "compliance C",
        "strain energy U",
        "max displacement",
        "steps",
        "converged",
        "seconds",
    ):
        assert label in p.stdout
    assert "converged         True" in p.stdout
    mesh = meshio.read(out)
    assert mesh.point_data["displacement"][:, 1].min() < 0.0  # the beam sags under the -y load


def test_analyze_with_the_fem_backend() -> None:
    p = run("analyze", "examples/cantilever.toml")  # [solver] backend = "fem-linear"
    assert p.returncode == 0, p.stderr
    assert "direct solve of" in p.stdout and "converged         True" in p.stdout


def test_analyze_user_errors(tmp_path: Path) -> None:
    assert "--load-factor must be > 0" in _one_line_error(run("analyze", "--load-factor", "-1"))
    assert "must end in .vtu" in _one_line_error(run("analyze", "-o", str(tmp_path / "x.txt")))
    assert "unknown backend 'ansys'" in _one_line_error(run("analyze", "--backend", "ansys"))


@pytest.mark.parametrize("cap", ["max_steps = 3", 'relaxation = "fire"\nmax_steps = 20'])
def test_analyze_flags_a_non_converged_solve(tmp_path: Path, cap: str) -> None:
    cfg = tmp_path / "cap.toml"
    cfg.write_text('[model]\nproblem = "clamped_beam"\nscale = 0.25\n[solver.hmps]\n' + cap + "\n")
    p = run("analyze", str(cfg))
    assert p.returncode == 1 and "converged         False" in p.stdout


def test_analyze_reports_the_energy_balance_of_a_linear_hmps_solve() -> None:
    """The demo at 1x is in HMPS's linear range (strains ~1e-7): there the compliance is twice the
    stored energy, U + U_art (Clapeyron), which ``analyze`` prints as its two parts."""
    p = run("analyze")
    assert p.returncode == 0, p.stderr
    labels = {"C": "compliance C", "U": "strain energy U", "A": "HMPS U_art"}
    # each row: "<label>  <value> J ..."
    vals = {
        k: float(line[len(label) :].split()[0])
        for line in p.stdout.splitlines()
        for k, label in labels.items()
        if line.startswith(label)
    }
    # tolerance 1e-4: the relation is exact for a quadratic energy at equilibrium; Newton's
    # residual tolerance (1e-4) perturbs it to second order, and the geometric nonlinearity at
    # strains of 1e-7 by ~1e-7 (measured: 5e-6)
    assert vals["C"] == pytest.approx(2.0 * (vals["U"] + vals["A"]), rel=1e-4)
    assert (
        "(elastic; without HMPS's artificial energy U_art)" in p.stdout
        and "residual, residual" not in p.stdout
    )
