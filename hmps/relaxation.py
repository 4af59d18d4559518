"""The explicit relaxations of HMPS and their stopping rules: FIRE (Bitzek et al. 2006, PRL 97,
170201) and the paper's kinetic damping, on symplectic Euler steps (eq. 25-27).

* the step ``dt = courant l0 / sqrt((lam + 2 mu)/rho)`` (:func:`time_step`); FIRE's largest
  step ``fire_stability_fraction x 2 / omega_max`` (:func:`omega_max`, power iteration);
* *[paper]* kinetic damping: when the kinetic energy passes a peak (the total potential turns
  to increase), undo the last position update and stop every particle;
* stopping *[decision: residual default]*: ``||f + f_ext|| / ||f_ext|| <= tol`` over free
  components (a by-product of the force pass, every step), or *[paper]* every
  ``check_every`` steps the compliance changed by <= 0.1 % and ``|C - 2V|/C <= 10 %``
  (``V = U + U_art``), only the change test after 2000 steps (:func:`paper_check`);
* failure is never silent: NaN/inf or a runaway residual raise :class:`HMPSDivergence` at
  once; reaching ``max_steps`` returns ``converged=False`` and logs a warning.
"""

from __future__ import annotations

import logging
import math
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from voxel.model import VoxelModel

from . import kernels as K
from .lattice import Lattice
from .params import DIM, HMPSDivergence, HMPSParams
from .state import State, forces, new_state, stress

log = logging.getLogger(__name__)


