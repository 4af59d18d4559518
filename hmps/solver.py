"""Static equilibrium of HMPS: Newton-Krylov on its energy, or explicit dynamics relaxed with FIRE or kinetic damping.

``HMPSBackend(params).solve(model, load_factor, initial)`` implements the ``Backend``
protocol (FORMULATION.md §2):

* symplectic Euler (eq. 25-27), ``dt = courant l0 / sqrt((lam + 2 mu)/rho)``;
* relaxation *[decision: Newton-Krylov default, since 2026-12-15]*: Newton-Krylov on the
  HMPS energy (:mod:`hmps.newton`, 2.2-14x faster than FIRE on the benchmark cases, see
  ``docs/hmps.md``), FIRE (Bitzek et al. 2006, PRL 97, 170201) on the same forces, or
  *[paper]* kinetic damping: when the kinetic energy passes a peak (the total potential turns
  to increase), undo the last position update and stop every particle;
* stopping *[decision: residual default]*: ``||f + f_ext|| / ||f_ext|| <= tol`` over free
  components (evaluated every step: it is a by-product of the force pass), or *[paper]*
  every ``check_every`` steps the compliance changed by <= 0.1 % and ``|C - 2V|/C <= 10 %``
  (``V = U + U_art``), only the change test after 2000 steps, a cap at 10 000 steps;
* failure is never silent: NaN/inf or a runaway residual raise :class:`HMPSDivergence`
  at once; hitting ``max_steps`` returns ``converged=False`` and logs a warning.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

import numba
import numpy as np
import scipy.sparse.linalg as sla

from voxel.model import CORNERS, VoxelModel
from voxel.response import Response
from numerics.multigrid import COARSEST_DOFS, VoxelMultigrid
from numerics.eigen import lowest_eigenpairs, start_block
from numerics.stiffness import THIN, AdaptedPreconditioner, Preconditioner, dofs_of
from numerics.threads import one_blas_thread

from . import kernels as K
from .lattice import Lattice, build_lattice
from .arclength import LimitPointResult, follow_path
from .newton import newton_krylov

log = logging.getLogger(__name__)

#: A Newton-Krylov solve of a design that differs from the one whose ``K_0^-1`` the backend
#: holds in at most this fraction of its solid voxels reuses that preconditioner
#: (:class:`numerics.stiffness.AdaptedPreconditioner`) instead of factorising its own: the
#: optimiser's steps change 1-5 % of the voxels, and a fresh LU of the full beam costs 2.7 s,
#: ~70 of its CG iterations (benchmarks/RESULTS.md).
REUSE_FRACTION = 0.1
#: ``precondition = "auto"`` on a plate-like model: the multigrid while at least this fraction of
#: the voxel grid is solid (:func:`auto_precondition`; on the full beam the LU won at fill 0.30
#: and 0.45, the multigrid at 0.37 and everywhere above 0.5).
GMG_MIN_FILL = 0.35
#: ... and on a 3D model: the multigrid while at least this fraction is solid, ``K_0``'s AMG
#: below.  Measured in the stability judgement (2026-12-17, quiet, 2 threads, the static solves
#: of one judgement, multigrid / AMG; the AMG of ``K_0`` is built for the judgement's eigenvalue
#: and rate solves anyway): half block along the 2 500x Case 1 run, 1.41 / 2.96 s at fill 0.60,
#: 0.97 / 1.81 s at 0.31, 1.28 / 0.96 s at 0.15, 1.10 / 0.74 s at 0.08; full block at 0.057,
#: 23.3 / 5.0 s (the judgement 42.4 / 23.6 s): the multigrid's coarse grids lose thin members.
GMG_MIN_FILL_3D = 0.2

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
        (:class:`numerics.stiffness.Preconditioner`).  ``auto``: :func:`auto_precondition` (the
        multigrid, except the LU on plate-like designs under :data:`GMG_MIN_FILL` solid and on
        small models).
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
        What the optimiser ranks voxels by (:meth:`HMPSBackend.design_energies`): each voxel's
        share of its 8 particles' ``V_i W_i`` (the paper's element energy), or its exact
        frozen-displacement removal energy on the HMPS energy (:mod:`hmps.removal`, issue 25).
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
        choices = {"weight": ("mps", "quadratic"), "relaxation": ("fire", "kinetic", "newton"), "precondition": ("auto", "gmg", "lu", "amg"), "volume": ("nodal", "uniform"), "convergence": ("residual", "paper"), "sensitivity": ("shares", "removal")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"HMPSParams.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        positive = ("courant", "tol", "fire_f_inc", "fire_stability_fraction", "divergence_ratio", "paper_change_tol", "paper_balance_tol")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"HMPSParams.{name} must be a finite number > 0, got {v!r}")
        for name in ("E_art_ratio", "nu_mps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"HMPSParams.{name} must be a finite number >= 0, got {v!r}")
        if self.fire_dt_max is not None and not (isinstance(self.fire_dt_max, (int, float)) and 0 < self.fire_dt_max < 10):
            raise ValueError(f"HMPSParams.fire_dt_max must be None or a number in (0, 10) (units of dt), got {self.fire_dt_max!r}")
        if self.fire_stability_fraction >= 1.0:
            raise ValueError(f"HMPSParams.fire_stability_fraction must be < 1, got {self.fire_stability_fraction!r}")
        for name in ("check_every", "max_steps", "fire_n_min", "paper_switch_step", "power_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"HMPSParams.{name} must be an integer >= 1, got {v!r}")
        if not 0 < self.fire_f_dec < 1 or not 0 < self.fire_f_alpha <= 1 or not 0 <= self.fire_alpha_start < 1:
            raise ValueError("HMPSParams FIRE constants need 0 < f_dec < 1, 0 < f_alpha <= 1, 0 <= alpha_start < 1")
        if self.relaxation == "newton" and self.convergence != "residual":
            raise ValueError("HMPSParams: the Newton-Krylov relaxation stops on the residual; convergence must be 'residual'")
        if self.r_e < 1.5:
            raise ValueError(f"HMPSParams.r_e must be >= 1.5 (units of l0), got {self.r_e!r}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise ValueError(f"HMPSParams.threads must be None or an integer >= 1, got {self.threads!r}")

    @classmethod
    def paper(cls, **overrides: Any) -> "HMPSParams":
        """The paper's settings: kinetic damping, nu_MPS = 0.02 m^2/s, its stopping rule, 10 000-step cap."""
        base = dict(relaxation="kinetic", nu_mps=0.02, convergence="paper", max_steps=10_000)
        return cls(**(base | overrides))

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "HMPSParams":
        """``"default"`` or ``"paper"``, with overrides."""
        if name == "default":
            return cls(**overrides)
        if name == "paper":
            return cls.paper(**overrides)
        raise ValueError(f"unknown HMPS preset {name!r}; known: 'default', 'paper'")

    @classmethod
    def from_config(cls, cfg: Any, **overrides: Any) -> "HMPSParams":
        """From a :class:`voxel.config.HMPSConfig` (absent keys take the preset's values)."""
        given = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name != "preset" and getattr(cfg, f.name) is not None}
        return cls.preset(cfg.preset, **(given | overrides))


