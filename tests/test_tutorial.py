"""The tutorial's path (docs/tutorial.md), every step as a user runs it: the demo, the sweep, and
the result the tutorial shows, its best design certified by HMPS *and* FEM-TL."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TUTORIAL = ROOT / "examples" / "tutorial"


def run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "optimize.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=1200,
    )


def test_the_tutorial_beam_is_certified_under_finite_deformation(tmp_path: Path) -> None:
    top = run("run", str(TUTORIAL / "beam_top.toml"), "-o", "top", cwd=tmp_path)
    assert top.returncode == 0, top.stderr
    fd = run(
        "run",
        str(TUTORIAL / "beam_finite.toml"),
        "-o",
        "fd",
        "--from",
        "top/best.npz",
        cwd=tmp_path,
    )
    assert fd.returncode == 0, fd.stderr
    cert = json.loads((tmp_path / "fd" / "certificate.json").read_text())
    # the other backend's verdict: FEM-TL's arc length finds no bifurcation or limit below the
    # design load (measured 1.078 of it), and HMPS's imperfect ramp no snap (1.047)
    assert cert["carries"] and cert["margin_fem"] >= 1.0 and cert["margin_hmps"] >= 1.0, cert[
        "verdict"
    ]


def test_the_tutorial_block_is_certified_in_3d(tmp_path: Path) -> None:
    p = run("run", str(TUTORIAL / "block.toml"), "-o", "block", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    cert = json.loads((tmp_path / "block" / "certificate.json").read_text())
    assert cert["carries"] and cert["margin_fem"] >= 1.0 and cert["margin_hmps"] >= 1.0, cert[
        "verdict"
    ]
    hist = (tmp_path / "block" / "history.csv").read_text().splitlines()
    assert any(",target," in row for row in hist[1:])  # the 5 % target volume was reached


def _best_compliance(folder: Path) -> float:
    from optimize import runfolder as rf

    rows = [
        r
        for r in rf.read_history(folder / "history.csv")
        if r["at_target"] == "True" and r["converged"] == "True"
    ]
    return min(float(r["compliance_J"]) for r in rows)


def test_the_tutorial_demo_and_sweep_steps(tmp_path: Path) -> None:
    # step 1: the demo as a file writes what the tutorial names (report.md first, the pictures)
    demo = run("run", str(ROOT / "examples" / "demo.toml"), "-o", "demo", cwd=tmp_path)
    assert demo.returncode == 0, demo.stderr
    for name in ("report.md", "best.png", "history.png", "best.npz", "best.stl"):
        assert (tmp_path / "demo" / name).is_file(), name
    # step 4: the sweep's four points; its (V_r 0.2, r_b 3) point is the demo's own settings, so
    # its best design's compliance is the demo's to round-off (the same deterministic run in
    # another process: 1e-12 leaves room for nothing but the last digits of a sum)
    sweep = run("sweep", str(ROOT / "examples" / "sweep.toml"), "-o", "sweep", cwd=tmp_path)
    assert sweep.returncode == 0, sweep.stderr
    assert (tmp_path / "sweep" / "summary.md").is_file()
    from voxel.config import load

    points = [p.parent for p in (tmp_path / "sweep" / "points").glob("*/config.resolved.toml")]
    assert len(points) == 4 and all((p / "best.npz").is_file() for p in points)
    same = [
        p
        for p in points
        if (lambda o: (o.volume_ratio, o.filter_radius) == (0.2, 3.0))(
            load(p / "config.resolved.toml").optimizer
        )
    ]
    assert len(same) == 1
    assert _best_compliance(same[0]) == pytest.approx(
        _best_compliance(tmp_path / "demo"), rel=1e-12
    )
