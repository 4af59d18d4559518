"""Arc-length continuation of an equilibrium path ``R(x, lambda) = 0``: one path follower.

Both backends follow their equilibrium paths with :func:`follow`: the HMPS energy
(:func:`hmps.arclength.follow_path`) and the Total-Lagrangian FEM
(:func:`fem_reference.arclength.limit_load`).  What the backend supplies is a
:class:`PathProblem` (its residual, the linear solves of a Newton correction, the tangent for the
predictor, the record of a converged point) and one stop test ``stop(path) -> reason or None``.
The method:

* **predictor**: along the tangent ``t = K_t^-1 q`` (the displacement per unit load factor) at
  the last point, with Feng's sign rule (the new step continues in the direction of the last
  one, so the path passes limit points, where the load factor's increment changes sign); the
  displacement part of the step has length ``step``;
* **corrector**: Newton on ``(x, lambda)`` with the arc-length constraint closing the bordered
  system (each iteration the two solves ``a`` for the residual and ``b`` for the loads, the
  correction ``a + d lambda b``); the constraint is one of two (:class:`NormalPlane`: Riks-Wempner,
  the correction normal to the predictor; :class:`Cylinder`: Crisfield, the increment's
  displacement norm held at ``step``);
* **step control**: the step scales with the corrector's iterations,
  ``step *= sqrt(target / n)`` within ``[0.5, 2]`` (:func:`adapt_step`), and is halved when
  the corrector fails or the constraint rejects the step;
* **the limit point**: the peak of the load factor along the path, the vertex of the parabola
  through three path points (:func:`parabola_peak`); optionally (``refine_peak``) located by
  going back to the point before a passed peak with steps a quarter as long until two
  consecutive points bracket it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

log = logging.getLogger(__name__)

#: Bounds of one step-size change: at most doubled after an easy step, at most halved after a
#: hard one (Crisfield's rule, bounded so that one corrector count cannot swing the step).
STEP_GROWTH = 2.0
STEP_SHRINK = 0.5
#: A failed step is retried at half the length (the usual bisection of the arc length: the
#: corrector's basin shrinks with the step, and twenty cuts reach a millionth).
CUT = 0.5
#: A passed peak is searched back with steps a quarter as long (two halvings at once: the
#: bracket closes in few steps and the parabola's three points end up close around the peak).
REFINE = 0.25
#: Smallest normaliser (a length [m], a force [N]): guards a division by the length of a zero
#: step or by a zero load, and changes no normaliser of any physical size.
TINY = 1e-300


@dataclass
class PathPoint:
    """One converged point of an equilibrium path.

    The fields are the union of what the backends record; those a backend does not compute keep
    their defaults.

    Attributes
    ----------
    step : int
        Index of the step that reached the point (FEM; 0 at the start).
    load_factor : float
        ``lambda``, the multiple of the loads [-].
    load_point_displacement : float
        ``q . u / sum |q|`` [m], along the load (FEM).
    iterations : int
        Corrector iterations of the step (0 at the start).
    det_sign : int
        Sign of ``det K_t`` (FEM; 0 where not computed).
    arc_length : float
        The step's arc length, the displacement norm of its increment [m].
    negative_eigenvalues : int or None
        Negative pivots of the tangent's LU factors (FEM).
    loaded_u : ndarray or None
        (n_loaded, 3) displacement of the loaded nodes [m] (FEM).
    u : ndarray or None
        (n,) free-DOF state [m] (always in HMPS, with ``keep_states`` in FEM); also ``x``.
    s : float
        Path length from the start, the sum of the increments' norms [m] (HMPS).
    lowest : float or None
        Lowest eigenvalue of the tangent pencil, where computed (HMPS) [-].
    overlap : float or None
        ``|phi . q| / (|phi| |q|)`` of its mode ``phi`` [-].
    """

    step: int = 0
    load_factor: float = 0.0
    load_point_displacement: float = 0.0
    iterations: int = 0
    det_sign: int = 0
    arc_length: float = 0.0
    negative_eigenvalues: int | None = None
    loaded_u: np.ndarray | None = field(default=None, repr=False)
    u: np.ndarray | None = field(default=None, repr=False)
    s: float = 0.0
    lowest: float | None = None
    overlap: float | None = None

    @property
    def x(self) -> np.ndarray | None:
        """The free-DOF state ``u`` [m] (the HMPS name)."""
        return self.u


#: ``stop(path) -> reason or None``, asked after every converged point (the path ends with it):
#: a reason (e.g. ``"bifurcation"``) ends the path.
Stop = Callable[[list[PathPoint]], "str | None"]


class SingularTangent(Exception):
    """The tangent at a corrector iterate cannot be solved with: the step fails."""


class PathProblem(Protocol):
    """What :func:`follow` asks of a backend's equilibrium equations."""

    #: ``|q|`` [N]: the residual is measured relative to ``|lambda| |q|``.
    load_norm: float

    def residual(self, x: np.ndarray, lam: float) -> np.ndarray:
        """Out-of-balance force at the state ``x`` [m] (n,) and load factor ``lam`` [N], (n,)."""

    def corrections(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(a, b)``, (n,) each, about the last ``residual`` state: the Newton correction of
        ``r`` at fixed load [m] and the displacement per unit load-factor increase [m]; may raise
        :class:`SingularTangent`."""

    def tangent(self, x: np.ndarray, lam: float) -> np.ndarray:
        """The predictor's tangent ``dx / dlambda`` [m] (n,) at the path's last point ``(x, lam)``;
        asked once at the start of every step, retried ones included."""

    def record(
        self, x: np.ndarray, lam: float, iterations: int, step: float, path: list[PathPoint]
    ) -> PathPoint:
        """The point a converged step reached (``path`` is the path before it)."""


class Constraint(Protocol):
    """The arc-length constraint: the predictor and the corrector's load-factor update."""

    def predict(self, x: np.ndarray, lam: float, t: np.ndarray, step: float) -> None:
        """Start a step of arc length ``step`` [m] from ``(x, lam)`` along the tangent ``t``."""

    def trial(self) -> tuple[np.ndarray, float]:
        """The current iterate ``(x [m], lambda)``."""

    def update(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Apply one correction (see :meth:`PathProblem.corrections`); False if none exists."""

    def accept(self) -> bool:
        """Whether the converged iterate is a step forward (if so it becomes the last step)."""

    def retreat(self, path: list[PathPoint]) -> None:
        """The path went back to ``path[-1]``: its last step sets the direction again."""


def _direction_of(path: list[PathPoint]) -> np.ndarray | None:
    """The last step's displacement ``path[-1].u - path[-2].u`` [m], None if there is none."""
    if len(path) < 2:
        return None
    return path[-1].u - path[-2].u


class NormalPlane:
    """Riks-Wempner: the corrections stay in the hyperplane normal to the predictor's displacement.

    Parameters
    ----------
    direction : ndarray, shape (n,)
        Unit displacement direction [-] the first step must continue (the start's tangent).
    """

    def __init__(self, direction: np.ndarray) -> None:
        self.direction = direction

    def predict(self, x: np.ndarray, lam: float, t: np.ndarray, step: float) -> None:
        """Step ``(t, 1) step / |t|`` (its displacement part of length ``step``), signed forward."""
        tn = float(np.linalg.norm(t))
        sign = 1.0 if float(t @ self.direction) >= 0.0 else -1.0
        self.base = x
        self.dx = sign * step * t / tn
        self.x = x + self.dx
        self.lam = lam + sign * step / tn

    def trial(self) -> tuple[np.ndarray, float]:
        """The iterate."""
        return self.x, self.lam

    def update(self, a: np.ndarray, b: np.ndarray) -> bool:
        """``x += a + d b``, ``d`` keeping the correction normal to the predictor."""
        dlam = -float(self.dx @ a) / float(self.dx @ b)
        self.x = self.x + a + dlam * b
        self.lam = self.lam + dlam
        return True

    def accept(self) -> bool:
        """Always forward (the hyperplane cannot turn back); the step's unit direction is kept."""
        self.direction = _unit(self.x - self.base)
        return True

    def retreat(self, path: list[PathPoint]) -> None:
        """The direction of the path's last step, if it has one."""
        d = _direction_of(path)
        if d is not None:
            self.direction = _unit(d)


class Cylinder:
    """Crisfield: the increment's displacement norm is the arc length, ``|Delta u| = step``.

    The corrector's load-factor update is the root of the constraint's quadratic whose new
    increment makes the smaller angle with the old one.  A converged increment that points
    backwards (``Delta u . Delta u_prev < 0``) is rejected: near a bifurcation the tangent is
    nearly singular and the corrector can converge onto the path already traced.

    Parameters
    ----------
    first_direction : ndarray, shape (n,), optional
        Unit direction [-] of the first step, at a fixed load factor (a branch switch); default:
        along the tangent, increasing the load.
    """

    def __init__(self, first_direction: np.ndarray | None = None) -> None:
        self.first = first_direction
        self.previous: np.ndarray | None = None
        #: ``|phi . Du| / |Du|`` of a first step along ``first_direction``, once accepted.
        self.alignment: float | None = None

    def predict(self, x: np.ndarray, lam: float, t: np.ndarray, step: float) -> None:
        """``Delta lambda = s step / |t|`` with ``s`` the sign of ``Delta u_prev . t`` (Feng)."""
        self.u, self.lam, self.dl = x, lam, step
        if self.first is not None and self.previous is None:  # along the mode, load fixed
            self.dlam = 0.0
            self.du = step * self.first
        else:
            s = 1.0 if self.previous is None else math.copysign(1.0, float(self.previous @ t))
            self.dlam = s * step / float(np.linalg.norm(t))
            self.du = self.dlam * t

    def trial(self) -> tuple[np.ndarray, float]:
        """The iterate ``(u + Delta u, lambda + Delta lambda)``."""
        return self.u + self.du, self.lam + self.dlam

    def update(self, a: np.ndarray, b: np.ndarray) -> bool:
        """The root of ``|Du + a + d b|^2 = step^2`` turning the increment least; False if none."""
        du, dl = self.du, self.dl
        qa = float(b @ b)
        qb = 2.0 * float(b @ (du + a))
        qc = float((du + a) @ (du + a)) - dl * dl
        disc = qb * qb - 4.0 * qa * qc
        if disc < 0.0:
            return False
        roots = ((-qb + math.sqrt(disc)) / (2 * qa), (-qb - math.sqrt(disc)) / (2 * qa))
        cand = [du + a + d * b for d in roots]
        # the smaller angle with the old increment
        k = int(np.argmax([float(cv @ du) for cv in cand]))
        self.du = cand[k]
        self.dlam += roots[k]
        return True

    def accept(self) -> bool:
        """False for an increment pointing back along the path; else it becomes the last one."""
        if self.previous is not None and float(self.du @ self.previous) < 0.0:
            log.info(
                "an arc-length step from load factor %.6g converged backwards along the path",
                self.lam,
            )
            return False
        if self.first is not None and self.previous is None:
            self.alignment = abs(float(self.first @ self.du)) / float(np.linalg.norm(self.du))
        self.previous = self.du
        return True

    def retreat(self, path: list[PathPoint]) -> None:
        """The path's last step becomes the previous increment."""
        d = _direction_of(path)
        if d is not None:
            self.previous = d


def _unit(v: np.ndarray) -> np.ndarray:
    """``v / |v|`` (a zero ``v`` stays zero)."""
    return v / max(float(np.linalg.norm(v)), TINY)


@dataclass
class ArcLengthControl:
    """How :func:`follow` corrects and sizes its steps.

    Attributes
    ----------
    tol : float
        Relative residual ``|R| / (|lambda| |q|)`` at which the corrector has converged [-].
    max_iterations : int
        Corrector iterations before a step fails.
    target_iterations : int
        Corrector iterations the step control aims at.
    max_points : int
        Most points of the path, its start included.
    max_cuts : int or None
        Consecutive step halvings before the path gives up (None: no limit).
    min_step : float
        The path gives up when a halved step falls below this [m].
    refine_peak : float or None
        With a value, a passed peak of the load factor is searched back with quarter steps until
        two consecutive points bracket it to this relative load-factor tolerance [-], and the
        path ends there ("limit"); None: the path runs through it.
    """

    tol: float
    max_iterations: int
    target_iterations: int
    max_points: int
    max_cuts: int | None = None
    min_step: float = 0.0
    refine_peak: float | None = None


@dataclass
class Trace:
    """The path :func:`follow` traced and why it ended.

    Attributes
    ----------
    path : list of PathPoint
    reason : str
        The stop test's reason, ``"limit"`` (a refined peak), ``"failed"`` (no step converged
        within ``max_cuts`` / ``min_step``) or ``"max points"``.
    peak : float or None
        The refined peak's load factor (with ``refine_peak``).
    corrector_iterations : int
        Over all steps, failed ones included.
    """

    path: list[PathPoint]
    reason: str
    peak: float | None = None
    corrector_iterations: int = 0


def adapt_step(step: float, iterations: int, target: int) -> float:
    """The next step after one that took ``iterations`` corrector iterations [m].

    ``step * sqrt(target / iterations)`` (Crisfield), within ``[STEP_SHRINK, STEP_GROWTH] step``.
    """
    return step * min(STEP_GROWTH, max(STEP_SHRINK, math.sqrt(target / max(iterations, 1))))


def parabola_peak(x: np.ndarray, y: np.ndarray) -> float:
    """The maximum of the parabola through three points ``(x, y)`` of a path.

    Parameters
    ----------
    x : ndarray, shape (3,)
        Path length of the points [m], increasing (best conditioned with ``x[0] = 0``).
    y : ndarray, shape (3,)
        Their load factors [-].

    Returns
    -------
    float
        The vertex of the parabola, at least the largest ``y``; the largest ``y`` if the
        parabola opens upwards or two points share a path length (a zero-length step, e.g.
        where a bifurcated branch's prefix meets its first step: no parabola through them).
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if not np.all(np.diff(x) > 0.0):
        return float(y.max())
    A = np.vstack([x**2, x, np.ones(3)]).T
    a, b, c = np.linalg.solve(A, y)
    if a >= 0:
        return float(y.max())
    xm = -b / (2 * a)
    return float(max(y.max(), a * xm * xm + b * xm + c))


def correct(
    problem: PathProblem, constraint: Constraint, control: ArcLengthControl
) -> tuple[bool, int]:
    """Newton iterations on the constrained step from the constraint's predictor.

    Returns
    -------
    converged : bool
    iterations : int
        Residual evaluations, the last one included.
    """
    its = 0
    for its in range(1, control.max_iterations + 1):
        x, lam = constraint.trial()
        r = problem.residual(x, lam)
        res = float(np.linalg.norm(r)) / max(abs(lam) * problem.load_norm, TINY)
        if not math.isfinite(res):
            return False, its
        if res <= control.tol:
            return True, its
        try:
            a, b = problem.corrections(r)
        except SingularTangent:
            return False, its
        if not constraint.update(a, b):
            return False, its
    return False, its


def follow(
    problem: PathProblem,
    constraint: Constraint,
    path: list[PathPoint],
    x: np.ndarray,
    lam: float,
    step: float,
    stop: Stop,
    control: ArcLengthControl,
) -> Trace:
    """Follow the equilibrium path from its last point ``(x, lam)`` until ``stop`` ends it.

    Parameters
    ----------
    problem : PathProblem
        The backend's equations.
    constraint : Constraint
        :class:`NormalPlane` or :class:`Cylinder`.
    path : list of PathPoint
        The path so far (at least its start, the point ``(x, lam)``); not modified.
    x : ndarray, shape (n,)
        The state of its last point [m].
    lam : float
        Its load factor [-].
    step : float
        First arc length [m].
    stop : Stop
        Asked after every converged point.
    control : ArcLengthControl

    Returns
    -------
    Trace
    """
    path = list(path)
    cuts, total, refining = 0, 0, False
    while len(path) < control.max_points:
        constraint.predict(x, lam, problem.tangent(x, lam), step)
        ok, its = correct(problem, constraint, control)
        total += its
        if not (ok and constraint.accept()):
            cuts += 1
            step *= CUT
            log.info(
                "an arc-length step from load factor %.6g failed; step halved to %.3g", lam, step
            )
            if _give_up(control, cuts, step):
                log.warning("arc length stopped at load factor %.6g after %d cuts", lam, cuts)
                return Trace(path, "failed", None, total)
            continue
        cuts = 0
        xn, lam_n = constraint.trial()
        path.append(problem.record(xn, lam_n, its, step, path))
        x, lam = xn, lam_n
        log.debug("arc length: load factor %.6g, %d corrector iterations", lam, its)
        reason = stop(path)
        if reason is not None:
            return Trace(path, reason, None, total)
        tol = control.refine_peak
        if tol is not None and lam < path[-2].load_factor:  # past a peak of the load factor
            top = path[-2].load_factor
            if refining and len(path) >= 3 and top - lam <= tol * top:
                return Trace(path, "limit", _last_peak(path), total)
            path.pop()  # back to the point before the peak, with shorter steps
            x, lam = path[-1].u, path[-1].load_factor
            constraint.retreat(path)
            step *= REFINE
            refining = True
            continue
        if not refining:
            step = adapt_step(step, its, control.target_iterations)
    return Trace(path, "max points", None, total)


def _give_up(control: ArcLengthControl, cuts: int, step: float) -> bool:
    """Whether ``cuts`` consecutive halvings down to ``step`` [m] end the path."""
    too_many = control.max_cuts is not None and cuts > control.max_cuts
    return too_many or step < control.min_step


def _last_peak(path: list[PathPoint]) -> float:
    """The parabola peak through the path's last three points (path length from the first)."""
    s = np.array([p.s for p in path[-3:]])
    return parabola_peak(s - s[0], np.array([p.load_factor for p in path[-3:]]))
