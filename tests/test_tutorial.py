"""The tutorial's path (docs/tutorial.md), steps 2 and 3, as a user runs it: each run ends with
the result the tutorial shows, its best design certified by HMPS *and* FEM-TL."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TUTORIAL = ROOT / "examples" / "tutorial"


def run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "optimize.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=1200)


def test_the_tutorial_beam_is_certified_under_finite_deformation(tmp_path: Path) -> None:
    top = run("run", str(TUTORIAL / "beam_top.toml"), "-o", "top", cwd=tmp_path)
    assert top.returncode == 0, top.stderr
    fd = run("run", str(TUTORIAL / "beam_finite.toml"), "-o", "fd", "--from", "top/best.npz", cwd=tmp_path)
    assert fd.returncode == 0, fd.stderr
    cert = json.loads((tmp_path / "fd" / "certificate.json").read_text())
    # the other backend's verdict: FEM-TL's arc length finds no bifurcation or limit below the
    # design load (measured 1.078 of it), and HMPS's imperfect ramp no snap (1.047)
    assert cert["carries"] and cert["margin_fem"] >= 1.0 and cert["margin_hmps"] >= 1.0, cert["verdict"]


def test_the_tutorial_block_is_certified_in_3d(tmp_path: Path) -> None:
    p = run("run", str(TUTORIAL / "block.toml"), "-o", "block", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    cert = json.loads((tmp_path / "block" / "certificate.json").read_text())
    assert cert["carries"] and cert["margin_fem"] >= 1.0 and cert["margin_hmps"] >= 1.0, cert["verdict"]
    hist = (tmp_path / "block" / "history.csv").read_text().splitlines()
    assert any(",target," in row for row in hist[1:])  # the 5 % target volume was reached