@contextlib.contextmanager
def _numba_threads(n: int | None) -> Iterator[None]:
    """``n`` numba threads (all if None) and one BLAS thread for the block.

    The solvers alternate numba's parallel kernels with numpy vector products (CG's dots and
    norms); OpenBLAS's own threads then spin against numba's on the same cores.  Measured on
    the 2-core VM (2026-12-15), the full beam's multigrid Newton solve at 1x: 1.60 s with
    OpenBLAS's 2 threads, 0.74 s with one (a 65 k-entry dot 1 ms against 30 us).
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


@dataclass
class _Arrays:
    """Work arrays of one solve (padded grid G, particles N, chunks C), structure of arrays."""

    u: np.ndarray  # (3, G)
    v: np.ndarray  # (3, G)
    Q: np.ndarray  # (9, G)
    H: np.ndarray  # (9, N) displacement gradient of the last pass 1
    vol_g: np.ndarray  # (G,)
    W: np.ndarray  # (N,)
    DE: np.ndarray  # (3, N)
    Uart: np.ndarray  # (N,)
    f: np.ndarray  # (3, N)
    red: np.ndarray  # (C, N_RED)
    fext: np.ndarray  # (3, N)
    free: np.ndarray  # (3, N)
    minv: np.ndarray  # (N,)

    def particle_u(self, lat: Lattice) -> np.ndarray:
        """Displacements of the particles, (N, 3)."""
        return lat.from_grid(self.u)

    def set_particle_u(self, lat: Lattice, up: np.ndarray) -> None:
        """Set the particles' displacements from an (N, 3) array."""
        self.u[:, lat.gidx.astype(np.int64)] = up.T


def auto_precondition(model: VoxelModel) -> str:
    """The Newton-Krylov preconditioner ``precondition = "auto"`` picks for ``model``.

    *[decision]*, by measurement (2026-12-15, 2 threads, Newton to 1e-4 at 1x along an IESO
    sequence of 8 % removals, ``benchmarks/hmps_solvers.py --sequence``, RESULTS.md): the
    multigrid, except on plate-like models (at most :data:`numerics.stiffness.THIN` voxels thick)
    less than :data:`GMG_MIN_FILL` solid and on models of at most
    :data:`numerics.multigrid.COARSEST_DOFS` free DOFs, where ``K_0``'s sparse LU is cheaper.
    Full beam, multigrid / LU: 0.55 / 3.05 s solid, 0.92 / 1.49 s at fill 0.69, 1.73 / 2.61 s
    at 0.53, 1.55 / 1.01 s at 0.45, 0.81 / 1.78 s at 0.37, 1.18 / 0.57 s at 0.30; half corner
    block, multigrid / AMG: 0.40 / 6.36 s solid, 0.76 / 2.54 s at 0.29.  A 3D model less than
    :data:`GMG_MIN_FILL_3D` solid takes ``K_0``'s AMG (2026-12-17: the full block's 5.7 %
    design, its static solves 4.5x faster, measured there).
    """
    n_free = 3 * model.n_active_nodes - int(np.count_nonzero(model.effective_fixed))
    if n_free <= COARSEST_DOFS:
        return "lu"
    if min(model.shape) > THIN:
        return "gmg" if model.solid_count >= GMG_MIN_FILL_3D * model.n_voxels else "amg"
    return "gmg" if model.solid_count >= GMG_MIN_FILL * model.n_voxels else "lu"


#: A 3D design at least this fraction solid takes the voxel multigrid of ``K_0`` for the
#: judgement's rate, linear and eigenvalue solves (:func:`judge_precondition`); below it the
#: AMG.  Measured, one judgement at 10 000x of the half-block Case 1 run's designs refined to
#: the full block, 2 threads beside one 1-thread job, multigrid / AMG: 134 / 318 s solid,
#: 119 / 194 s at fill 0.60, 126 / 125 s at 0.37, 137 / 112 s at 0.22 (at half scale the
#: multigrid still wins at 0.22: 7.1 / 10.5 s; benchmarks/RESULTS.md, ninth session).
JUDGE_GMG_MIN_FILL_3D = 0.5


def judge_precondition(model: VoxelModel) -> str:
    """The ``K_0^-1`` of the arc length's solves, and of the stability judgement's rate, linear
    and eigenvalue solves where they do not take the Newton multigrid bound to the tangent
    (:data:`optimize.stability.TANGENT_MULTIGRID`: 3D designs under :data:`GMG_MIN_FILL_3D`
    solid, plates, or with that switch off): the voxel multigrid on 3D models at least :data:`JUDGE_GMG_MIN_FILL_3D`
    solid, else :class:`numerics.stiffness.Preconditioner`'s ``auto`` (LU on plate-like models,
    AMG in 3D).  The multigrid keeps the coarse grids' stiffness where the design is dense and
    loses thin members where it is not (as in :func:`auto_precondition`, at another crossover:
    these solves are on ``K_0``, preconditioned CG and LOBPCG, not Newton's)."""
    if min(model.shape) > THIN and model.solid_count >= JUDGE_GMG_MIN_FILL_3D * model.n_voxels:
        return "gmg"
    return "auto"


def _close_designs(a: VoxelModel, b: VoxelModel) -> bool:
    """Same grid, and at most :data:`REUSE_FRACTION` of ``b``'s solid voxels differ."""
    if a.shape != b.shape:
        return False
    return int(np.count_nonzero(a.solid != b.solid)) <= REUSE_FRACTION * max(b.solid_count, 1)


