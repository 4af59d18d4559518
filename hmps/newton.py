"""Newton-Krylov static equilibrium of the HMPS energy (``relaxation = "newton"``).

The HMPS discretisation is an energy, ``Pi(u) = U(u) + U_art(u) - f_ext . u`` (elastic St
Venant-Kirchhoff plus Kondo's oscillation suppression; the force pass is its exact negative
gradient), so its static equilibrium is a stationary point of ``Pi`` and Newton's method
finds it in a number of iterations that does not grow with the model:

* **Newton step**: ``K_t d = f`` with ``K_t`` the Hessian of ``Pi``, applied matrix-free and
  exactly by the linearised pass 1 (:func:`hmps.kernels.tangent_pass`) and the force pass.
* **Krylov solve**: preconditioned conjugate gradients.  The preconditioner is the caller's
  (:meth:`hmps.HMPSBackend` picks it, ``precondition``): a geometric multigrid V-cycle on the
  voxel grid whose fine level smooths this very Hessian (:class:`numerics.multigrid.VoxelMultigrid`,
  7-9 CG products per solve on the solid clamped beam at scale 0.5, 1 and 2), or ``K_0^-1``
  of the small-strain hexahedral stiffness of the same solid voxels
  (:class:`numerics.precondition.Preconditioner`: a sparse LU, or an AMG V-cycle), spectrally
  equivalent to the HMPS tangent at small strain (the pencil's lowest eigenvalue is the
  oscillation-suppression modes' ~0.09, its highest a few; 17-18 products per solve at every
  beam scale).  The preconditioner changes the iteration count, never the equilibrium:
  convergence is tested on HMPS's own residual.  The inner tolerance is Eisenstat-Walker's
  (choice 1, which sees a linear problem and then solves it in one step; choice 2 after a
  cut step), so early Newton steps are cheap.
* **Negative curvature**: CG stops when ``p . K_t p <= 0`` (the tangent is indefinite: the
  state is past a limit or bifurcation) and the step goes along the direction found (Steihaug's
  rule): the energy then decreases, as FIRE's dissipative dynamics would.  Every such step is
  counted in ``info["negative_curvature"]``; if the CG of the last step met it, the
  equilibrium returned is flagged ``info["unstable"] = True`` (and the backend logs a
  warning): an unstable state is reported, never relaxed through silently.  A solve that met
  it on the way and then converged went on down the energy, as FIRE does, to an equilibrium
  that may lie on another branch (the arch past its limit: the snapped one); the backend warns
  so.  CG sees negative curvature only in the directions it explores: whether a path snapped
  is the stability judgement's question (:func:`optimize.stability.judge_path`, which tests
  for jumps and eigenvalues), not a single solve's.
* **Line search**: backtracking (Armijo) on ``Pi``, halving from the full step.

Measured on the full clamped beam's 1.6x padded design (14 628 DOFs) at 6 965x from the linear
response, 2 threads: 5-6 Newton iterations, ~30 CG iterations (exact Hessian products, 0.84 of
a force pass each), 7 force passes, 0.65-0.77 s with the set-up, against FIRE's 2 316 steps
and 3.0 s (benchmarks/RESULTS.md, "The judgement on HMPS Newton-Krylov" and "Measurements
cited by the code").
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from numerics.multigrid import VoxelMultigrid
from numerics.precondition import AdaptedPreconditioner, Preconditioner

from .lattice import Lattice
from .params import HMPSDivergence, HMPSParams
from .state import State, forces, free_view

log = logging.getLogger(__name__)

#: Largest inner (CG) relative tolerance, Eisenstat-Walker's eta_max.  Their 0.9 wastes Newton
#: steps; loose early steps also throw the iterates where the energy is not convex (SVK under
#: the block's load pad), and Newton then gives up to FIRE.  Measured with the multigrid
#: (benchmarks/RESULTS.md, "Measurements cited by the code"; CG products / force passes; "FIRE":
#: gave up at negative curvature):
#:
#: ====================  =========  =========  =========  =========
#: case                  0.5        0.2        0.1        0.05
#: ====================  =========  =========  =========  =========
#: full beam 18 000x     22 / 6     24 / 6     20 / 5     21 / 5
#: full beam 9 000x      15 / 5     16 / 5     17 / 5     17 / 5
#: full block 10 000x    15 / 14    18 / 8     16 / 10    FIRE
#: half block 10 000x    FIRE       16 / 10    17 / 10    19 / 10
#: half block 5 000x     10 / 4     11 / 5     11 / 5     13 / 5
#: cantilever PL^2/EI=1  351 / 23   319 / 19   288 / 19   289 / 18
#: ====================  =========  =========  =========  =========
#:
#: (1x: the same at every value.)  0.1 is never the worst and the only one without a fallback.
ETA_MAX = 0.1
#: Eisenstat-Walker choice 2, used after a cut or negative-curvature step:
#: ``eta_k = GAMMA (|f_k| / |f_{k-1}|)^2`` (gamma 0.9, exponent 2).
GAMMA = 0.9
#: Eisenstat-Walker choice 1, ``eta_k = ||f_k| - |f_{k-1} + K d_{k-1}|| / |f_{k-1}|``, is
#: safeguarded by ``eta_{k-1}^PHI`` (their golden-ratio exponent).  Choice 1 sees when the
#: linear model is exact (a small load): the next solve then goes straight to the tolerance.
#: Measured with the multigrid preconditioner (benchmarks/RESULTS.md, "Measurements cited by the
#: code"): the full block at 1x, 13 CG iterations in 4 Newton steps with choice 2, 9 in 2 with
#: choice 1.
PHI = 0.5 * (1.0 + math.sqrt(5.0))
#: ... except where the linear model predicted the residual to this fraction of the last one:
#: the problem is linear there (a small load; measured ~1e-6 at 1x, 0.26 at the full beam's
#: 18 000x), and the safeguard would only hold back the step that goes to the tolerance.
LINEAR = 1e-2
#: The inner tolerance is never tighter than ``FLOOR tol / |f_k|``: the step that reaches the
#: outer tolerance need not overshoot it (0.5: a factor 2 margin for the nonlinear remainder).
FLOOR = 0.5
#: Armijo constant of the line search on the energy (the usual 1e-4).
ARMIJO = 1e-4
#: Smallest step of the line search: a step halved 10 times (1/1024) is taken as it is, and the
#: Newton loop goes on (a stalling solve ends at the iteration cap, unconverged).
MIN_STEP = 1.0 / 1024.0
#: Relative round-off slack of the energy test: ``Pi`` (~1e2-1e3 J) is a sum of ~1e5 terms, so
#: its value is known to ~1e-12 relative; near convergence the Armijo decrease is below that,
#: and a good step must not be rejected for the noise of the energy.
ENERGY_NOISE = 1e-11
#: Newton iterations before a solve is reported unconverged (measured: 3-12 on the full beam
#: from the linear response up to 0.99 of a design's limit load).
MAX_NEWTON = 60
#: CG iterations per Newton step (measured: 1-22 at Eisenstat-Walker tolerances).
MAX_KRYLOV = 1000
#: Newton steps with negative curvature before the solve gives up: the iterates are in a region
#: where the energy is not convex (past a limit point, or the SVK material softening under a
#: point load, stretch < 1/sqrt 3), where Newton with a line search wanders (measured on the
#: full beam's 1.6x design at 0.8-0.9 of its crush load: 40-60 iterations, residual rising
#: and falling, 5-10x a converged solve's cost).  The caller then relaxes dynamically (FIRE).
MAX_NEGATIVE = 3


@dataclass
class NewtonResult:
    """What :func:`newton_krylov` returns."""

    x: np.ndarray  # (n,) the free DOFs at the end [m]
    residual: float  # |f| / |f_ext| at the end
    converged: bool
    iterations: int  # Newton iterations
    krylov: int  # CG iterations (Hessian products) in all
    force_evaluations: int  # force passes in all (products, line search, residuals)
    negative_curvature: int  # Newton steps whose CG met p.K p <= 0
    unstable: bool  # the last step's CG met negative curvature
    gave_up: bool = False  # stopped at MAX_NEGATIVE negative-curvature steps
    capped: bool = False  # stopped at the work cap ``max_passes``
    initial_residual: float = math.nan  # |f| / |f_ext| at the start


def newton_krylov(
    force: Callable[[np.ndarray], tuple[np.ndarray, float]],
    hessian: Callable[[np.ndarray], np.ndarray],
    precondition: Callable[[np.ndarray], np.ndarray],
    x0: np.ndarray,
    fnorm: float,
    tol: float,
    callback: Callable[[int, float, np.ndarray], None] | None = None,
    max_passes: int | None = None,
) -> NewtonResult:
    """Newton-Krylov minimisation of an energy to a relative residual ``tol``.

    Parameters
    ----------
    force : callable
        ``force(x) -> (f, Pi)``: the residual force ``-dPi/dx`` [N] on the free DOFs, shape
        (n,), and the energy ``Pi`` [J] at ``x``.
    hessian : callable
        ``hessian(v) -> K v``: the Hessian product about the state of the last ``force`` call
        (every Newton step's CG runs right after ``force`` at its iterate).
    precondition : callable
        ``precondition(r) -> z ~ K^-1 r``, symmetric positive definite.
    x0 : ndarray, shape (n,)
        Start [m].
    fnorm : float
        ``|f_ext|`` [N], the residual's scale.
    tol : float
        Relative residual ``|f| / fnorm`` to reach.
    callback : callable, optional
        ``callback(iteration, residual, x)`` after every Newton iteration.
    max_passes : int, optional
        Work cap: force passes plus Hessian products (each one sweep over the particles, as
        a step of the explicit relaxations is).  Reaching it ends the solve unconverged,
        ``capped=True`` (a CG cut short by it still yields its step).

    Returns
    -------
    NewtonResult

    Raises
    ------
    FloatingPointError
        If the force or the energy is not finite.
    """
    evaluate = _Counted(force)
    x = np.array(x0, dtype=np.float64)
    f, energy = evaluate(x)
    res = float(np.linalg.norm(f)) / fnorm
    res_prev = math.nan
    eta = ETA_MAX
    lin: float | None = None  # the last step's linear-model residual |f + K d| / fnorm
    it = krylov = n_neg = 0
    unstable = False
    res0 = res
    budget = math.inf if max_passes is None else int(max_passes)
    capped = False
    while res > tol and it < MAX_NEWTON:
        # a step costs its CG products and at least one force pass: stop before the budget is gone
        if krylov + evaluate.n + 1 >= budget:
            capped = True
            break
        if it > 0:
            eta = _forcing_term(eta, res, res_prev, lin, tol)
        cap = int(min(MAX_KRYLOV, budget - krylov - evaluate.n - 1))
        d, k, neg, lin_res, slope = _direction(hessian, precondition, f, eta, cap)
        krylov += k
        unstable = neg
        n_neg += int(neg)
        t, f_new, e_new = _line_search(evaluate, x, d, energy, slope)
        x = x + t * d
        f, energy = f_new, e_new
        lin = lin_res / fnorm if (t == 1.0 and not neg and math.isfinite(lin_res)) else None
        res_prev, res = res, float(np.linalg.norm(f)) / fnorm
        it += 1
        curv = ", negative curvature" if neg else ""
        log.debug(
            "Newton %d: CG %d (eta %.2g%s), step %.3g, residual %.3e", it, k, eta, curv, t, res
        )
        if callback is not None:
            callback(it, res, x)
        if n_neg >= MAX_NEGATIVE and res > tol:
            log.debug(
                "Newton gives up after %d negative-curvature steps (residual %.3e)", n_neg, res
            )
            return NewtonResult(
                x, res, False, it, krylov, evaluate.n, n_neg, False, True, initial_residual=res0
            )
    converged = res <= tol
    if unstable and converged:
        log.info(
            "the Newton solve met negative curvature in its last step: the equilibrium is "
            "unstable (past a limit or bifurcation)"
        )
    flags = {"capped": capped and not converged, "initial_residual": res0}
    return NewtonResult(
        x, res, converged, it, krylov, evaluate.n, n_neg, unstable and converged, **flags
    )


def _forcing_term(eta: float, res: float, res_prev: float, lin: float | None, tol: float) -> float:
    """The next Newton step's CG tolerance (Eisenstat & Walker 1996), safeguarded, and never
    tighter than the solve needs (:data:`FLOOR` x ``tol`` / ``res``).

    Parameters
    ----------
    eta : float
        The last step's forcing term.
    res, res_prev : float
        The relative residual now and before the last step.
    lin : float or None
        The last step's linear-model residual ``|f + K d| / |f_ext|``; None where that step
        was cut or met negative curvature (then choice 2, from the residual's decrease).
    tol : float
        The solve's relative residual.
    """
    if lin is not None:  # choice 1: how well the last linear model predicted the residual
        eta_new = abs(res - lin) / res_prev
        if eta_new > LINEAR and eta**PHI > 0.1:
            eta_new = max(eta_new, eta**PHI)
    else:  # choice 2 (the last step was cut or met negative curvature)
        eta_new = GAMMA * (res / res_prev) ** 2
        if GAMMA * eta**2 > 0.1:
            eta_new = max(eta_new, GAMMA * eta**2)
    return min(ETA_MAX, max(eta_new, FLOOR * tol / res))


class _Counted:
    """``force`` that counts its calls (:attr:`n`) and refuses a non-finite result."""

    def __init__(self, force: Callable[[np.ndarray], tuple[np.ndarray, float]]) -> None:
        self.force, self.n = force, 0

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, float]:
        self.n += 1
        f, energy = self.force(x)
        if not (math.isfinite(energy) and np.all(np.isfinite(f))):
            raise FloatingPointError("the HMPS force or energy is not finite")
        return f, energy


def _direction(
    hessian: Callable[[np.ndarray], np.ndarray],
    precondition: Callable[[np.ndarray], np.ndarray],
    f: np.ndarray,
    eta: float,
    max_iter: int,
) -> tuple[np.ndarray, int, bool, float, float]:
    """The Newton step's direction: CG on ``K_t d = f`` to ``eta`` (:func:`_pcg`), or the
    preconditioned steepest descent where CG's is no descent direction (round-off of the
    products); returns ``d``, the CG products, whether CG met negative curvature, its linear
    residual (NaN for the descent) and the slope ``dPi/dt`` along ``d`` at ``t = 0``."""
    d, k, neg, lin_res = _pcg(hessian, precondition, f, eta, max_iter)
    slope = -float(f @ d)
    if not slope < 0.0:
        d = precondition(f)
        slope = -float(f @ d)
        lin_res = math.nan  # the CG's linear residual is not this step's
    return d, k, neg, lin_res, slope


def _line_search(
    evaluate: Callable[[np.ndarray], tuple[np.ndarray, float]],
    x: np.ndarray,
    d: np.ndarray,
    energy: float,
    slope: float,
) -> tuple[float, np.ndarray, float]:
    """Backtracking on the energy along ``d`` from ``x``: the first ``t`` of 1, 1/2, 1/4, ...
    that meets Armijo's decrease (:data:`ARMIJO`, within :data:`ENERGY_NOISE` of round-off),
    or :data:`MIN_STEP`; returns ``t`` and the force and energy at ``x + t d``."""
    t = 1.0
    while True:
        f_new, e_new = evaluate(x + t * d)
        if e_new <= energy + ARMIJO * t * slope + ENERGY_NOISE * abs(energy) or t <= MIN_STEP:
            return t, f_new, e_new
        t *= 0.5


def _pcg(
    hess: Callable[[np.ndarray], np.ndarray],
    precondition: Callable[[np.ndarray], np.ndarray],
    b: np.ndarray,
    rtol: float,
    max_iter: int = MAX_KRYLOV,
) -> tuple[np.ndarray, int, bool, float]:
    """Preconditioned CG on ``K d = b`` to ``|r| <= rtol |b|`` in at most ``max_iter`` (>= 1)
    products, stopped at negative curvature.

    Returns the step (the iterate so far; the first direction when curvature is negative at
    once), the number of products, whether negative curvature was met, and ``|r|`` at the
    end (NaN after negative curvature).
    """
    x = np.zeros_like(b)
    r = b.copy()
    z = precondition(r)
    p = z.copy()
    rz = float(r @ z)
    bnorm = float(np.linalg.norm(b))
    max_iter = max(1, max_iter)
    for k in range(1, max_iter + 1):
        Kp = hess(p)
        pKp = float(p @ Kp)
        if not pKp > 0.0:
            return (p if k == 1 else x), k, True, math.nan
        a = rz / pKp
        x += a * p
        r -= a * Kp
        rnorm = float(np.linalg.norm(r))
        if rnorm <= rtol * bnorm:
            return x, k, False, rnorm
        z = precondition(r)
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, max_iter, False, rnorm


# -- HMPS's static solve ----------------------------------------------------------------------
def solve_state(
    lat: Lattice,
    arr: State,
    p: HMPSParams,
    c: float,
    pc: Preconditioner | AdaptedPreconditioner | VoxelMultigrid,
    fire: Callable[[State, int], dict[str, Any]],
    callback: Callable | None,
    fallback: bool = True,
) -> dict[str, Any]:
    """HMPS's static solve of ``arr`` by :func:`newton_krylov` to the residual ``p.tol``, from
    ``arr.u``, and what it did (the ``info`` of the response).

    Parameters
    ----------
    lat : Lattice
    arr : State
        The solve's state, solved in place.
    p : HMPSParams
    c : float
        The oscillation-suppression stiffness (:func:`hmps.state.c_art`).
    pc : Preconditioner, AdaptedPreconditioner or VoxelMultigrid
        The CG's preconditioner (a multigrid is bound to this state's Hessian here).
    fire : callable
        ``fire(arr, max_steps) -> info``: FIRE from ``arr.u`` (:func:`hmps.relaxation.explicit`),
        where Newton gives up (negative curvature with ``fallback``, or no convergence).
    callback : callable, optional
        ``callback(iteration, residual, compliance)`` after every Newton iteration.
    fallback : bool
        As :meth:`hmps.solver.HMPSBackend.solve`'s.
    """
    fnorm = float(np.linalg.norm(arr.fext))
    # every force evaluation starts with a pass 1, and the velocity is zero until FIRE takes over
    # (which does not use the view): the products may work in the state's own pass-1 arrays
    view = free_view(lat, arr, pc, c, share=True)
    if isinstance(pc, VoxelMultigrid):
        pc.bind(view.hessian)  # the fine level smooths HMPS's own tangent
    fext = view.gather(arr.fext)
    vol = lat.volume

    def force(x: np.ndarray) -> tuple[np.ndarray, float]:
        view.set_u(x)
        forces(lat, arr, c, want_art=True)  # the energy of the line search needs U_art
        return view.gather(arr.f), float(vol @ arr.W) + float(arr.Uart.sum()) - float(fext @ x)

    def report(it: int, res: float, x: np.ndarray) -> None:
        if callback is not None:
            callback(it, res, float(fext @ x))

    x0 = view.gather(np.ascontiguousarray(arr.particle_u(lat).T))
    try:
        # the Hessian products are about the state of the last force evaluation
        out = newton_krylov(
            force, view.hessian, pc.solve, x0, fnorm, p.tol, report, max_passes=p.max_steps
        )
    except FloatingPointError as exc:
        raise HMPSDivergence(f"HMPS Newton-Krylov diverged: {exc}") from None
    view.set_u(out.x)
    info = _info(out, pc)
    if out.capped:  # the user's work cap: no FIRE after it
        info["criterion"] = "max_steps"
        log.warning(
            "HMPS Newton-Krylov stopped at max_steps = %d force passes and Hessian products "
            "(residual %.3g); the result is flagged converged=False",
            p.max_steps,
            out.residual,
        )
        return info
    if out.converged:
        _warn_converged(out, fallback)
        return info
    if out.gave_up and not fallback:
        info["criterion"] = "negative-curvature"
        return info
    # not convex here (or no convergence): FIRE from the same start, as the explicit solve would
    log.info(
        "HMPS Newton-Krylov %s after %d iterations (residual %.3g): FIRE from the start",
        "met negative curvature" if out.gave_up else "did not converge",
        out.iterations,
        out.residual,
    )
    view.set_u(x0)
    arr.v[:] = 0.0
    used = out.force_evaluations + out.krylov
    fire_info = fire(arr, p.max_steps - used)  # what is left of the cap
    return info | {
        "steps": out.force_evaluations + fire_info["steps"],
        "resets": fire_info["resets"],
        "residual": fire_info["residual"],
        "criterion": fire_info["criterion"],
        "converged": fire_info["converged"],
        "dt": fire_info["dt"],
        "dt_max": fire_info["dt_max"],
        "force_evaluations": out.force_evaluations + fire_info["steps"],
        "unstable": False,
        "fallback": "fire",
    }


def _info(
    out: NewtonResult, pc: Preconditioner | AdaptedPreconditioner | VoxelMultigrid
) -> dict[str, Any]:
    """The response's ``info`` of a Newton-Krylov solve (before any FIRE fallback)."""
    return {
        "steps": out.force_evaluations,
        "resets": 0,
        "residual": out.residual,
        "criterion": "residual" if out.converged else "max_iterations",
        "converged": out.converged,
        "dt": None,
        "dt_max": None,
        "newton_iterations": out.iterations,
        "krylov_iterations": out.krylov,
        "force_evaluations": out.force_evaluations,
        "negative_curvature": out.negative_curvature,
        "unstable": out.unstable,
        "precondition": pc.kind,
        "precondition_s": pc.setup_s,
        "fallback": "",
        "initial_residual": out.initial_residual,
    }


def _warn_converged(out: NewtonResult, fallback: bool) -> None:
    """Say what a converged solve met on its way: negative curvature (a user's analysis is
    warned; the stability judgement, ``fallback`` off, judges the path itself and reads the
    flags), or an unstable end state."""
    if out.negative_curvature and not out.unstable:
        (log.warning if fallback else log.info)(
            "HMPS Newton-Krylov met negative curvature on its way (%d steps) and went on down "
            "the energy to this equilibrium: "
            "it may lie on another branch than the one the start was on (a snap-through); "
            "judge the load path to know",
            out.negative_curvature,
        )
    if out.unstable and fallback:
        log.warning(
            "HMPS Newton-Krylov: the equilibrium at this load is unstable (negative curvature "
            "in its last step: past a limit or bifurcation)"
        )
