"""The arc-length path's load maximum (fem_reference.arclength._parabolic_max)."""

from __future__ import annotations

import numpy as np
import pytest

from fem_reference.arclength import PathPoint, _parabolic_max


def _path(lfs: list[float], arcs: list[float]) -> list[PathPoint]:
    return [
        PathPoint(i, lf, 0.0, 1, 1, a, None, np.zeros((1, 3)))
        for i, (lf, a) in enumerate(zip(lfs, arcs))
    ]


def test_parabolic_peak_of_a_sampled_parabola() -> None:
    # lambda(s) = 4 - (s - 2)^2 sampled at s = 1, 2.5, 3: the vertex is lambda = 4 at s = 2
    path = _path([0.0, 3.0, 3.75, 3.0], [0.0, 1.0, 1.5, 0.5])
    assert _parabolic_max(path, 2) == pytest.approx(4.0, rel=1e-12)


def test_parabolic_peak_with_a_zero_length_step_is_the_sampled_peak() -> None:
    # two points at the same path length (a branch's first point after its prefix): no parabola
    # through them (this was a LinAlgError inside a certificate); the largest sampled load
    path = _path([0.0, 3.0, 3.5, 3.2], [0.0, 1.0, 0.0, 0.5])
    assert _parabolic_max(path, 2) == 3.5
