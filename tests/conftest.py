"""Shared test helpers."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from voxel import DESIGN, STEEL, VoxelModel


def model_from_solid(solid: np.ndarray, l0: float = 1e-3) -> VoxelModel:
    """A valid model around any non-empty solid mask: every node's x clamped, 1 N in -y on the
    first active node. For tests that need geometry only."""
    solid = np.asarray(solid, dtype=bool)
    nshape = tuple(n + 1 for n in solid.shape)
    fixed = np.zeros(nshape + (3,), dtype=bool)
    fixed[..., 0] = True
    loads = np.zeros(nshape + (3,))
    a, b, c = np.argwhere(solid)[0]
    loads[a, b, c, 1] = -1.0
    return VoxelModel(
        solid=solid,
        kind=np.full(solid.shape, DESIGN, dtype=np.int8),
        l0=l0,
        material=STEEL,
        fixed=fixed,
        loads=loads,
    )


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


ROOT = Path(__file__).resolve().parents[1]


def cli(*args: str, cwd: Path) -> subprocess.Popen:
    """``hmps-topopt ARGS`` in a subprocess (the checkout's code), output captured."""
    return subprocess.Popen(
        [sys.executable, "-m", "optimize.cli", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ | {"PYTHONPATH": str(ROOT)},
    )


def kill_and_resume(
    run_args: list[str], folder: str, after: int, cwd: Path, timeout: float = 300
) -> subprocess.Popen:
    """Start ``hmps-topopt run ARGS -o folder``, SIGKILL it once ``after`` history rows are
    written, then ``resume`` it to the end; returns the finished resume process."""
    victim = cli("run", *run_args, "-o", folder, cwd=cwd)
    hist = cwd / folder / "history.csv"
    deadline = time.time() + timeout
    while time.time() < deadline:
        if hist.exists() and len(hist.read_text().splitlines()) - 1 >= after:
            break
        time.sleep(0.01)
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=300)
    resumed = cli("resume", folder, cwd=cwd)
    resumed.communicate(timeout=2 * timeout)
    return resumed
