"""Path following on the HMPS energy: arc length through limit points, bifurcations flagged.

The equilibrium path ``f_int(u) + lambda q = 0`` (``q`` the model's loads, ``lambda`` the load
factor) is followed by the shared predictor-corrector arc-length method
(:func:`numerics.continuation.follow`) with the Riks-Wempner normal-plane constraint
(:class:`numerics.continuation.NormalPlane`):

* **predictor**: the tangent ``t = K_t^-1 q`` at the last point, step ``(du, dlambda) =
  (t, 1) dl / |t|`` (the displacement part has length ``dl``), its sign kept so that the path
  does not turn back on itself (``du . du_previous > 0``): it passes a limit point, where
  ``dlambda`` changes sign;
* **corrector**: Newton on ``(u, lambda)`` in the hyperplane normal to the predictor, each
  iteration two Krylov solves on the bordered system, ``K_t a = R`` and ``K_t b = q`` (MINRES,
  for ``K_t`` is indefinite past a limit; preconditioned by ``K_0^-1``), ``du = a + dlambda b``
  with ``dlambda`` from the hyperplane;
* **step control**: the arc length grows or shrinks with the corrector's iteration count
  (target :data:`TARGET_ITERATIONS`) and is halved when a corrector fails;
* **a limit point** is where ``lambda`` peaks: once it has been passed, the search goes back
  to the point before it with steps a quarter as long, until two consecutive points bracket the
  peak within :data:`PEAK_TOL`; the peak is the vertex of the parabola through the last three
  points of ``(s, lambda)``;
* **a bifurcation** (a perfectly symmetric model stays on its symmetric branch through it) is
  where the lowest eigenvalue of ``(K_t, K_0)`` changes sign while ``lambda`` still rises:
  flagged, and located by linear interpolation of the eigenvalue; the mode of a bifurcation is
  orthogonal to the loads (:data:`ORTHOGONAL`), a limit point's is not.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse.linalg as sla

from numerics.continuation import ArcLengthControl, NormalPlane, PathPoint, follow

__all__ = ["LimitPointResult", "PathPoint", "follow_path"]

log = logging.getLogger(__name__)

#: Corrector iterations the step control aims at (Crisfield's rule ``dl *= sqrt(target / n)``).
TARGET_ITERATIONS = 4
#: Most corrector iterations before the step is halved.
MAX_CORRECTOR = 12
#: Relative residual of the corrector (``|R| / |lambda q|``): tighter than the static solves'
#: 1e-4 because the peak of lambda is read off the path to 0.1 %.
CORRECTOR_TOL = 1e-6
#: Relative residual of the MINRES solves of the bordered system.
KRYLOV_TOL = 1e-8
#: A critical mode whose overlap with the loads ``|phi . q| / (|phi| |q|)`` is below this is
#: orthogonal to them: an eigenvalue crossing zero with such a mode is a bifurcation (the
#: symmetric path goes on), otherwise it is the limit point itself (the load's own mode).
#: Measured: the quarter beam design's antisymmetric sway 5e-8 to 2e-6 (LOBPCG's mode to its
#: tolerance 1e-4), the arch's symmetric snap mode 0.15-0.16.
ORTHOGONAL = 1e-4
#: Relative load-factor bracket to which a limit point's peak is resolved (the issue's 0.5 %
#: agreement with ramp bisection leaves room for this and the bisection's own 1 %).
PEAK_TOL = 1e-3
#: The path gives up when a halved step falls below this fraction of the first one (twenty
#: halvings): the corrector fails even on a step a millionth as long.
MIN_STEP = 1e-6


@dataclass
class LimitPointResult:
    """What :func:`follow_path` found.

    Attributes
    ----------
    kind : {"limit", "bifurcation", "none"}
        The first critical point on the path, or none up to ``max_factor`` / ``max_points``.
    load_factor : float or None
        Its load factor.
    bracket : tuple of float or None
        The two path points' load factors either side of it.
    points : list of PathPoint
        The path, in order.
    corrector_iterations : int
    krylov_iterations : int
    """

    kind: str
    load_factor: float | None
    bracket: tuple[float, float] | None
    points: list[PathPoint] = field(default_factory=list)
    corrector_iterations: int = 0
    krylov_iterations: int = 0


def follow_path(
    residual: Callable[[np.ndarray, float], np.ndarray],
    hessian: Callable[[np.ndarray], np.ndarray],
    precondition: Callable[[np.ndarray], np.ndarray],
    q: np.ndarray,
    x0: np.ndarray,
    lambda0: float,
    dl: float,
    max_factor: float,
    lowest: Callable[[], tuple[float, np.ndarray]] | None = None,
    max_points: int = 200,
) -> LimitPointResult:
    """Follow the path from the equilibrium ``(x0, lambda0)`` to its first limit point or
    bifurcation.

    Parameters
    ----------
    residual : callable
        ``residual(x, lam) -> R = f_int(x) + lam q`` [N], shape (n,); the state of the last call
        is the one ``hessian`` and ``lowest`` linearise about.
    hessian : callable
        ``hessian(v) -> K_t v`` about the state of the last ``residual`` call.
    precondition : callable
        ``precondition(r) ~ K_0^-1 r``, symmetric positive definite.
    q : ndarray, shape (n,)
        The loads at ``lambda = 1`` [N].
    x0 : ndarray, shape (n,)
        An equilibrium at ``lambda0`` [m].
    lambda0 : float
    dl : float
        First arc length (displacement norm of a step) [m].
    max_factor : float
        Stop (kind "none") once ``lambda`` exceeds it.
    lowest : callable, optional
        ``lowest() -> (mu, phi)``, the lowest eigenvalue of ``(K_t, K_ref)`` (or ``(K_t, K_0)``:
        the same sign) about the state of the last ``residual`` call and its mode (n,):
        bifurcations are flagged only with it.
    max_points : int
        Most path points.

    Returns
    -------
    LimitPointResult
    """
    energy = _Energy(residual, hessian, precondition, q, lowest)
    energy.residual(x0, lambda0)
    start = PathPoint(load_factor=lambda0, u=x0.copy(), s=0.0)
    start.lowest, start.overlap = energy.eig()
    t = energy.solve(q)
    stop = _Critical(max_factor)
    control = ArcLengthControl(
        CORRECTOR_TOL,
        MAX_CORRECTOR,
        TARGET_ITERATIONS,
        max_points,
        min_step=MIN_STEP * dl,
        refine_peak=PEAK_TOL,
    )
    trace = follow(
        energy, NormalPlane(t / np.linalg.norm(t)), [start], start.u, lambda0, dl, stop, control
    )
    pts, its = trace.path, trace.corrector_iterations
    if trace.reason == "bifurcation":
        crit, bracket = stop.bifurcation
        return LimitPointResult("bifurcation", crit, bracket, pts, its, energy.krylov)
    if trace.reason == "limit":
        peak = trace.peak
        return LimitPointResult("limit", peak, (pts[-2].load_factor, peak), pts, its, energy.krylov)
    return LimitPointResult("none", None, None, pts, its, energy.krylov)


class _Critical:
    """The stop test of :func:`follow_path`: a bifurcation, or ``lambda`` above ``max_factor``.

    Parameters
    ----------
    max_factor : float
        The load factor [-] above which the path ends without a critical point.
    """

    def __init__(self, max_factor: float) -> None:
        self.max_factor = max_factor
        #: ``(load factor, bracket)`` of the bifurcation found.
        self.bifurcation: tuple[float, tuple[float, float]] | None = None

    def __call__(self, path: list[PathPoint]) -> str | None:
        """Why the path ends at its last point, or None (a peak is the path follower's to find)."""
        p0, p = path[-2], path[-1]
        # a bifurcation: the lowest eigenvalue turns negative with a mode orthogonal to the
        # loads (a fold's own mode is the load's; there lambda peaks and the search finds it)
        mu = p.lowest
        if (
            mu is not None
            and p0.lowest is not None
            and p0.lowest > 0.0 > mu
            and p.overlap < ORTHOGONAL
        ):
            lam0, lam1 = p0.load_factor, p.load_factor
            self.bifurcation = (lam0 + p0.lowest / (p0.lowest - mu) * (lam1 - lam0), (lam0, lam1))
            return "bifurcation"
        if not p.load_factor < p0.load_factor and p.load_factor > self.max_factor:
            return "max factor"
        return None


class _Energy:
    """The HMPS equilibrium as :func:`numerics.continuation.follow` sees it: MINRES solves.

    Parameters are those of :func:`follow_path`.
    """

    def __init__(
        self,
        residual: Callable[[np.ndarray, float], np.ndarray],
        hessian: Callable[[np.ndarray], np.ndarray],
        precondition: Callable[[np.ndarray], np.ndarray],
        q: np.ndarray,
        lowest: Callable[[], tuple[float, np.ndarray]] | None,
    ) -> None:
        self.residual = residual
        self.hessian = hessian
        self.precondition = precondition
        self.q = q
        self.lowest = lowest
        self.load_norm = float(np.linalg.norm(q))
        #: Krylov iterations (Hessian products) of all solves so far.
        self.krylov = 0

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """``K_t^-1 rhs`` by preconditioned MINRES about the last ``residual`` state."""
        n = self.q.size
        count = [0]

        def mv(v: np.ndarray) -> np.ndarray:
            count[0] += 1
            return self.hessian(np.ravel(v))

        A = sla.LinearOperator((n, n), matvec=mv, dtype=np.float64)
        M = sla.LinearOperator(
            (n, n), matvec=lambda r: self.precondition(np.ravel(r)), dtype=np.float64
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            x, _ = sla.minres(A, rhs, M=M, rtol=KRYLOV_TOL, maxiter=2000)
        self.krylov += count[0]
        return x

    def eig(self) -> tuple[float | None, float | None]:
        """The lowest eigenvalue about the last ``residual`` state and its mode's overlap with q."""
        if self.lowest is None:
            return None, None
        mu, phi = self.lowest()
        return mu, abs(float(phi @ self.q)) / max(
            float(np.linalg.norm(phi)) * self.load_norm, 1e-300
        )

    def tangent(self, x: np.ndarray, lam: float) -> np.ndarray:
        """``K_t^-1 q`` linearised about the last point ``(x, lam)``."""
        self.residual(x, lam)
        return self.solve(self.q)

    def corrections(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(K_t^-1 r, K_t^-1 q)``: ``R(x + d, lam + dl) ~ R - K_t d + dl q = 0``."""
        return self.solve(r), self.solve(self.q)

    def record(
        self, x: np.ndarray, lam: float, iterations: int, step: float, path: list[PathPoint]
    ) -> PathPoint:
        """The converged point, with the lowest eigenvalue there."""
        mu, overlap = self.eig()
        s = path[-1].s + float(np.linalg.norm(x - path[-1].u))
        log.debug(
            "arc length: lambda %.6g, s %.4g, %d corrector iterations, mu %s",
            lam,
            s,
            iterations,
            mu,
        )
        return PathPoint(
            load_factor=lam,
            iterations=iterations,
            arc_length=step,
            u=x.copy(),
            s=s,
            lowest=mu,
            overlap=overlap,
        )