def _particle_index(lat: Lattice, entries: np.ndarray) -> np.ndarray:
    """Flat index into a (3, N) particle array of each flat node-grid-field index in ``entries``."""
    m = lat.model
    node_particle = np.full(m.n_nodes, -1, dtype=np.int64)
    node_particle[np.ravel_multi_index(lat.node.T, m.node_shape)] = np.arange(lat.n_particles)
    part = node_particle[entries // 3]
    if (part < 0).any():
        raise ValueError("a DOF of the numbering is on a node with no particle")
    return (entries % 3) * lat.n_particles + part


class _FreeView:
    """Chosen DOFs of a solve's particle arrays as one flat vector, and Hessian products on it.

    ``pidx`` indexes the (3, N) particle arrays (:func:`_particle_index`); the other arrays are
    the work arrays of :meth:`hessian`.
    """

    def __init__(self, backend: "HMPSBackend", lat: Lattice, arr: _Arrays, pidx: np.ndarray) -> None:
        G, N = lat.n_grid, lat.n_particles
        self.backend, self.lat, self.arr, self.pidx = backend, lat, arr, pidx
        self.gidx = lat.gidx.astype(np.int64)
        self.v = np.zeros((3, G))  # the direction on the padded grid
        self.dQ = np.zeros((9, G))
        self.dDE = np.zeros((3, N))
        self.still = np.zeros((3, G))  # no velocity: the force pass's power reductions are unused
        self.no_load = np.zeros((3, N))
        self.f = np.zeros((3, N))
        self.red = np.zeros_like(arr.red)
        self._full = np.zeros(3 * N)  # a vector on all particle components, zero off ``pidx``
        comp, part = np.divmod(pidx, N)
        self._gpos = comp * G + self.gidx[part]  # where each chosen entry sits in the padded (3, G) grid

    def gather(self, a: np.ndarray) -> np.ndarray:
        """The chosen entries of a (3, N) particle array, (n,) (a copy)."""
        return a.reshape(-1)[self.pidx]

    def _spread(self, x: np.ndarray) -> np.ndarray:
        self._full[self.pidx] = x
        return self._full.reshape(3, -1)

    def set_u(self, x: np.ndarray) -> None:
        """Put the displacements ``x`` (n,) [m] into ``arr.u`` (the other components zero)."""
        self.arr.u[:, self.gidx] = self._spread(x)

    def hessian(self, v: np.ndarray) -> np.ndarray:
        """``K_t v`` [N] on the chosen entries, ``v`` (n,) [m]: the Hessian of ``U + U_art`` at the
        state of the last pass 1 on ``arr`` (its ``H``), exactly: the linearised pass 1
        (:func:`hmps.kernels.tangent_pass`) and the force pass with no load.

        The direction is put straight into the padded grid and the result taken from the forces
        by two numba loops (the numpy scatter and gather cost 10 of the 33 ms of a product on
        the full block).  ``v`` off the chosen entries is zero: nothing else is ever written
        there.
        """
        lat, arr, mat = self.lat, self.arr, self.lat.model.material
        K.put(self.v.reshape(-1), self._gpos, np.ascontiguousarray(v, dtype=np.float64))
        rec = K.lattice_record(lat)
        # the linearised state: the direction as u, the state's H, the rates into dQ and dDE
        lin = K.state_record(arr)._replace(
            u=self.v, v=self.still, Q=self.dQ, DE=self.dDE, f=self.f, red=self.red,
            fext=self.no_load,
        )
        K.tangent_pass(rec, lin, mat.lam, mat.mu, self.backend._c_art(lat))
        K.force_pass(rec, lin)
        out = np.empty(self.pidx.size)
        K.take_negated(self.f.reshape(-1), self.pidx, out)
        return out


class HMPSBackend:
    """The HMPS particle solver as a :class:`voxel.backend.Backend` (registry name ``"hmps"``).

    Parameters
    ----------
    params : HMPSParams, optional
    **overrides
        Field overrides of ``params`` (so ``get_backend("hmps", tol=1e-6)`` works).
    """

    name = "hmps"

    def __init__(self, params: HMPSParams | None = None, **overrides: Any) -> None:
        params = params or HMPSParams()
        self.params = dataclasses.replace(params, **overrides) if overrides else params
        self._last: tuple[VoxelModel, Lattice] | None = None
        self._omega: dict[int, float] = {}  # id(lattice) -> omega_max, for the cached lattice
        self._precond: tuple[VoxelModel, Preconditioner] | None = None
        self._multigrid: tuple[VoxelModel, VoxelMultigrid] | None = None
        # restored by restore_held_state (a resumed run): the multigrid's lambda_max and the design it
        # was estimated on, and the design whose K_0^-1 was held (rebuilt when first needed)
        self._held_lmax: tuple[float, VoxelModel] | None = None
        self._held_pc: tuple[VoxelModel, str] | None = None

    # -- what carries from one design to the next ------------------------------------------
    def held_state(self) -> dict[str, np.ndarray]:
        """What this backend carries from one design to the next, as arrays: a resumed run
        restores it (:meth:`restore_held_state`) and so solves every later design as an
        uninterrupted run does, to the bit.

        ``mg_lmax`` (1,) and ``mg_lmax_source`` (nx, ny, nz) bool: the Newton multigrid's
        ``lambda_max`` estimate and the design it was estimated on (a close design reuses it,
        :meth:`_solve_preconditioner`); ``pc_solid`` (nx, ny, nz) bool and ``pc_kind`` (str): the
        design whose ``K_0^-1`` is held (a close design is preconditioned by it).  Empty before
        the first solve.
        """
        out: dict[str, np.ndarray] = {}
        lmax = self._lmax_held()
        if lmax is not None:
            out["mg_lmax"], out["mg_lmax_source"] = np.array([lmax[0]]), lmax[1].solid.copy()
        if self._precond is not None:
            out["pc_solid"], out["pc_kind"] = self._precond[0].solid.copy(), np.array(self._precond[1].kind)
        elif self._held_pc is not None:
            out["pc_solid"], out["pc_kind"] = self._held_pc[0].solid.copy(), np.array(self._held_pc[1])
        return out

    def restore_held_state(self, model: VoxelModel, state: dict[str, np.ndarray]) -> None:
        """Take over :meth:`held_state` of a backend that solved designs of ``model`` (the run's
        model: its grid, supports and loads; the state names its designs by their solids)."""
        if "mg_lmax" in state and "mg_lmax_source" in state:
            self._held_lmax = (float(state["mg_lmax"][0]), model.with_solid(state["mg_lmax_source"].astype(bool)))
        if "pc_solid" in state and "pc_kind" in state:
            self._held_pc = (model.with_solid(state["pc_solid"].astype(bool)), str(state["pc_kind"]))

    def _lmax_held(self) -> tuple[float, VoxelModel] | None:
        """The multigrid's ``lambda_max`` estimate in hand and the design it was estimated on."""
        if self._multigrid is not None:
            mg = self._multigrid[1]
            v, src = mg.fine_lmax, mg.lmax_source
            return None if v is None or src is None else (v, src)
        return self._held_lmax

    def _held_preconditioner(self) -> tuple[VoxelModel, Preconditioner] | None:
        """The held ``K_0^-1`` (a restored one built now, on its own design)."""
        if self._precond is None and self._held_pc is not None:
            m0, kind = self._held_pc
            self._held_pc = None
            self._precond = (m0, Preconditioner(m0, kind))
        return self._precond

    # -- lattice ------------------------------------------------------------------------
    def lattice(self, model: VoxelModel) -> Lattice:
        """The lattice of ``model`` (cached for the last model seen)."""
        if self._last is not None and self._last[0] is model:
            return self._last[1]
        p = self.params
        lat = build_lattice(model, r_e=p.r_e, weight_kind=p.weight, volume=p.volume)
        self._last = (model, lat)
        self._omega.clear()
        return lat

    def preconditioner(self, model: VoxelModel) -> Preconditioner:
        """``K_0^-1`` of ``model`` (LU or AMG by size, :class:`numerics.stiffness.Preconditioner`;
        cached for the last model seen): what the stability judgement's eigenvalue and rate
        solves and the arc length precondition with."""
        held = self._held_preconditioner()
        if held is not None and held[0] is model:
            return held[1]
        pc = Preconditioner(model, judge_precondition(model))
        self._precond = (model, pc)
        return pc

    def _solve_kind(self, model: VoxelModel) -> str:
        """The Newton-Krylov solve's preconditioner kind for ``model`` (``auto`` resolved)."""
        kind = self.params.precondition
        return auto_precondition(model) if kind == "auto" else kind

    def tangent_multigrid(self, model: VoxelModel) -> VoxelMultigrid | None:
        """The Newton-Krylov solve's voxel multigrid of ``model`` when its solves take one
        (``precondition`` "gmg", or "auto" where :func:`auto_precondition` picks it), else None.

        The stability judgement binds its fine level to the tangent of each state it
        eigen-solves or rate-solves there (:class:`optimize.stability.TangentModes`); each
        Newton solve binds its own Hessian again first, so sharing it changes no solve."""
        if self._solve_kind(model) != "gmg":
            return None
        pc = self._solve_preconditioner(model)
        return pc if isinstance(pc, VoxelMultigrid) else None

    def _solve_preconditioner(self, model: VoxelModel) -> Preconditioner | AdaptedPreconditioner | VoxelMultigrid:
        """The Newton-Krylov solve's preconditioner (``params.precondition``).

        The multigrid is this design's own (its set-up is 0.05 s on the full beam, 0.3 s on the
        full block), held for the last model seen; a design within :data:`REUSE_FRACTION` of
        the held one takes over its ``lambda_max`` estimate (8 Hessian products saved).
        ``K_0^-1`` (LU / AMG): this design's own if the backend has it, else the held one
        adapted when the designs differ in at most :data:`REUSE_FRACTION` of the solid
        voxels, else a fresh one (which the backend then holds).
        """
        kind = self._solve_kind(model)
        if kind == "gmg":
            held_mg = self._multigrid
            if held_mg is not None and held_mg[0] is model:
                return held_mg[1]
            # the held estimate serves a design close to the one it was *estimated* on, not to
            # the last one: along a run each step is close to the one before, but lambda_max
            # grows as holes appear (full beam K_0: 2.86 solid, 3.27 at fill 0.84, 3.63 at 0.69)
            lmax = self._lmax_held()
            reuse = lmax is not None and _close_designs(lmax[1], model)
            mg = VoxelMultigrid(model, dofs_of(model), lmax=lmax[0] if reuse else None, lmax_source=lmax[1] if reuse else None)
            self._multigrid = (model, mg)
            self._held_lmax = None
            return mg
        held = self._held_preconditioner()
        if held is not None and held[1].kind == kind:
            if held[0] is model:
                return held[1]
            if _close_designs(held[0], model):
                return AdaptedPreconditioner(held[1], model)
        pc = Preconditioner(model, kind)
        self._precond = (model, pc)
        return pc

    def omega_max(self, lat: Lattice) -> float:
        """Highest angular frequency of ``M^-1 K`` at the reference state [rad/s] (power iteration).

        The stiffness acts through the internal force, ``K x = -(f(eps x) - f(0)) / eps``
        (exact: the force is linear in ``u`` to first order and ``f(0) = 0``), iterated on
        ``M^-1/2 K M^-1/2`` from a seeded random start.  Cached for the lattice.
        """
        key = id(lat)
        if key in self._omega:
            return self._omega[key]
        arr = self._arrays(lat, 0.0)
        msq = np.sqrt(1.0 / arr.minv)
        y = np.random.default_rng(0).standard_normal((3, lat.n_particles)) * arr.free
        scale = lat.model.l0 * 1e-6  # probe amplitude: strains ~1e-6 keep the SVK force linear to 1e-6
        lam = 0.0
        for _ in range(self.params.power_iterations):
            norm = np.linalg.norm(y)
            if norm == 0.0:
                break
            y /= norm
            arr.set_particle_u(lat, (scale * y / msq).T)
            self.forces(lat, arr)
            Ky = -(arr.f / scale) / msq * arr.free
            lam = float((y * Ky).sum())  # Rayleigh quotient, rises towards lambda_max
            y = Ky
        omega = math.sqrt(max(lam, 0.0))
        if not omega > 0.0:
            raise HMPSDivergence("the stiffness estimate of the lattice is not positive; the model is a mechanism")
        self._omega[key] = omega
        return omega

    def time_step(self, model: VoxelModel) -> float:
        """``dt = courant l0 / c_p`` [s] (eq. 27)."""
        return self.params.courant * model.l0 / model.material.wave_speed

    def _arrays(self, lat: Lattice, load_factor: float) -> _Arrays:
        m = lat.model
        G, N = lat.n_grid, lat.n_particles
        fext = lat.node_field_to_particles(m.loads) * load_factor
        free = (~lat.node_field_to_particles(m.effective_fixed)).astype(np.float64)
        return _Arrays(
            u=np.zeros((3, G)),
            v=np.zeros((3, G)),
            Q=np.zeros((9, G)),
            H=np.zeros((9, N)),
            vol_g=lat.to_grid(lat.volume),
            W=np.zeros(N),
            DE=np.zeros((3, N)),
            Uart=np.zeros(N),
            f=np.zeros((3, N)),
            red=np.zeros((len(lat.chunk_i), K.N_RED)),
            fext=np.ascontiguousarray((fext * free).T),
            free=np.ascontiguousarray(free.T),
            minv=1.0 / (m.material.rho * lat.volume),
        )

    def _c_art(self, lat: Lattice) -> float:
        return DIM * self.params.E_art_ratio * lat.model.material.E / lat.S

    def stress(self, lat: Lattice, arr: _Arrays, want_art: bool) -> None:
        """Pass 1 on the current ``arr.u``."""
        mat = lat.model.material
        rec, st = K.lattice_record(lat), K.state_record(arr)
        K.stress_pass(rec, st, mat.lam, mat.mu, self._c_art(lat), want_art)

    def forces(self, lat: Lattice, arr: _Arrays, visc: float = 0.0, want_art: bool = False) -> np.ndarray:
        """Passes 1 and 2 on the current ``arr.u``; returns the per-block reductions."""
        self.stress(lat, arr, want_art)
        rec, st = K.lattice_record(lat), K.state_record(arr)
        K.force_pass(rec, st)
        if visc > 0.0:
            K.viscous_pass(rec, st, visc)
        return arr.red.sum(axis=0)

    # -- public helpers for tests and tools ---------------------------------------------
    def internal_force(self, model: VoxelModel, u_nodes: np.ndarray) -> np.ndarray:
        """Internal (elastic + artificial) force on every node for a displacement field [N].

        Parameters
        ----------
        model : VoxelModel
        u_nodes : ndarray, shape (nx+1, ny+1, nz+1, 3)
            Displacement [m] (values at inactive nodes are ignored).

        Returns
        -------
        ndarray, shape (nx+1, ny+1, nz+1, 3)
            ``-dU/du - dU_art/du`` at the particles, all components (supports not applied).
        """
        lat = self.lattice(model)
        arr = self._arrays(lat, 0.0)
        arr.free[:] = 1.0
        arr.set_particle_u(lat, lat.node_field_to_particles(u_nodes))
        self.forces(lat, arr)
        return lat.particles_to_node_field(arr.f.T)

    def energies(self, model: VoxelModel, u_nodes: np.ndarray) -> dict[str, Any]:
        """``U``, ``U_art`` [J] and the per-particle energy density ``W`` (node grid) of a displacement field."""
        lat = self.lattice(model)
        arr = self._arrays(lat, 0.0)
        arr.set_particle_u(lat, lat.node_field_to_particles(u_nodes))
        self.stress(lat, arr, True)
        return {"U": float(lat.volume @ arr.W), "U_art": float(arr.Uart.sum()), "W": lat.particles_to_node_field(arr.W)}

    def design_energies(self, model: VoxelModel, response: Response) -> np.ndarray:
        """The per-voxel values IESO ranks ``model``'s voxels by [J], shape (nx, ny, nz).

        ``sensitivity = "shares"``: ``response.element_energy`` (each voxel's share of its
        particles' ``V_i W_i``); ``"removal"``: :func:`hmps.removal.removal_energies` at
        ``response.u``, ``U_art`` included (half the first-order compliance change of removing
        the voxel, for loads that do not depend on the design).  Called once per design by
        the optimiser (not by every solve of a judgement: a removal pass is ~1 s per 35 000
        voxels on one thread).
        """
        if self.params.sensitivity == "shares":
            return response.element_energy
        from .removal import removal_energies

        with _numba_threads(self.params.threads):
            lat = self.lattice(model)
            return removal_energies(lat, response.u, self.params.volume, self._c_art(lat))

    def tangent_operator(self, model: VoxelModel, u_nodes: np.ndarray, entries: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """Products with the tangent stiffness (Hessian of ``U + U_art``) at a displacement field.

        Exact (:meth:`_FreeView.hessian`: the linearised pass 1 and the force pass, 0.84 of a
        force pass each); 1e-10 from central differences of the force and symmetric to
        round-off (tested).

        Parameters
        ----------
        model : VoxelModel
        u_nodes : ndarray, shape (nx+1, ny+1, nz+1, 3)
            The state [m] (an equilibrium, usually).
        entries : ndarray of int64, shape (n,)
            Flat indices into the node-grid field ``(nx+1, ny+1, nz+1, 3)`` of the vector's
            entries, all free components of active nodes (a FEM free-DOF numbering).

        Returns
        -------
        callable
            ``matvec(v)``: ``v`` of shape (n,) [m], the result ``K v`` [N] on the same entries.
        """
        lat = self.lattice(model)
        arr = self._arrays(lat, 0.0)
        free = arr.free.T
        arr.set_particle_u(lat, lat.node_field_to_particles(u_nodes) * free)
        with _numba_threads(self.params.threads):
            self.stress(lat, arr, False)  # H of the state
        try:
            pidx = _particle_index(lat, entries)
        except ValueError:
            pidx = None
        if pidx is None or (arr.free.reshape(-1)[pidx] == 0).any():
            raise ValueError("tangent_operator: an entry is not a free component of an active node")
        view = _FreeView(self, lat, arr, pidx)

        def matvec(v: np.ndarray) -> np.ndarray:
            with _numba_threads(self.params.threads):
                return view.hessian(v)

        return matvec

    def deformation_gradient(self, model: VoxelModel, u_nodes: np.ndarray) -> np.ndarray:
        """``F_i`` of every particle (node grid, shape (..., 3, 3)), computed in numpy (a reference)."""
        lat = self.lattice(model)
        up = lat.node_field_to_particles(u_nodes)
        ug = lat.to_grid(up).T  # (G, 3)
        bonded = lat.bonded().astype(np.float64)
        g = lat.gidx.astype(np.int64)
        offs = lat.off.astype(np.int64)
        du = ug[(g[:, None] + offs[None, :]) % lat.n_grid] - up[:, None, :]  # (N, K, 3)
        B = np.einsum("ik,k,ika,kb->iab", bonded, lat.wk, du, lat.r0)
        H = B @ lat.Ainv.T.reshape(-1, 3, 3)
        return lat.particles_to_node_field(np.eye(3) + H)

    # -- the solve ----------------------------------------------------------------------
    def solve(
        self,
        model: VoxelModel,
        load_factor: float = 1.0,
        initial: Response | None = None,
        callback: Callable[[int, float, float], None] | None = None,
        fallback: bool = True,
        relaxation: str | None = None,
    ) -> Response:
        """Relax ``model`` under ``load_factor`` times its loads to static equilibrium.

        Parameters
        ----------
        model : VoxelModel
        load_factor : float
            Multiplier of ``model.loads``.
        initial : Response, optional
            Warm start: particles present in both designs start from its displacement;
            new particles from the mean of their bonded neighbours that were present.
        callback : callable, optional
            ``callback(step, residual, compliance)`` every ``check_every`` steps (every
            iteration of the Newton-Krylov solve).
        fallback : bool
            Newton-Krylov only: relax with FIRE from the same start when Newton gives up at
            negative curvature (:data:`hmps.newton.MAX_NEGATIVE`).  Without it such a solve
            returns unconverged, ``info["criterion"] = "negative-curvature"`` (the stability
            judgement reads that as a state off the stable path).  A Newton solve that ends
            at its iteration cap without negative curvature always continues with FIRE.
        relaxation : {"fire", "kinetic", "newton"}, optional
            This solve's relaxation instead of ``params.relaxation`` (the stability
            judgement's ramps use Newton-Krylov whatever a run analyses with).

        Returns
        -------
        Response
            ``info``: steps, resets, residual, criterion, converged, U, U_art, wall_s,
            particles, bonds, dt, relaxation.

        Raises
        ------
        HMPSDivergence
            NaN/inf, or a residual ``divergence_ratio`` times above its start.
        """
        p = self.params
        if not (isinstance(load_factor, (int, float)) and math.isfinite(load_factor)):
            raise ValueError(f"load_factor must be a finite number, got {load_factor!r}")
        t0 = time.perf_counter()
        with _numba_threads(p.threads):
            lat = self.lattice(model)
            arr = self._arrays(lat, float(load_factor))
            if initial is not None:
                self._warm_start(lat, arr, initial)
            how = relaxation or p.relaxation
            result = self._relax(lat, arr, callback, fallback, how) | {"relaxation": how}
            self.stress(lat, arr, True)
        return self._response(lat, arr, float(load_factor), result, time.perf_counter() - t0)

    def solve_path(
        self,
        model: VoxelModel,
        load_factors: Sequence[float],
        initial: Response | None = None,
        relaxation: str | None = None,
        stop_on_failure: bool = True,
    ) -> list[Response]:
        """Equilibria along a load path, each solve started from the last.

        The start of each solve after the first two is the secant extrapolation of the last
        two equilibria to its load (a predictor; measured on the full beam, 0 -> 18 000x in 10
        increments: 3 Newton iterations and 10-13 CG per increment against 5 and ~23 cold, and
        FIRE 77-160 steps against ~560); the first starts from ``initial`` (or rest), the
        second from the first scaled by the load ratio.  With Newton-Krylov the design's
        ``K_0^-1`` is set up once for the whole path.

        Parameters
        ----------
        model : VoxelModel
        load_factors : sequence of float
            Load factors in the order to visit them (any order; monotonic paths converge fastest).
        initial : Response, optional
            The start of the first solve.
        relaxation : {"fire", "kinetic", "newton"}, optional
            Instead of ``params.relaxation``.
        stop_on_failure : bool
            Stop after the first solve that does not converge (the states after it would
            start from a non-equilibrium); its response is the last in the list.

        Returns
        -------
        list of Response
            One per load factor visited, in order.
        """
        factors = [float(a) for a in load_factors]
        if not factors or not all(math.isfinite(a) for a in factors):
            raise ValueError(f"a load path needs one or more finite load factors, got {load_factors!r}")
        out: list[Response] = []
        start = initial
        for k, a in enumerate(factors):
            r = self.solve(model, load_factor=a, initial=start, relaxation=relaxation)
            out.append(r)
            if not r.converged and stop_on_failure:
                log.warning("load path of %s: the solve at %gx did not converge; the path stops there", model.name, a)
                break
            if k + 1 < len(factors):
                nxt = factors[k + 1]
                if len(out) >= 2 and out[-2].load_factor != a:
                    t = (nxt - a) / (a - out[-2].load_factor)
                    u = r.u + t * (r.u - out[-2].u)  # secant predictor
                elif a != 0.0:
                    u = r.u * (nxt / a)  # the first increment: proportional
                else:
                    u = r.u
                start = Response(u=u, element_energy=r.element_energy, compliance=r.compliance, strain_energy=r.strain_energy, load_factor=nxt, converged=True, active=r.active)
        return out

    def limit_point(self, model: VoxelModel, start: float, max_factor: float, bifurcations: bool = True, step: float = 0.1) -> LimitPointResult:
        """The first limit point (or, with ``bifurcations``, bifurcation) on the equilibrium path.

        Arc-length path following on the HMPS energy (:func:`hmps.arclength.follow_path`) from
        the Newton-Krylov equilibrium at ``start`` x the loads: exact Hessian products,
        ``K_0^-1`` preconditioning, MINRES on the bordered system.

        Parameters
        ----------
        model : VoxelModel
        start : float
            Load factor of the first point (in the stable range, e.g. half the expected limit).
        max_factor : float
            Give up (kind "none") above this load factor.
        bifurcations : bool
            Track the lowest eigenvalue of ``(K_t, K_ref)`` (``K_ref`` the Hessian at zero
            displacement: the judgement's pencil) at every point (one LOBPCG each) and
            report where it turns negative while the load still rises: the bifurcation a
            perfectly symmetric model passes on its symmetric branch.
        step : float
            First arc length as the displacement of a ``step`` x ``start`` load increment.

        Returns
        -------
        LimitPointResult
            ``points[k].x`` are free-DOF vectors of :meth:`preconditioner`'s numbering.
        """
        if not (isinstance(start, (int, float)) and isinstance(max_factor, (int, float)) and 0.0 < start < max_factor and math.isfinite(max_factor)):
            raise ValueError(f"limit_point needs 0 < start < max_factor (finite load factors), got {start!r}, {max_factor!r}")
        if not np.any(model.loads[~model.effective_fixed] != 0.0):
            raise ValueError(f"{model.name}: no load on a free component: there is no path to follow")
        first = self.solve(model, load_factor=start, relaxation="newton")
        if not first.converged:
            raise HMPSDivergence(f"{model.name}: the static solve at {start:g}x (the start of the path) did not converge")
        with _numba_threads(self.params.threads):
            lat = self.lattice(model)
            arr = self._arrays(lat, 0.0)  # no external force in the kernels: R = f_int + lambda q below
            pc = self.preconditioner(model)
            view = self._free_view(lat, arr, pc)
            q = view.gather(np.ascontiguousarray(lat.node_field_to_particles(model.loads).T) * arr.free)
            hessian = view.hessian

            def residual(x: np.ndarray, lam: float) -> np.ndarray:
                view.set_u(x)
                self.forces(lat, arr)
                return view.gather(arr.f) + lam * q

            lowest = None
            if bifurcations:
                scale = float(pc.K0.diagonal().mean())  # LOBPCG's tolerance is absolute: a pencil of order 1
                # the reference pencil (K_t, K_ref), K_ref the Hessian at zero displacement, as the
                # judgement's (optimize.stability.EIG_PENCIL): in (K_t, K_0) the E_art particle
                # modes form a cluster at ~0.08 that can hide a structural mode below it; the
                # signs, and so the bifurcation, are the same in both (Sylvester)
                arr0 = self._arrays(lat, 0.0)
                self.stress(lat, arr0, False)  # H at zero displacement
                view0 = self._free_view(lat, arr0, pc)
                B = sla.LinearOperator((pc.n, pc.n), matvec=lambda v: view0.hessian(np.ravel(v)) / scale, dtype=np.float64)
                n = pc.n
                rng = np.random.default_rng(0)
                prev: list[np.ndarray | None] = [None]

                def lowest() -> tuple[float, np.ndarray]:
                    A = sla.LinearOperator((n, n), matvec=lambda v: hessian(np.ravel(v)) / scale, dtype=np.float64)
                    M = sla.LinearOperator((n, n), matvec=lambda r: scale * pc.solve(np.ravel(r)), dtype=np.float64)
                    # from the last point's mode with a seeded random part (antisymmetric modes stay reachable)
                    vals, vecs = lowest_eigenpairs(A, B, start_block(n, 1, rng, prev[0], mix=0.1), M, tol=1e-4, maxiter=300)
                    prev[0] = vecs
                    return float(vals[0]), vecs[:, 0]

            x0 = view.gather(np.ascontiguousarray(lat.node_field_to_particles(first.u).T))
            residual(x0, start)
            t0 = pc.solve(q)
            dl = step * start * float(np.linalg.norm(t0))
            return follow_path(residual, hessian, pc.solve, q, x0, start, dl, max_factor, lowest)

    def _warm_start(self, lat: Lattice, arr: _Arrays, initial: Response) -> None:
        if initial.u.shape != lat.model.node_shape + (3,):
            raise ValueError(f"initial response is on node grid {initial.u.shape[:3]}, the model's is {lat.model.node_shape}")
        free = arr.free.T
        up = lat.node_field_to_particles(initial.u) * free
        if initial.active is not None:
            known = lat.node_field_to_particles(initial.active)
        else:  # backends always set it; without it, a free particle at exactly zero is new
            known = np.any(up != 0.0, axis=1) | np.all(free == 0.0, axis=1)
        if not known.all():
            up = _fill_new_particles(lat, up, known) * free
        arr.set_particle_u(lat, up)

    def _relax(self, lat: Lattice, arr: _Arrays, callback: Callable | None, fallback: bool, relaxation: str) -> dict[str, Any]:
        if not np.any(arr.fext):
            raise ValueError("the model has no load on a free component at this load factor")
        if relaxation == "newton":
            if self.params.convergence != "residual":
                raise ValueError("HMPS: the Newton-Krylov relaxation stops on the residual; convergence must be 'residual'")
            return self._newton(lat, arr, callback, fallback)
        if relaxation not in ("fire", "kinetic"):
            raise ValueError(f"HMPS relaxation must be 'fire', 'kinetic' or 'newton', got {relaxation!r}")
        return self._explicit(lat, arr, callback, relaxation)

    def _explicit(self, lat: Lattice, arr: _Arrays, callback: Callable | None, relaxation: str, max_steps: int | None = None) -> dict[str, Any]:
        """FIRE or kinetic damping from ``arr.u`` (at rest), at most ``max_steps`` (``params.max_steps``) steps."""
        p = self.params
        cap = p.max_steps if max_steps is None else max(1, int(max_steps))
        dt_md = self.time_step(lat.model)
        visc = p.nu_mps * 2.0 * DIM / (lat.lam_mps * lat.n0)  # eq. 21: f = m nu 2d/(lam n0) sum w (v_j - v_i)
        fnorm = float(np.linalg.norm(arr.fext))
        if relaxation == "fire":
            dt_max = p.fire_dt_max * dt_md if p.fire_dt_max is not None else p.fire_stability_fraction * 2.0 / self.omega_max(lat)
        else:
            dt_max = dt_md
        dt = dt_max
        alpha = p.fire_alpha_start
        n_pos = 0
        resets = 0
        ke_prev = 0.0
        res0 = None
        c_hist: list[float] = []
        criterion = "max_steps"
        converged = False
        residual = math.nan
        bar = _progress_bar(p)
        step = 0
        try:
            while True:
                fv, mvv, ffm, res2, _ = self.forces(lat, arr, visc)
                residual = math.sqrt(res2) / fnorm
                if not math.isfinite(residual) or not math.isfinite(mvv):
                    raise HMPSDivergence(f"HMPS diverged at step {step}: the forces are not finite; lower courant (now {p.courant:g})")
                if res0 is None:
                    res0 = max(1.0, residual)
                elif residual > p.divergence_ratio * res0:
                    raise HMPSDivergence(
                        f"HMPS diverged at step {step}: residual {residual:.3g} exceeds {p.divergence_ratio:g} x its start; "
                        f"lower courant (now {p.courant:g}) or E_art_ratio"
                    )
                if p.convergence == "residual" and residual <= p.tol:
                    criterion, converged = "residual", True
                    break
                if step % p.check_every == 0:
                    C = float((arr.fext.T * arr.particle_u(lat)).sum())
                    if callback is not None:
                        callback(step, residual, C)
                    if bar is not None:
                        bar.update(step - bar.n)
                        bar.set_postfix(residual=f"{residual:.2e}")
                    if p.convergence == "paper" and step > 0:
                        done, why = self._paper_check(lat, arr, c_hist, C, step)
                        if done:
                            criterion, converged = why, True
                            break
                if step >= cap:
                    break
                if relaxation == "fire":
                    if step == 0:
                        keep, mix = 1.0, 0.0
                    elif fv > 0.0:
                        keep, mix = 1.0 - alpha, alpha * math.sqrt(mvv / ffm) if ffm > 0 else 0.0
                        n_pos += 1
                        if n_pos > p.fire_n_min:
                            dt = min(dt * p.fire_f_inc, dt_max)
                            alpha *= p.fire_f_alpha
                    else:
                        keep, mix = 0.0, 0.0
                        dt *= p.fire_f_dec
                        alpha = p.fire_alpha_start
                        n_pos = 0
                        resets += 1
                    K.integrate(lat.chunk_i, lat.chunk_len, lat.chunk_g, arr.f, arr.minv, arr.u, arr.v, dt, keep, mix)
                else:
                    ke = K.integrate(lat.chunk_i, lat.chunk_len, lat.chunk_g, arr.f, arr.minv, arr.u, arr.v, dt, 1.0, 0.0)
                    if ke < ke_prev:
                        K.undo_and_stop(lat.chunk_i, lat.chunk_len, lat.chunk_g, arr.u, arr.v, dt)
                        resets += 1
                        ke_prev = 0.0
                    else:
                        ke_prev = ke
                step += 1
        finally:
            if bar is not None:
                bar.close()
        if not converged:
            log.warning(
                "HMPS did not converge in %d steps (residual %.3g, criterion %s); the result is flagged converged=False",
                step, residual, p.convergence,
            )
        return {"steps": step, "resets": resets, "residual": residual, "criterion": criterion, "converged": converged, "dt": dt_md, "dt_max": dt_max}

    def _newton(self, lat: Lattice, arr: _Arrays, callback: Callable | None, fallback: bool = True) -> dict[str, Any]:
        """Newton-Krylov to the residual ``tol`` (:func:`hmps.newton.newton_krylov`) from ``arr.u``."""
        m = lat.model
        fnorm = float(np.linalg.norm(arr.fext))
        pc = self._solve_preconditioner(m)
        view = self._free_view(lat, arr, pc)
        if isinstance(pc, VoxelMultigrid):
            pc.bind(view.hessian)  # the fine level smooths HMPS's own tangent
        fext = view.gather(arr.fext)
        vol = lat.volume

        def force(x: np.ndarray) -> tuple[np.ndarray, float]:
            view.set_u(x)
            self.forces(lat, arr, want_art=True)  # the energy of the line search needs U_art
            return view.gather(arr.f), float(vol @ arr.W) + float(arr.Uart.sum()) - float(fext @ x)

        def report(it: int, res: float, x: np.ndarray) -> None:
            if callback is not None:
                callback(it, res, float(fext @ x))

        x0 = view.gather(np.ascontiguousarray(arr.particle_u(lat).T))
        try:
            # the Hessian products are about the state of the last force evaluation
            out = newton_krylov(force, view.hessian, pc.solve, x0, fnorm, self.params.tol, report, max_passes=self.params.max_steps)
        except FloatingPointError as exc:
            raise HMPSDivergence(f"HMPS Newton-Krylov diverged: {exc}") from None
        view.set_u(out.x)
        info = {
            "steps": out.force_evaluations, "resets": 0, "residual": out.residual, "criterion": "residual" if out.converged else "max_iterations",
            "converged": out.converged, "dt": None, "dt_max": None, "newton_iterations": out.iterations, "krylov_iterations": out.krylov,
            "force_evaluations": out.force_evaluations, "negative_curvature": out.negative_curvature, "unstable": out.unstable,
            "precondition": pc.kind, "precondition_s": pc.setup_s, "fallback": "", "initial_residual": out.initial_residual,
        }
        if out.capped:  # the user's work cap: no FIRE after it
            info["criterion"] = "max_steps"
            log.warning("HMPS Newton-Krylov stopped at max_steps = %d force passes and Hessian products (residual %.3g); the result is flagged converged=False", self.params.max_steps, out.residual)
            return info
        if out.converged:
            if out.negative_curvature and not out.unstable:
                # a user's analysis is warned; the stability judgement (fallback off) judges the path
                # itself, and meeting negative curvature on its ramps is what it looks for
                (log.warning if fallback else log.info)(
                    "HMPS Newton-Krylov met negative curvature on its way (%d steps) and went on down the energy to this equilibrium: "
                    "it may lie on another branch than the one the start was on (a snap-through); judge the load path to know", out.negative_curvature)
            if out.unstable and fallback:  # the stability judgement (fallback off) reads the flag itself
                log.warning("HMPS Newton-Krylov: the equilibrium at this load is unstable (negative curvature in its last step: past a limit or bifurcation)")
            return info
        if out.gave_up and not fallback:
            info["criterion"] = "negative-curvature"
            return info
        # not convex here (or no convergence): FIRE from the same start, as the explicit solve would
        log.info("HMPS Newton-Krylov %s after %d iterations (residual %.3g): FIRE from the start", "met negative curvature" if out.gave_up else "did not converge", out.iterations, out.residual)
        view.set_u(x0)
        arr.v[:] = 0.0
        used = out.force_evaluations + out.krylov
        fire = self._explicit(lat, arr, callback, "fire", self.params.max_steps - used)  # what is left of the cap
        return info | {"steps": out.force_evaluations + fire["steps"], "resets": fire["resets"], "residual": fire["residual"], "criterion": fire["criterion"],
                       "converged": fire["converged"], "dt": fire["dt"], "dt_max": fire["dt_max"], "force_evaluations": out.force_evaluations + fire["steps"],
                       "unstable": False, "fallback": "fire"}

    def _free_view(self, lat: Lattice, arr: _Arrays, pc: Preconditioner | AdaptedPreconditioner) -> _FreeView:
        """The free DOFs of ``pc.dofs`` (the K_0 numbering) as a view of a solve's particle arrays."""
        m = lat.model
        return _FreeView(self, lat, arr, _particle_index(lat, pc.dofs.from_grid(np.arange(m.n_nodes * 3).reshape(m.node_shape + (3,)))))

    def _paper_check(self, lat: Lattice, arr: _Arrays, c_hist: list[float], C: float, step: int) -> tuple[bool, str]:
        """The paper's rule at a check step: compliance change <= 0.1 % and |C - 2V|/C <= 10 %; change only after 2000 steps."""
        p = self.params
        c_hist.append(C)
        if len(c_hist) < 2 or C == 0.0:
            return False, ""
        change = abs(C - c_hist[-2]) / abs(C)
        if change > p.paper_change_tol:
            return False, ""
        if step >= p.paper_switch_step:
            return True, "paper-change"
        self.stress(lat, arr, True)
        V = float(lat.volume @ arr.W) + float(arr.Uart.sum())
        return abs(C - 2.0 * V) / abs(C) <= p.paper_balance_tol, "paper"

    def _response(self, lat: Lattice, arr: _Arrays, load_factor: float, result: dict[str, Any], wall: float) -> Response:
        m = lat.model
        up = arr.particle_u(lat)
        u_nodes = lat.particles_to_node_field(up)
        U = float(lat.volume @ arr.W)
        U_art = float(arr.Uart.sum())
        C = float((arr.fext.T * up).sum())
        share = lat.volume * arr.W / lat.node_field_to_particles(m.solid_per_node).astype(np.float64)
        share_nodes = lat.particles_to_node_field(share)
        nx, ny, nz = m.shape
        Ue = np.zeros(m.shape)
        for dx, dy, dz in CORNERS:
            Ue += share_nodes[dx : dx + nx, dy : dy + ny, dz : dz + nz]
        Ue *= m.solid
        info = result | {"U": U, "U_art": U_art, "wall_s": wall, "particles": lat.n_particles, "bonds": lat.n_bonds}
        return Response(u=u_nodes, element_energy=Ue, compliance=C, strain_energy=U, load_factor=load_factor, converged=result["converged"], info=info, active=m.active_nodes)


def _fill_new_particles(lat: Lattice, up: np.ndarray, known: np.ndarray, sweeps: int = 4) -> np.ndarray:
    """Give particles absent from the previous design the mean displacement of their known bonded neighbours."""
    up = up.copy()
    known = known.copy()
    bonded = lat.bonded()
    nbr = _neighbour_table(lat)  # (N, K) particle index or -1
    for _ in range(sweeps):
        new = np.flatnonzero(~known)
        if new.size == 0:
            break
        idx = nbr[new]
        ok = bonded[new] & (idx >= 0)
        ok &= known[np.where(idx >= 0, idx, 0)]
        cnt = ok.sum(axis=1)
        has = cnt > 0
        s = np.einsum("nk,nkc->nc", ok, up[np.where(idx >= 0, idx, 0)])
        up[new[has]] = s[has] / cnt[has, None]
        known[new[has]] = True
    return up


def _neighbour_table(lat: Lattice) -> np.ndarray:
    """Particle index of each stencil neighbour, int64 (N, K), -1 where no particle."""
    where = np.full(lat.n_grid, -1, dtype=np.int64)
    g = lat.gidx.astype(np.int64)
    where[g] = np.arange(lat.n_particles)
    return where[(g[:, None] + lat.off.astype(np.int64)[None, :]) % lat.n_grid]


def _progress_bar(p: HMPSParams):  # noqa: ANN202
    if not p.progress:
        return None
    from tqdm import tqdm

    # no total: the step count is not known ahead; only on a terminal (in a log a bar is text
    # that an error line after it would share: issue 26)
    return tqdm(unit="step", desc="HMPS", leave=False, disable=not sys.stderr.isatty())
