"""Path following on the HMPS energy: arc length through limit points, bifurcations flagged.

The equilibrium path ``f_int(u) + lambda q = 0`` (``q`` the model's loads, ``lambda`` the load
factor) is followed by a predictor-corrector arc-length method (Riks-Wempner, normal plane):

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
import math
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse.linalg as sla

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


@dataclass
class PathPoint:
    """One converged point of the path."""

    load_factor: float
    x: np.ndarray  # (n,) free DOFs [m]
    s: float  # arc length from the start [m]
    lowest: float | None = None  # lowest eigenvalue of (K_t, K_0), where computed
    overlap: float | None = None  # |phi . q| / (|phi| |q|) of its mode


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
    """Follow the path from the equilibrium ``(x0, lambda0)`` to its first limit point or bifurcation.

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
    n = q.size
    qn = float(np.linalg.norm(q))
    krylov = 0
    corr_total = 0

    def solve(rhs: np.ndarray) -> np.ndarray:
        nonlocal krylov
        count = [0]

        def mv(v: np.ndarray) -> np.ndarray:
            count[0] += 1
            return hessian(np.ravel(v))

        A = sla.LinearOperator((n, n), matvec=mv, dtype=np.float64)
        M = sla.LinearOperator((n, n), matvec=lambda r: precondition(np.ravel(r)), dtype=np.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            x, _ = sla.minres(A, rhs, M=M, rtol=KRYLOV_TOL, maxiter=2000)
        krylov += count[0]
        return x

    def eig() -> tuple[float | None, float | None]:
        if lowest is None:
            return None, None
        mu, phi = lowest()
        return mu, abs(float(phi @ q)) / max(float(np.linalg.norm(phi)) * qn, 1e-300)

    residual(x0, lambda0)
    pts = [PathPoint(lambda0, x0.copy(), 0.0, *eig())]
    t = solve(q)
    prev_dir = t / np.linalg.norm(t)
    step = dl
    refining = False
    while len(pts) < max_points:
        p0 = pts[-1]
        residual(p0.x, p0.load_factor)  # linearise about the last point
        t = solve(q)
        tn = float(np.linalg.norm(t))
        sign = 1.0 if float(t @ prev_dir) >= 0.0 else -1.0
        dx_p = sign * step * t / tn
        dlam_p = sign * step / tn
        x = p0.x + dx_p
        lam = p0.load_factor + dlam_p
        ok = False
        for it in range(1, MAX_CORRECTOR + 1):
            R = residual(x, lam)
            res = float(np.linalg.norm(R)) / max(abs(lam) * qn, 1e-300)
            if not np.all(np.isfinite(R)):
                break
            if res <= CORRECTOR_TOL:
                ok = True
                break
            a = solve(R)  # R(x + d, lam + dl) ~ R - K d + dl q = 0
            b = solve(q)
            # the correction stays in the hyperplane normal to the predictor's displacement
            dlam = -float(dx_p @ a) / float(dx_p @ b)
            x = x + a + dlam * b
            lam = lam + dlam
        corr_total += it
        if not ok:
            step *= 0.5
            log.debug("arc length: corrector failed at lambda %.6g, step halved to %.3g", lam, step)
            if step < 1e-6 * dl:
                break
            continue
        mu, overlap = eig()
        s = p0.s + float(np.linalg.norm(x - p0.x))
        pts.append(PathPoint(lam, x.copy(), s, mu, overlap))
        prev_dir = (x - p0.x) / max(float(np.linalg.norm(x - p0.x)), 1e-300)
        log.debug("arc length: lambda %.6g, s %.4g, %d corrector iterations, mu %s", lam, s, it, mu)
        # a bifurcation: the lowest eigenvalue turns negative with a mode orthogonal to the
        # loads (a fold's own mode is the load's; there lambda peaks and the search below finds it)
        if mu is not None and p0.lowest is not None and p0.lowest > 0.0 > mu and overlap < ORTHOGONAL:
            crit = p0.load_factor + p0.lowest / (p0.lowest - mu) * (lam - p0.load_factor)
            return LimitPointResult("bifurcation", crit, (p0.load_factor, lam), pts, corr_total, krylov)
        if lam < p0.load_factor:  # past the peak of lambda: a limit point
            if len(pts) >= 3 and (pts[-2].load_factor - lam) <= PEAK_TOL * pts[-2].load_factor and refining:
                peak = max(_peak(pts[-3:]), pts[-2].load_factor)
                return LimitPointResult("limit", peak, (pts[-2].load_factor, peak), pts, corr_total, krylov)
            # back to the point before the peak, with shorter steps
            pts.pop()
            if len(pts) >= 2:
                prev_dir = (pts[-1].x - pts[-2].x) / max(float(np.linalg.norm(pts[-1].x - pts[-2].x)), 1e-300)
            step *= 0.25
            refining = True
            continue
        if lam > max_factor:
            return LimitPointResult("none", None, None, pts, corr_total, krylov)
        if not refining:
            step *= min(2.0, math.sqrt(TARGET_ITERATIONS / max(it, 1)))
    return LimitPointResult("none", None, None, pts, corr_total, krylov)


def _peak(three: list[PathPoint]) -> float:
    """The vertex of the parabola through three points of ``(s, lambda)`` (the largest lambda if degenerate)."""
    s = np.array([p.s for p in three])
    lam = np.array([p.load_factor for p in three])
    try:
        c2, c1, c0 = np.polyfit(s - s[0], lam, 2)
    except (np.linalg.LinAlgError, ValueError):
        return float(lam.max())
    if not c2 < 0.0:
        return float(lam.max())
    return float(c0 - c1 * c1 / (4.0 * c2))
