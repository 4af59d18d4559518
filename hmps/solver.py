"""The HMPS backend: static equilibrium of the HMPS energy for the optimiser and the judgement.

``HMPSBackend(params).solve(model, load_factor, initial)`` implements the ``Backend``
protocol (docs/formulation.md §2) and declares the capabilities of :mod:`voxel.backend`
(tangent products, a shared ``K_0^-1``, held state, its own ranking, its ramp options).  It
holds what one solve hands the next (the last design's lattice and preconditioners) and
delegates the method to the modules that own it:

* the settings: :mod:`hmps.params`;
* the lattice of particles: :mod:`hmps.lattice`;
* the state of a solve, its energy, forces and tangent products: :mod:`hmps.state` (over the
  numba passes of :mod:`hmps.kernels` and the one energy of :mod:`hmps.energy`);
* the relaxation *[decision: Newton-Krylov default]*: Newton-Krylov on the HMPS energy
  (:mod:`hmps.newton`, 2.2-14x faster than FIRE on the benchmark cases, ``docs/hmps.md``), or
  the explicit FIRE and *[paper]* kinetic damping with their stopping rules
  (:mod:`hmps.relaxation`);
* the preconditioner each solve takes: :mod:`hmps.preconditioning`;
* path following to limit points and bifurcations: :mod:`hmps.arclength`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import zlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import scipy.sparse.linalg as sla

from voxel.model import VoxelModel
from voxel.response import Response

from numerics.eigen import lowest_eigenpairs, start_block
from numerics.multigrid import VoxelMultigrid
from numerics.precondition import Preconditioner

from .arclength import LimitPointResult, follow_path
from .lattice import Lattice, build_lattice
from .newton import solve_state
from .params import HMPSDivergence, HMPSParams, numba_threads
from .preconditioning import Preconditioners, auto_precondition
from .relaxation import explicit, omega_max, time_step
from .state import (
    State,
    TangentWork,
    c_art,
    forces,
    free_view,
    new_state,
    particle_index,
    response,
    stress,
    warm_start,
)

log = logging.getLogger(__name__)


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
        self._pcs = Preconditioners()  # the last design's K_0^-1 and multigrid
        #: the tangent operators' shared arrays (:meth:`_tangent_work`): the lattice, the entries'
        #: shape and checksum, the work
        self._tangent: tuple[Lattice, tuple[tuple[int, ...], int], TangentWork] | None = None

    # -- what carries from one design to the next ------------------------------------------
    def held_state(self) -> dict[str, np.ndarray]:
        """What this backend carries from one design to the next, as arrays
        (:meth:`hmps.preconditioning.Preconditioners.held_state`): a resumed run restores it
        (:meth:`restore_held_state`) and so solves every later design as an uninterrupted run
        does, to the bit."""
        return self._pcs.held_state()

    def restore_held_state(self, model: VoxelModel, state: dict[str, np.ndarray]) -> None:
        """Take over :meth:`held_state` of a backend that solved designs of ``model`` (the run's
        model: its grid, supports and loads; the state names its designs by their solids)."""
        self._pcs.restore(model, state)

    # -- lattice ------------------------------------------------------------------------
    def lattice(self, model: VoxelModel) -> Lattice:
        """The lattice of ``model`` (cached for the last model seen)."""
        if self._last is not None and self._last[0] is model:
            return self._last[1]
        p = self.params
        # the last design's arrays go first: its lattice, its tangents' work, and the solve
        # state the multigrid's fine level is bound to
        self._last = self._tangent = None
        self._pcs.release_operators()
        lat = build_lattice(model, r_e=p.r_e, weight_kind=p.weight, volume=p.volume)
        self._last = (model, lat)
        self._omega.clear()
        return lat

    def preconditioner(self, model: VoxelModel) -> Preconditioner:
        """``K_0^-1`` of ``model`` (LU or AMG by size,
        :class:`numerics.precondition.Preconditioner`;
        cached for the last model seen): what the stability judgement's eigenvalue and rate
        solves and the arc length precondition with."""
        return self._pcs.for_judgement(model)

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
        pc = self._pcs.for_solve(model, "gmg")
        return pc if isinstance(pc, VoxelMultigrid) else None

    # -- the state of a solve and its passes -------------------------------------------------
    def omega_max(self, lat: Lattice) -> float:
        """Highest angular frequency of ``M^-1 K`` of ``lat`` at rest [rad/s]
        (:func:`hmps.relaxation.omega_max`; cached for the lattice)."""
        key = id(lat)
        if key not in self._omega:
            self._omega[key] = omega_max(lat, self.params, self.c_art(lat))
        return self._omega[key]

    def time_step(self, model: VoxelModel) -> float:
        """``dt = courant l0 / c_p`` [s] (eq. 27)."""
        return time_step(model, self.params)

    def state(self, lat: Lattice, load_factor: float) -> State:
        """A solve's state at rest (:func:`hmps.state.new_state`)."""
        return new_state(lat, load_factor)

    def c_art(self, lat: Lattice) -> float:
        """The oscillation-suppression stiffness of ``lat`` with these settings [Pa/m^2]."""
        return c_art(lat, self.params.E_art_ratio)

    def stress(self, lat: Lattice, arr: State, want_art: bool) -> None:
        """Pass 1 on the current ``arr.u`` (:func:`hmps.state.stress`)."""
        stress(lat, arr, self.c_art(lat), want_art)

    def forces(
        self, lat: Lattice, arr: State, visc: float = 0.0, want_art: bool = False
    ) -> np.ndarray:
        """Passes 1 and 2 on the current ``arr.u``; returns the per-block reductions summed."""
        return forces(lat, arr, self.c_art(lat), visc, want_art)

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
        arr = self.state(lat, 0.0)
        arr.free[:] = 1.0
        arr.set_particle_u(lat, lat.node_field_to_particles(u_nodes))
        self.forces(lat, arr)
        return lat.particles_to_node_field(arr.f.T)

    def energies(self, model: VoxelModel, u_nodes: np.ndarray) -> dict[str, Any]:
        """``U``, ``U_art`` [J] and the per-particle energy density ``W`` (node grid) of a
        displacement field."""
        lat = self.lattice(model)
        arr = self.state(lat, 0.0)
        arr.set_particle_u(lat, lat.node_field_to_particles(u_nodes))
        self.stress(lat, arr, True)
        return {
            "U": float(lat.volume @ arr.W),
            "U_art": float(arr.Uart.sum()),
            "W": lat.particles_to_node_field(arr.W),
        }

    def ramp_options(self) -> dict[str, Any]:
        """Keyword arguments of a judgement's ramp solves: Newton-Krylov where the solves stop
        on the residual (the equilibria are the same as FIRE's at a fraction of the cost,
        :func:`optimize.stability.ramp_solver`), otherwise none."""
        return {"relaxation": "newton"} if self.params.convergence == "residual" else {}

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

        with numba_threads(self.params.threads):
            lat = self.lattice(model)
            return removal_energies(lat, response.u, self.params.volume, self.c_art(lat))

    def tangent_operator(
        self, model: VoxelModel, u_nodes: np.ndarray, entries: np.ndarray
    ) -> Callable[[np.ndarray], np.ndarray]:
        """Products with the tangent stiffness (Hessian of ``U + U_art``) at a displacement field.

        Exact (:meth:`hmps.state.FreeView.hessian`: the linearised pass 1 and the force pass, 0.84
        of a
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
        work = self._tangent_work(lat, entries)
        free = work.state.free.T
        with numba_threads(self.params.threads):
            view = work.operator(lat.node_field_to_particles(u_nodes) * free)

        def matvec(v: np.ndarray) -> np.ndarray:
            with numba_threads(self.params.threads):
                return view.hessian(v)

        return matvec

    def _tangent_work(self, lat: Lattice, entries: np.ndarray) -> TangentWork:
        """The work arrays the tangent operators of ``lat`` on ``entries`` share (kept for the
        last lattice and numbering asked for: the judgement asks for one numbering a design)."""
        key = (entries.shape, zlib.crc32(np.ascontiguousarray(entries, dtype=np.int64)))
        held = self._tangent
        if held is not None and held[0] is lat and held[1] == key:
            return held[2]
        self._tangent = None  # the last design's arrays go before the new ones are made
        try:
            pidx = particle_index(lat, entries)
        except ValueError:
            pidx = None
        free = (~lat.node_field_to_particles(lat.model.effective_fixed)).T.reshape(-1)
        if pidx is None or not free[pidx].all():
            raise ValueError("tangent_operator: an entry is not a free component of an active node")
        work = TangentWork(lat, pidx, self.c_art(lat))
        self._tangent = (lat, key, work)
        return work

    def deformation_gradient(self, model: VoxelModel, u_nodes: np.ndarray) -> np.ndarray:
        """``F_i`` of every particle (node grid, shape (..., 3, 3)), computed in numpy (a
        reference)."""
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
        with numba_threads(p.threads):
            lat = self.lattice(model)
            arr = self.state(lat, float(load_factor))
            if initial is not None:
                warm_start(lat, arr, initial)
            how = relaxation or p.relaxation
            result = self._relax(lat, arr, callback, fallback, how) | {"relaxation": how}
            self.stress(lat, arr, True)
        return response(lat, arr, float(load_factor), result, time.perf_counter() - t0)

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
            raise ValueError(
                f"a load path needs one or more finite load factors, got {load_factors!r}"
            )
        out: list[Response] = []
        start = initial
        for k, a in enumerate(factors):
            r = self.solve(model, load_factor=a, initial=start, relaxation=relaxation)
            out.append(r)
            if not r.converged and stop_on_failure:
                log.warning(
                    "load path of %s: the solve at %gx did not converge; the path stops there",
                    model.name,
                    a,
                )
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
                start = Response(
                    u=u,
                    element_energy=r.element_energy,
                    compliance=r.compliance,
                    strain_energy=r.strain_energy,
                    load_factor=nxt,
                    converged=True,
                    active=r.active,
                )
        return out

    def limit_point(
        self,
        model: VoxelModel,
        start: float,
        max_factor: float,
        bifurcations: bool = True,
        step: float = 0.1,
    ) -> LimitPointResult:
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
        if not (
            isinstance(start, (int, float))
            and isinstance(max_factor, (int, float))
            and 0.0 < start < max_factor
            and math.isfinite(max_factor)
        ):
            raise ValueError(
                f"limit_point needs 0 < start < max_factor (finite load factors), got {start!r}, "
                f"{max_factor!r}"
            )
        if not np.any(model.loads[~model.effective_fixed] != 0.0):
            raise ValueError(
                f"{model.name}: no load on a free component: there is no path to follow"
            )
        first = self.solve(model, load_factor=start, relaxation="newton")
        if not first.converged:
            raise HMPSDivergence(
                f"{model.name}: the static solve at {start:g}x (the start of the path) did not "
                "converge"
            )
        with numba_threads(self.params.threads):
            lat = self.lattice(model)
            # no external force in the kernels: R = f_int + lambda q below
            arr = self.state(lat, 0.0)
            pc = self.preconditioner(model)
            view = free_view(lat, arr, pc, self.c_art(lat))
            q = view.gather(
                np.ascontiguousarray(lat.node_field_to_particles(model.loads).T) * arr.free
            )
            hessian = view.hessian

            def residual(x: np.ndarray, lam: float) -> np.ndarray:
                view.set_u(x)
                self.forces(lat, arr)
                return view.gather(arr.f) + lam * q

            lowest = self._lowest_mode(lat, pc, hessian) if bifurcations else None
            x0 = view.gather(np.ascontiguousarray(lat.node_field_to_particles(first.u).T))
            residual(x0, start)
            t0 = pc.solve(q)
            dl = step * start * float(np.linalg.norm(t0))
            return follow_path(residual, hessian, pc.solve, q, x0, start, dl, max_factor, lowest)

    def _lowest_mode(
        self, lat: Lattice, pc: Preconditioner, hessian: Callable[[np.ndarray], np.ndarray]
    ) -> Callable[[], tuple[float, np.ndarray]]:
        """``lowest() -> (mu, mode)``: the lowest eigenpair of ``(K_t, K_ref)`` at the state of
        ``hessian`` (one LOBPCG from the last call's mode), the arc length's bifurcation test."""
        # LOBPCG's tolerance is absolute: a pencil of order 1
        scale = float(pc.K0.diagonal().mean())
        # the reference pencil (K_t, K_ref), K_ref the Hessian at zero displacement, as the
        # judgement's (optimize.tangent.EIG_PENCIL): in (K_t, K_0) the E_art particle
        # modes form a cluster at ~0.08 that can hide a structural mode below it; the
        # signs, and so the bifurcation, are the same in both (Sylvester)
        arr0 = self.state(lat, 0.0)
        self.stress(lat, arr0, False)  # H at zero displacement
        view0 = free_view(lat, arr0, pc, self.c_art(lat))
        B = sla.LinearOperator(
            (pc.n, pc.n), matvec=lambda v: view0.hessian(np.ravel(v)) / scale, dtype=np.float64
        )
        n = pc.n
        rng = np.random.default_rng(0)
        prev: list[np.ndarray | None] = [None]

        def lowest() -> tuple[float, np.ndarray]:
            A = sla.LinearOperator(
                (n, n), matvec=lambda v: hessian(np.ravel(v)) / scale, dtype=np.float64
            )
            M = sla.LinearOperator(
                (n, n), matvec=lambda r: scale * pc.solve(np.ravel(r)), dtype=np.float64
            )
            # from the last point's mode with a seeded random part (antisymmetric modes stay
            # reachable)
            vals, vecs = lowest_eigenpairs(
                A, B, start_block(n, 1, rng, prev[0], mix=0.1), M, tol=1e-4, maxiter=300
            )
            prev[0] = vecs
            return float(vals[0]), vecs[:, 0]

        return lowest

    def _relax(
        self, lat: Lattice, arr: State, callback: Callable | None, fallback: bool, relaxation: str
    ) -> dict[str, Any]:
        """Relax ``arr`` by ``relaxation``; its info (:func:`hmps.newton.solve_state`,
        :func:`hmps.relaxation.explicit`)."""
        p, c = self.params, self.c_art(lat)

        def fire(st: State, max_steps: int | None = None, how: str = "fire") -> dict[str, Any]:
            return explicit(lat, st, p, c, lambda: self.omega_max(lat), callback, how, max_steps)

        if not np.any(arr.fext):
            raise ValueError("the model has no load on a free component at this load factor")
        if relaxation == "newton":
            if self.params.convergence != "residual":
                raise ValueError(
                    "HMPS: the Newton-Krylov relaxation stops on the residual; convergence must "
                    "be 'residual'"
                )
            return solve_state(
                lat,
                arr,
                p,
                c,
                self._pcs.for_solve(lat.model, self._solve_kind(lat.model)),
                fire,
                callback,
                fallback,
            )
        if relaxation not in ("fire", "kinetic"):
            raise ValueError(
                f"HMPS relaxation must be 'fire', 'kinetic' or 'newton', got {relaxation!r}"
            )
        return fire(arr, None, relaxation)
