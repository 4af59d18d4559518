"""The shared arc-length method (numerics.continuation) on its own, against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from numerics.continuation import (
    ArcLengthControl,
    Cylinder,
    NormalPlane,
    PathPoint,
    SingularTangent,
    adapt_step,
    follow,
    parabola_peak,
)

# the shallow von Mises truss: two bars of axial stiffness EA [N], half-span A and rise H [m],
# the apex loaded downwards by lambda x 1 N; with the shallow (Green) strain of the bars the
# apex deflection w carries P(w) = EA / A^3 w (2H - w)(H - w), which peaks at
# w = H (1 - 1/sqrt(3)) with P_max = 2 EA H^3 / (3 sqrt(3) A^3) (dP/dw = 0)
EA, A, H = 1000.0, 1.0, 0.1
P_MAX = 2.0 * EA * H**3 / (3.0 * math.sqrt(3.0) * A**3)


class _Truss:
    """The truss's one DOF as a :class:`numerics.continuation.PathProblem`."""

    load_norm = 1.0

    def __init__(self) -> None:
        self.w = 0.0

    @staticmethod
    def force(w: float) -> float:
        return EA / A**3 * w * (2 * H - w) * (H - w)

    def stiffness(self) -> float:
        w = self.w
        return EA / A**3 * (2 * H * H - 6 * H * w + 3 * w * w)

    def residual(self, x: np.ndarray, lam: float) -> np.ndarray:
        self.w = float(x[0])
        return np.array([self.force(self.w) - lam])

    def corrections(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = self.stiffness()
        if k == 0.0:
            raise SingularTangent("the tangent vanishes")
        return -r / k, np.array([1.0 / k])

    def tangent(self, x: np.ndarray, lam: float) -> np.ndarray:
        self.residual(x, lam)
        return np.array([1.0 / self.stiffness()])

    def record(
        self, x: np.ndarray, lam: float, iterations: int, step: float, path: list[PathPoint]
    ) -> PathPoint:
        s = path[-1].s + float(np.linalg.norm(x - path[-1].u))
        return PathPoint(
            path[-1].step + 1, lam, iterations=iterations, arc_length=step, u=x.copy(), s=s
        )


def _start() -> tuple[_Truss, list[PathPoint], np.ndarray]:
    x0 = np.zeros(1)
    return _Truss(), [PathPoint(0, 0.0, u=x0.copy())], x0


def _passed_peak(path: list[PathPoint]) -> str | None:
    return (
        "past the peak" if len(path) >= 3 and path[-1].load_factor < path[-2].load_factor else None
    )


def test_normal_plane_refines_the_closed_form_limit_point_of_a_von_mises_truss() -> None:
    truss, path, x0 = _start()
    control = ArcLengthControl(
        tol=1e-10,
        max_iterations=12,
        target_iterations=4,
        max_points=200,
        min_step=1e-9,
        refine_peak=1e-3,
    )
    trace = follow(truss, NormalPlane(np.ones(1)), path, x0, 0.0, 0.005, lambda p: None, control)
    assert trace.reason == "limit"
    # the peak is bracketed to 1e-3 (refine_peak) and read off the parabola through the last
    # three points, which errs by the cube of their spacing (measured 8e-7 here); 1e-5 leaves
    # a margin of 10 over the measurement and is still 100 times tighter than the bracket
    assert trace.peak == pytest.approx(P_MAX, rel=1e-5)
    # every point is on the closed-form path, to the corrector's tolerance
    assert all(abs(truss.force(p.u[0]) - p.load_factor) <= 1e-9 * P_MAX for p in trace.path)


def test_cylinder_passes_the_limit_point_and_the_parabola_finds_it() -> None:
    truss, path, x0 = _start()
    # the corrector takes 2 iterations here: a target of 2 holds the step at 2 mm, a fiftieth of
    # the rise (a larger target grows it 30 % a step and the peak is sampled coarsely)
    control = ArcLengthControl(
        tol=1e-10, max_iterations=15, target_iterations=2, max_points=200, max_cuts=8
    )
    trace = follow(truss, Cylinder(), path, x0, 0.0, 0.002, _passed_peak, control)
    assert trace.reason == "past the peak"
    lf = [p.load_factor for p in trace.path]
    k = int(np.argmax(lf))
    assert k == len(lf) - 2 and truss.force(trace.path[-1].u[0]) == pytest.approx(lf[-1], rel=1e-9)
    s = np.array([p.s for p in trace.path[k - 1 : k + 2]])
    peak = parabola_peak(s - s[0], np.array(lf[k - 1 : k + 2]))
    # without refinement the three points are a full step apart: the parabola's error, cubic in
    # the step, is measured 3e-6 (the highest sample alone errs by 3e-5); 1e-4 leaves a margin
    assert lf[k] <= peak and peak == pytest.approx(P_MAX, rel=1e-4)


def test_the_parabola_peak_recovers_a_parabola() -> None:
    # integer data: the 3 x 3 solve and the vertex are exact in floating point
    x = np.array([0.0, 1.0, 2.0])
    assert parabola_peak(x, -((x - 1.0) ** 2) + 4.0) == 4.0
    # a general parabola: only the solve's rounding remains (a few ulps of a condition ~10)
    x = np.array([0.0, 0.25, 0.7])
    assert parabola_peak(x, -2.0 * (x - 0.3) ** 2 + 5.0) == pytest.approx(5.0, rel=1e-14)
    # no maximum (opening upwards, a straight line) or no parabola (a repeated path length):
    # the largest sample
    assert parabola_peak(x, (x - 0.3) ** 2) == pytest.approx(0.16)
    assert parabola_peak(x, 2.0 * x) == 1.4
    assert parabola_peak(np.array([0.0, 1.0, 1.0]), np.array([1.0, 3.0, 2.0])) == 3.0


def test_step_control_and_giving_up() -> None:
    assert (
        adapt_step(1.0, 5, 5) == 1.0
        and adapt_step(1.0, 1, 16) == 2.0
        and adapt_step(1.0, 100, 4) == 0.5
    )
    truss, path, x0 = _start()
    # a corrector that cannot converge (tolerance zero, one iteration): the step is halved
    # max_cuts times, then the path gives up where it started
    control = ArcLengthControl(
        tol=0.0, max_iterations=1, target_iterations=4, max_points=10, max_cuts=3
    )
    trace = follow(truss, Cylinder(), path, x0, 0.0, 0.005, lambda p: None, control)
    assert trace.reason == "failed" and len(trace.path) == 1 and trace.corrector_iterations == 4