def explicit(
    lat: Lattice,
    arr: State,
    p: HMPSParams,
    c: float,
    omega: Callable[[], float],
    callback: Callable | None,
    relaxation: str,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """FIRE or kinetic damping from ``arr.u`` (at rest), at most ``max_steps`` (``p.max_steps``)
    steps.

    Parameters
    ----------
    lat : Lattice
    arr : State
        The solve's state, relaxed in place.
    p : HMPSParams
    c : float
        The oscillation-suppression stiffness (:func:`hmps.state.c_art`).
    omega : callable
        ``omega() -> omega_max`` [rad/s] of the lattice (:func:`omega_max`, cached by the
        caller): FIRE's largest step where ``p.fire_dt_max`` is None.
    callback : callable, optional
        ``callback(step, residual, compliance)`` every ``p.check_every`` steps.
    relaxation : {"fire", "kinetic"}

    Returns
    -------
    dict
        steps, resets, residual, criterion, converged, dt, dt_max.

    Raises
    ------
    HMPSDivergence
        NaN/inf, or a residual ``p.divergence_ratio`` times above its start.
    """
    cap = p.max_steps if max_steps is None else max(1, int(max_steps))
    dt_md = time_step(lat.model, p)
    # eq. 21: f = m nu 2d/(lam n0) sum w (v_j - v_i)
    visc = p.nu_mps * 2.0 * DIM / (lat.lam_mps * lat.n0)
    fnorm = float(np.linalg.norm(arr.fext))
    dt_max = _largest_step(p, relaxation, dt_md, omega)
    steps = _Steps(p, relaxation, dt_max)
    res0 = None
    c_hist: list[float] = []
    criterion = "max_steps"
    converged = False
    residual = math.nan
    bar = progress_bar(p)
    step = 0
    try:
        while True:
            fv, mvv, ffm, res2, _ = forces(lat, arr, c, visc)
            residual = math.sqrt(res2) / fnorm
            res0 = _check_divergence(p, step, residual, mvv, res0)
            if p.convergence == "residual" and residual <= p.tol:
                criterion, converged = "residual", True
                break
            if step % p.check_every == 0:
                why = _check_step(lat, arr, p, c, c_hist, step, residual, callback, bar)
                if why:
                    criterion, converged = why, True
                    break
            if step >= cap:
                break
            steps.advance(lat, arr, step, fv, mvv, ffm)
            step += 1
    finally:
        if bar is not None:
            bar.close()
    if not converged:
        log.warning(
            "HMPS did not converge in %d steps (residual %.3g, criterion %s); the result is "
            "flagged converged=False",
            step,
            residual,
            p.convergence,
        )
    info = {"steps": step, "resets": steps.resets, "residual": residual, "criterion": criterion}
    return info | {"converged": converged, "dt": dt_md, "dt_max": dt_max}


def _largest_step(
    p: HMPSParams, relaxation: str, dt_md: float, omega: Callable[[], float]
) -> float:
    """The relaxation's largest step [s]: FIRE's ``fire_dt_max`` x ``dt``, or
    ``fire_stability_fraction x 2 / omega_max``; kinetic damping's ``dt``."""
    if relaxation != "fire":
        return dt_md
    if p.fire_dt_max is not None:
        return p.fire_dt_max * dt_md
    return p.fire_stability_fraction * 2.0 / omega()


def _check_step(
    lat: Lattice,
    arr: State,
    p: HMPSParams,
    c: float,
    c_hist: list[float],
    step: int,
    residual: float,
    callback: Callable | None,
    bar: Any,
) -> str:
    """What a check step (every ``p.check_every``) does: report the compliance to
    ``callback`` and the bar, and, under the paper's rule, test it (:func:`paper_check`);
    returns the criterion met, or ""."""
    C = float((arr.fext.T * arr.particle_u(lat)).sum())
    if callback is not None:
        callback(step, residual, C)
    if bar is not None:
        bar.update(step - bar.n)
        bar.set_postfix(residual=f"{residual:.2e}")
    if p.convergence == "paper" and step > 0:
        done, why = paper_check(lat, arr, p, c, c_hist, C, step)
        if done:
            return why
    return ""


class _Steps:
    """The symplectic Euler steps of an explicit relaxation and its damping: FIRE's velocity
    mixing and step control (standard constants, :class:`HMPSParams`), or the paper's kinetic
    damping (undo the step past a kinetic-energy peak and stop every particle)."""

    def __init__(self, p: HMPSParams, relaxation: str, dt_max: float) -> None:
        self.p, self.fire, self.dt_max = p, relaxation == "fire", dt_max
        self.dt = dt_max
        self.alpha = p.fire_alpha_start
        self.n_pos = 0
        self.resets = 0
        self.ke_prev = 0.0

    def advance(
        self, lat: Lattice, arr: State, step: int, fv: float, mvv: float, ffm: float
    ) -> None:
        """One step from the forces just computed (``fv = f . v``, ``mvv = m v . v``,
        ``ffm = f . f / m``: the force pass's reductions)."""
        p = self.p
        if self.fire:
            if step == 0:
                keep, mix = 1.0, 0.0
            elif fv > 0.0:
                keep, mix = 1.0 - self.alpha, self.alpha * math.sqrt(mvv / ffm) if ffm > 0 else 0.0
                self.n_pos += 1
                if self.n_pos > p.fire_n_min:
                    self.dt = min(self.dt * p.fire_f_inc, self.dt_max)
                    self.alpha *= p.fire_f_alpha
            else:
                keep, mix = 0.0, 0.0
                self.dt *= p.fire_f_dec
                self.alpha = p.fire_alpha_start
                self.n_pos = 0
                self.resets += 1
            K.integrate(
                lat.chunk_i,
                lat.chunk_len,
                lat.chunk_g,
                arr.f,
                arr.minv,
                arr.u,
                arr.v,
                self.dt,
                keep,
                mix,
            )
        else:
            ke = K.integrate(
                lat.chunk_i,
                lat.chunk_len,
                lat.chunk_g,
                arr.f,
                arr.minv,
                arr.u,
                arr.v,
                self.dt,
                1.0,
                0.0,
            )
            if ke < self.ke_prev:
                K.undo_and_stop(lat.chunk_i, lat.chunk_len, lat.chunk_g, arr.u, arr.v, self.dt)
                self.resets += 1
                self.ke_prev = 0.0
            else:
                self.ke_prev = ke


def _check_divergence(
    p: HMPSParams, step: int, residual: float, mvv: float, res0: float | None
) -> float:
    """Raise :class:`HMPSDivergence` on non-finite forces or a residual ``p.divergence_ratio``
    times above ``res0`` (``max(1, the first residual)``); returns ``res0``."""
    if not math.isfinite(residual) or not math.isfinite(mvv):
        raise HMPSDivergence(
            f"HMPS diverged at step {step}: the forces are not finite; lower courant (now "
            f"{p.courant:g})"
        )
    if res0 is None:
        return max(1.0, residual)
    if residual > p.divergence_ratio * res0:
        raise HMPSDivergence(
            f"HMPS diverged at step {step}: residual {residual:.3g} exceeds "
            f"{p.divergence_ratio:g} x its start; "
            f"lower courant (now {p.courant:g}) or E_art_ratio"
        )
    return res0


def paper_check(
    lat: Lattice, arr: State, p: HMPSParams, c: float, c_hist: list[float], C: float, step: int
) -> tuple[bool, str]:
    """The paper's rule at a check step: compliance change <= 0.1 % and |C - 2V|/C <= 10 %; change
    only after 2000 steps."""
    c_hist.append(C)
    if len(c_hist) < 2 or C == 0.0:
        return False, ""
    change = abs(C - c_hist[-2]) / abs(C)
    if change > p.paper_change_tol:
        return False, ""
    if step >= p.paper_switch_step:
        return True, "paper-change"
    stress(lat, arr, c, True)
    V = float(lat.volume @ arr.W) + float(arr.Uart.sum())
    return abs(C - 2.0 * V) / abs(C) <= p.paper_balance_tol, "paper"


def omega_max(lat: Lattice, p: HMPSParams, c: float) -> float:
    """Highest angular frequency of ``M^-1 K`` at the reference state [rad/s] (power iteration).

    The stiffness acts through the internal force, ``K x = -(f(eps x) - f(0)) / eps``
    (exact: the force is linear in ``u`` to first order and ``f(0) = 0``), iterated on
    ``M^-1/2 K M^-1/2`` from a seeded random start (``p.power_iterations`` steps).
    """
    arr = new_state(lat, 0.0)
    msq = np.sqrt(1.0 / arr.minv)
    y = np.random.default_rng(0).standard_normal((3, lat.n_particles)) * arr.free
    scale = lat.model.l0 * 1e-6  # probe amplitude: strains ~1e-6 keep the SVK force linear to 1e-6
    lam = 0.0
    for _ in range(p.power_iterations):
        norm = np.linalg.norm(y)
        if norm == 0.0:
            break
        y /= norm
        arr.set_particle_u(lat, (scale * y / msq).T)
        forces(lat, arr, c)
        Ky = -(arr.f / scale) / msq * arr.free
        lam = float((y * Ky).sum())  # Rayleigh quotient, rises towards lambda_max
        y = Ky
    omega = math.sqrt(max(lam, 0.0))
    if not omega > 0.0:
        raise HMPSDivergence(
            "the stiffness estimate of the lattice is not positive; the model is a mechanism"
        )
    return omega


def time_step(model: VoxelModel, p: HMPSParams) -> float:
    """``dt = courant l0 / c_p`` [s] (eq. 27)."""
    return p.courant * model.l0 / model.material.wave_speed


def progress_bar(p: HMPSParams):  # noqa: ANN201
    """A tqdm bar of the steps where ``p.progress`` (None otherwise)."""
    if not p.progress:
        return None
    from tqdm import tqdm

    # no total: the step count is not known ahead; only on a terminal (in a log a bar is text
    # that an error line after it would share)
    return tqdm(unit="step", desc="HMPS", leave=False, disable=not sys.stderr.isatty())
