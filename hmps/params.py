"""The settings of an HMPS solve (``[solver.hmps]``, :class:`HMPSParams`), the error of a
solve that has no result (:class:`HMPSDivergence`), and the threads it runs on."""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numba

from numerics.threads import one_blas_thread

#: Space dimension d in c = d E_art / S and in the MPS viscosity 2d/(lam n0).
DIM = 3


class HMPSDivergence(RuntimeError):
    """The explicit dynamics blew up (NaN/inf or a runaway residual)."""


@dataclass(frozen=True)
class HMPSParams:
    """Settings of the HMPS backend.

    The defaults are the fast *[decision]* variant (Newton-Krylov with the multigrid, no
    viscosity, residual 1e-4);
    :meth:`paper` gives the paper's (kinetic damping, nu_MPS = 0.02 m^2/s, its stopping rule).

    Attributes
    ----------
    r_e : float
        Influence radius in units of l0 (paper 2.1; >= 1.5).
    weight : {"mps", "quadratic"}
        ``r_e/r - 1`` (default) or ``(r_e/r)^2 - 1``.
    E_art_ratio : float
        Oscillation-suppression stiffness ``E_art / E`` (Kondo et al. 2010); 0.1 by the
        cantilever calibration in ``docs/hmps.md``.
    relaxation : {"fire", "kinetic", "newton"}
        Explicit FIRE, the paper's kinetic damping, or Newton-Krylov on the HMPS energy
        (:mod:`hmps.newton`; ``check_every`` and the FIRE constants do not apply to it,
        ``max_steps`` caps its force passes plus Hessian products, ``convergence`` must be
        ``residual``).
    precondition : {"auto", "gmg", "lu", "amg"}
        The Newton-Krylov solve's preconditioner: a geometric multigrid V-cycle on the voxel
        grid around HMPS's own Hessian (:class:`numerics.multigrid.VoxelMultigrid`), or ``K_0^-1``
        of the small-strain hex8 stiffness by sparse LU or AMG
        (:class:`numerics.precondition.Preconditioner`).  ``auto``:
        :func:`hmps.preconditioning.auto_precondition`
        (the multigrid, except the LU on plate-like designs under
        :data:`hmps.preconditioning.GMG_MIN_FILL` solid and on small models).
    nu_mps : float
        MPS viscosity [m^2/s] (paper 0.02; 0 = off).
    courant : float
        ``dt = courant l0 / c_p`` (paper 0.5).
    volume : {"nodal", "uniform"}
        Particle volumes: nodal share of solid voxels (default) or ``l0^3`` (paper).
    convergence : {"residual", "paper"}
    tol : float
        Relative residual tolerance of the residual criterion.
    check_every : int
        Steps between checks of the paper criterion and progress reports (paper 100).
    max_steps : int
        Step cap; reaching it returns ``converged=False``.  Newton-Krylov counts its force
        passes and Hessian products against it (each one sweep over the particles, as a step
        is), checked before each Newton step, whose line search may run up to 11 passes over.
    fire_* : float / int
        FIRE constants; the standard ones (N_min 5, f_inc 1.1, f_dec 0.5, alpha_start 0.1,
        f_alpha 0.99).  ``fire_dt_max``: FIRE's largest step in units of ``dt``; None
        *[decision]*: ``fire_stability_fraction x 2 / omega_max`` with ``omega_max`` (the
        highest frequency of ``M^-1 K``) from ``power_iterations`` steps of power iteration
        on the design (measured on the full clamped beam: 2/omega_max = 2.81 dt; FIRE needs
        691 / 787 steps at 1.0 dt (1x / 18 000x), 509 / 571 at 1.5 dt, stalls at 2.0 dt at
        18 000x; a 4 x 4 cantilever has 2/omega_max = 2.43 dt, so no fixed multiple of dt
        is safe for every model).
    paper_change_tol, paper_balance_tol, paper_switch_step : float, float, int
        The paper's 0.1 % compliance change, 10 % ``|C - 2V|/C`` and 2000-step switch.
    divergence_ratio : float
        A residual this many times above ``max(1, initial residual)`` is a divergence.
    threads : int or None
        numba threads for this solve (None: numba's default); restored afterwards.
    progress : bool
        Show a tqdm bar (the CLI turns it on; off in library use).
    sensitivity : {"shares", "removal"}
        What the optimiser ranks voxels by (:meth:`hmps.solver.HMPSBackend.design_energies`): each
        voxel's
        share of its 8 particles' ``V_i W_i`` (the paper's element energy), or its exact
        frozen-displacement removal energy on the HMPS energy (:mod:`hmps.removal`).
    """

    r_e: float = 2.1
    weight: str = "mps"
    E_art_ratio: float = 0.1
    relaxation: str = "newton"
    precondition: str = "auto"
    nu_mps: float = 0.0
    courant: float = 0.5
    volume: str = "nodal"
    convergence: str = "residual"
    tol: float = 1e-4
    check_every: int = 100
    max_steps: int = 50_000
    fire_n_min: int = 5
    fire_f_inc: float = 1.1
    fire_f_dec: float = 0.5
    fire_alpha_start: float = 0.1
    fire_f_alpha: float = 0.99
    fire_dt_max: float | None = None
    fire_stability_fraction: float = 0.55
    power_iterations: int = 20
    paper_change_tol: float = 1e-3
    paper_balance_tol: float = 0.1
    paper_switch_step: int = 2000
    divergence_ratio: float = 1e6
    threads: int | None = None
    progress: bool = False
    sensitivity: str = "shares"

    def __post_init__(self) -> None:
        choices = {
            "weight": ("mps", "quadratic"),
            "relaxation": ("fire", "kinetic", "newton"),
            "precondition": ("auto", "gmg", "lu", "amg"),
            "volume": ("nodal", "uniform"),
            "convergence": ("residual", "paper"),
            "sensitivity": ("shares", "removal"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"HMPSParams.{name} must be one of {allowed}, got {getattr(self, name)!r}"
                )
        positive = (
            "courant",
            "tol",
            "fire_f_inc",
            "fire_stability_fraction",
            "divergence_ratio",
            "paper_change_tol",
            "paper_balance_tol",
        )
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"HMPSParams.{name} must be a finite number > 0, got {v!r}")
        for name in ("E_art_ratio", "nu_mps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"HMPSParams.{name} must be a finite number >= 0, got {v!r}")
        if self.fire_dt_max is not None and not (
            isinstance(self.fire_dt_max, (int, float)) and 0 < self.fire_dt_max < 10
        ):
            raise ValueError(
                "HMPSParams.fire_dt_max must be None or a number in (0, 10) (units of dt), got "
                f"{self.fire_dt_max!r}"
            )
        if self.fire_stability_fraction >= 1.0:
            raise ValueError(
                "HMPSParams.fire_stability_fraction must be < 1, got "
                f"{self.fire_stability_fraction!r}"
            )
        for name in (
            "check_every",
            "max_steps",
            "fire_n_min",
            "paper_switch_step",
            "power_iterations",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"HMPSParams.{name} must be an integer >= 1, got {v!r}")
        if (
            not 0 < self.fire_f_dec < 1
            or not 0 < self.fire_f_alpha <= 1
            or not 0 <= self.fire_alpha_start < 1
        ):
            raise ValueError(
                "HMPSParams FIRE constants need 0 < f_dec < 1, 0 < f_alpha <= 1, 0 <= alpha_start "
                "< 1"
            )
        if self.relaxation == "newton" and self.convergence != "residual":
            raise ValueError(
                "HMPSParams: the Newton-Krylov relaxation stops on the residual; convergence must "
                "be 'residual'"
            )
        if self.r_e < 1.5:
            raise ValueError(f"HMPSParams.r_e must be >= 1.5 (units of l0), got {self.r_e!r}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise ValueError(
                f"HMPSParams.threads must be None or an integer >= 1, got {self.threads!r}"
            )

    @classmethod
    def paper(cls, **overrides: Any) -> HMPSParams:
        """The paper's settings: kinetic damping, nu_MPS = 0.02 m^2/s, its stopping rule, 10
        000-step cap."""
        base = dict(relaxation="kinetic", nu_mps=0.02, convergence="paper", max_steps=10_000)
        return cls(**(base | overrides))

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> HMPSParams:
        """``"default"`` or ``"paper"``, with overrides."""
        if name == "default":
            return cls(**overrides)
        if name == "paper":
            return cls.paper(**overrides)
        raise ValueError(f"unknown HMPS preset {name!r}; known: 'default', 'paper'")

    @classmethod
    def from_config(cls, cfg: Any, **overrides: Any) -> HMPSParams:
        """From a :class:`voxel.config.HMPSConfig` (absent keys take the preset's values)."""
        given = {
            f.name: getattr(cfg, f.name)
            for f in dataclasses.fields(cfg)
            if f.name != "preset" and getattr(cfg, f.name) is not None
        }
        return cls.preset(cfg.preset, **(given | overrides))


@contextlib.contextmanager
def numba_threads(n: int | None) -> Iterator[None]:
    """``n`` numba threads (all if None) and one BLAS thread for the block.

    The solvers alternate numba's parallel kernels with numpy vector products (CG's dots and
    norms); OpenBLAS's own threads then spin against numba's on the same cores.  Measured on
    the full beam's multigrid Newton solve at 1x: 1.60 s with OpenBLAS's 2 threads, 0.74 s with
    one (a 65 k-entry dot 1 ms against 30 us; benchmarks/RESULTS.md, "Measurements cited by
    the code").
    """
    with one_blas_thread():
        if n is None:
            yield
            return
        old = numba.get_num_threads()
        numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
        try:
            yield
        finally:
            numba.set_num_threads(old)
