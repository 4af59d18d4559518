"""Shared test helpers."""

from __future__ import annotations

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
