"""The inextensible Euler elastica of a cantilever under a tip dead load, by shooting.

With the arc length ``s`` in units of L and ``theta`` the downward rotation of the
centreline, moment equilibrium ``EI theta' = P (x_tip - x)`` differentiates to

    theta'' = -alpha cos(theta),   theta(0) = 0 (clamped),   theta'(1) = 0 (free end),

``alpha = P L^2 / EI``.  Shooting on ``theta'(0) = alpha x_tip`` (it lies in (0, alpha]: the
root moment is at most ``P L``) with a bracketing root finder gives the tip deflection
``w/L = int sin(theta) ds`` and shortening ``u/L = 1 - int cos(theta) ds``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

#: Mattiasson (1981), tip dead load, inextensible: PL^2/EI -> (w/L, u/L) (docs/formulation.md §7).
MATTIASSON = {
    0.5: (0.16214, 0.01592),
    1.0: (0.30172, 0.05643),
    2.0: (0.49346, 0.16064),
    3.0: (0.60325, 0.25442),
    5.0: (0.71379, 0.38763),
}


@dataclass(frozen=True)
class Elastica:
    """The deflected cantilever at one load."""

    alpha: float  # P L^2 / EI
    w: float  # tip deflection / L, along the load
    u: float  # tip shortening / L
    tip_rotation: float  # theta(1) [rad]


def _shoot(alpha: float, kappa0: float) -> tuple[float, float, float, float]:
    """Integrate theta, theta', x, y from the clamp; return theta'(1), theta(1), x(1), y(1)."""

    def rhs(s, z):  # noqa: ANN001, ANN202
        th, k, x, y = z
        return [k, -alpha * np.cos(th), np.cos(th), np.sin(th)]

    sol = solve_ivp(
        rhs, (0.0, 1.0), [0.0, kappa0, 0.0, 0.0], rtol=1e-12, atol=1e-14, method="DOP853"
    )
    th, k, x, y = sol.y[:, -1]
    return k, th, x, y


def elastica(alpha: float) -> Elastica:
    """Solve the elastica at ``alpha = P L^2 / EI > 0``."""
    if not alpha > 0:
        raise ValueError(f"alpha must be > 0, got {alpha!r}")
    kappa0 = brentq(lambda k0: _shoot(alpha, k0)[0], 1e-12, alpha, xtol=1e-14, rtol=1e-14)
    _, th, x, y = _shoot(alpha, kappa0)
    return Elastica(alpha=alpha, w=float(y), u=float(1.0 - x), tip_rotation=float(th))
