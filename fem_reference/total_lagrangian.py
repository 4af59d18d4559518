"""Total-Lagrangian voxel FEM with St Venant-Kirchhoff, the ``fem-tl`` backend
(docs/formulation.md §3).

Newton-Raphson with load increments: start with ``increments`` equal steps, halve an
increment that diverges (up to ``max_cuts`` times), grow the next one by 1.5x after one
that converged in at most 4 iterations; each increment converges to a relative residual
``||f_int - lambda f|| / ||lambda f|| <= newton_tol`` (1e-8).

A guard keeps the Newton among admissible states: a Newton step that would
invert a voxel (``det F <= 0`` at a corner, :func:`numerics.corners.min_jacobians`) is
halved, up to :data:`INVERSION_HALVINGS` times, and the increment is given up (cut) if it
still does.  St Venant-Kirchhoff is no material there (it softens in compression down to a
stretch of 1/sqrt(3) and stiffens again inverted), so an "equilibrium" reached through such
states is none.  Without the guard the corner block's tent pad at 10 000x had Newton wander
for 25 iterations per try (164 in all at scale 0.3), and at scale 0.2 "converge" onto a state
with ``det F = -1.47``; with it the solve stops at 8 193x (scale 0.3), short of the load,
and says why.  A rule giving up an increment whose residual made no new minimum in 4
iterations was tried and dropped: it also gave up the clamped arch's snap onto its remote
branch under load control (Newton passes residuals of 1-100 on its way there), which the
stability judgement must see, and it saved nothing on the block.

Element residuals and consistent tangents come from the numba kernel of
:mod:`fem_reference.kernels`; the same residual and tangent written as scikit-fem weak forms
(:func:`weak_form_residual`, :func:`weak_form_tangent`) are the executable specification the
kernel is tested against.  The Newton steps are solved as :class:`TotalLagrangianBackend`'s
``linear_solver`` says (3D: geometric-multigrid CG, with the LU for indefinite tangents).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse

from voxel.model import CORNERS, VoxelModel
from voxel.response import Response

from numerics.corners import corner_gradients, min_jacobians

from . import kernels as KN
from .assembly import (
    Dofs,
    FEMError,
    check_supported,
    dofs_of,
    lu_factor,
    nested_dissection,
    rigid_body_modes,
    solve_linear,
)
from .linear import SOLVERS, THIN_VOXELS, auto_solver
from .solvers import MultigridSolver

log = logging.getLogger(__name__)

#: Halvings of a Newton step that would invert a voxel before the increment is given up
#: (1/16 of the step: a step that must shrink further is no Newton step any more).
INVERSION_HALVINGS = 4
#: Largest relative residual of an iterative Newton-step solve.  1e-2: the corner block at
#: scale 0.3 on a 4 x 4 pad at 10 000x converges in the 4 Newton iterations of the exact
#: (LU) steps.
FORCING_MAX = 1e-2


@dataclass(eq=False)
class TLSystem:
    """Everything about a design that does not change during the Newton iterations.

    The tangent is assembled straight into its CSR data (:func:`kernels.tl_assemble`): no
    element matrices and no table of CSR positions are kept, and the pattern's index arrays
    are shared by every tangent.  A tangent takes ~2.9 KiB a voxel on the refined corner block
    (~248 entries of float64 data and int32 columns), and the peak of a fem-tl solve there
    grows by 3.8 KiB a voxel where it grew by 16.4 with element matrices, a table of their CSR
    positions and a spare pattern (``benchmarks/memory.py --stages tl --scales 0.5 1``).

    Attributes
    ----------
    model : VoxelModel
    dofs : Dofs
    corner_points : ndarray of int64, shape (Ne, 8)
        Mesh point of each element corner (VTK order).
    voxels : ndarray of int64, shape (Ne,)
        Flat voxel index of each element.
    indptr : ndarray of int32 (int64 past 2**31 - 1 entries), shape (n_free + 1,)
    indices : ndarray of int32, shape (nnz,)
        The condensed CSR pattern (:func:`kernels.tl_pattern`, the same as
        :func:`fem_reference.assembly.pattern_free`'s), columns sorted.
    rank : ndarray of uint8, shape (Np, 27)
        Where the columns of each neighbour begin in a point's rows (:func:`kernels.tl_pattern`).
    slab_start : ndarray of int64, shape (nx + 1,)
        The elements of voxel slab ``i`` (first voxel index ``i``) are
        ``slab_start[i]:slab_start[i + 1]`` (:func:`kernels.tl_assemble` runs slabs of one
        parity in parallel).
    dN : ndarray, shape (8, 8, 3)
        Reference gradients at the Gauss points [1/m].
    w : float
        Gauss weight x Jacobian [m^3].
    f_ref : ndarray, shape (n_free,)
        External force at load factor 1 on the free DOFs [N].
    dN_corner : ndarray, shape (8, 8, 3)
        Shape-function gradients at the corners (:func:`numerics.corners.corner_gradients`).
    """

    model: VoxelModel
    dofs: Dofs
    corner_points: np.ndarray
    voxels: np.ndarray
    indptr: np.ndarray
    indices: np.ndarray
    rank: np.ndarray
    slab_start: np.ndarray
    dN: np.ndarray
    w: float
    f_ref: np.ndarray
    dN_corner: np.ndarray
    _order: np.ndarray | None = None
    _mg: MultigridSolver | None = None

    @classmethod
    def build(cls, model: VoxelModel) -> TLSystem:
        """Precompute the system of ``model`` (checks that the supports hold every part)."""
        check_supported(model)
        dofs = dofs_of(model)
        voxels = np.flatnonzero(model.solid.ravel())
        corner_points = dofs.point_of[model.voxel_nodes()[voxels]]
        indptr, indices, rank = KN.tl_pattern(
            np.ascontiguousarray(model.solid),
            dofs.grid_nodes,
            dofs.point_of,
            dofs.free_index,
            dofs.n_free,
        )
        if indptr[-1] <= np.iinfo(np.int32).max:
            indptr = indptr.astype(np.int32)  # scipy's own choice; 4 B a row saved
        slab_start = np.searchsorted(
            voxels // (model.shape[1] * model.shape[2]), np.arange(model.shape[0] + 1)
        )
        dN, w = KN.reference_gradients(model.l0)
        f_ref = dofs.from_grid(model.loads)
        if not np.any(f_ref):
            raise FEMError("the loads act only on supported components: nothing to solve")
        return cls(
            model,
            dofs,
            corner_points,
            voxels,
            indptr,
            indices,
            rank,
            slab_start.astype(np.int64),
            dN,
            w,
            f_ref,
            corner_gradients(model.l0),
        )

    @property
    def order(self) -> np.ndarray | None:
        """The free DOFs' nested-dissection order for the sparse LU on 3D models (None:
        SuperLU's own ordering, kept on plate-like models, where nothing is to change);
        computed at the first LU, which a 3D solve by GMG-CG seldom needs."""
        if self._order is None and min(self.model.shape) > THIN_VOXELS:
            self._order = nested_dissection(self.model, self.dofs)
        return self._order

    def element_displacements(self, u_free: np.ndarray) -> np.ndarray:
        """Corner displacements of every element, (Ne, 8, 3), from the free-DOF vector."""
        return self._point_displacements(u_free)[self.corner_points]

    def _point_displacements(self, u_free: np.ndarray) -> np.ndarray:
        """Displacement of every mesh point, (Np, 3), 0 at the supported components [m]."""
        full = np.zeros(self.dofs.n_dofs)
        full[self.dofs.free] = u_free
        return full.reshape(-1, 3)

    def multigrid(self) -> MultigridSolver:
        """The design's geometric-multigrid CG (built at the first call, then kept)."""
        if self._mg is None:
            self._mg = MultigridSolver(self.model, self.dofs)
        return self._mg

    def min_jacobian(self, u_free: np.ndarray) -> float:
        """Smallest ``det F`` at the corners of the elements (``<= 0``: a voxel is inverted)."""
        return float(min_jacobians(self.element_displacements(u_free), self.dN_corner).min())

    def evaluate(
        self, u_free: np.ndarray, want_K: bool = True
    ) -> tuple[np.ndarray, scipy.sparse.csr_matrix | None, np.ndarray]:
        """Internal force (free DOFs) [N], the tangent (CSR, free DOFs) and element energies [J].

        Every tangent is a new matrix (its own data; the index arrays are the system's)."""
        mat = self.model.material
        fint = np.empty(self.dofs.n_free)
        We = np.empty(len(self.voxels))
        data = np.empty(len(self.indices) if want_K else 0)
        KN.tl_assemble(
            self._point_displacements(u_free),
            self.corner_points,
            self.slab_start,
            _PAIR_OFFSET,
            self.dofs.free_index,
            self.indptr,
            self.rank,
            self.dN,
            self.w,
            mat.lam,
            mat.mu,
            fint,
            data,
            We,
            want_K,
        )
        K = None
        if want_K:
            n = self.dofs.n_free
            K = scipy.sparse.csr_matrix((data, self.indices, self.indptr), shape=(n, n))
            K.has_sorted_indices = True
        return fint, K, We


#: Offset index (into :data:`numerics.stiffness.OFFSETS`, ``(dx+1) 9 + (dy+1) 3 + dz+1``) from
#: element corner ``a`` to corner ``b`` (VTK order, :data:`voxel.CORNERS`).
_PAIR_OFFSET = np.array(
    [[int(((d[0] + 1) * 3 + d[1] + 1) * 3 + d[2] + 1) for d in CORNERS - ca] for ca in CORNERS],
    dtype=np.int64,
)


class TotalLagrangianBackend:
    """Finite-deformation voxel FEM as a :class:`voxel.backend.Backend` (registry name
    ``"fem-tl"``).

    Parameters
    ----------
    newton_tol : float
        Relative residual of each increment (1e-8).
    max_newton_iterations : int
        Iterations before an increment counts as diverged and is cut.
    increments : int
        Initial number of equal load increments (1: the reference beam converges from zero
        to 18 000x in one increment of 5 iterations).
    max_cuts : int
        Halvings of an increment before giving up (``converged=False``).
    linear_solver, direct_max_dofs, cg_rtol
        As :class:`fem_reference.linear.LinearFEMBackend` (``auto``: the sparse LU on
        plate-like boxes; GMG-CG in 3D).  An iterative solve (``gmg``,
        ``amg``) runs to ``max(cg_rtol, min(FORCING_MAX, r))`` for a Newton residual ``r`` and
        falls back to the LU for a tangent on which CG meets negative curvature or stalls
        (past a limit or bifurcation point).
    """

    name = "fem-tl"

    def __init__(
        self,
        newton_tol: float = 1e-8,
        max_newton_iterations: int = 25,
        increments: int = 1,
        max_cuts: int = 10,
        linear_solver: str = "auto",
        direct_max_dofs: int = 300_000,
        cg_rtol: float = 1e-10,
    ) -> None:
        if not 0 < newton_tol < 1:
            raise ValueError(f"newton_tol must lie in (0, 1), got {newton_tol!r}")
        if linear_solver not in SOLVERS:
            raise ValueError(
                f"linear_solver must be one of {', '.join(map(repr, SOLVERS))}, got "
                f"{linear_solver!r}"
            )
        self.newton_tol = float(newton_tol)
        self.max_newton_iterations = int(max_newton_iterations)
        self.increments = int(increments)
        self.max_cuts = int(max_cuts)
        self.linear_solver = linear_solver
        self.direct_max_dofs = int(direct_max_dofs)
        self.cg_rtol = float(cg_rtol)
        self._last: tuple[VoxelModel, TLSystem] | None = None

    def system(self, model: VoxelModel) -> TLSystem:
        """The precomputed system of ``model`` (cached for the last model)."""
        if self._last is None or self._last[0] is not model:
            self._last = (model, TLSystem.build(model))
        return self._last[1]

    def _linear_solve(
        self,
        sys_: TLSystem,
        K: scipy.sparse.csr_matrix,
        rhs: np.ndarray,
        rtol: float,
        tm: dict[str, Any],
    ) -> np.ndarray:
        """One Newton step's ``K x = rhs``; an iterative solve to ``rtol`` falls back to the LU
        where CG meets negative curvature or does not converge.  Counts go into ``tm``."""
        t = time.perf_counter()
        method = (
            auto_solver(sys_.model, sys_.dofs.n_free, self.direct_max_dofs)
            if self.linear_solver == "auto"
            else self.linear_solver
        )
        x = None
        if method == "gmg":
            mg = sys_.multigrid()
            x, info = mg.solve(K, rhs, rtol)
            # the multigrid's fine operator holds K until the next solve binds another: let go
            # of it, so that the next Newton tangent is not assembled beside this one
            mg.mg.bind(_no_operator)
            tm["cg_iterations"] += info["cg_iterations"]
            if info["cg_status"] != "converged":
                log.debug(
                    "fem-tl: GMG-CG %s after %d iterations; solving by LU",
                    info["cg_status"],
                    info["cg_iterations"],
                )
                x = None
        elif method == "amg":
            x, info = solve_linear(
                K, rhs, "amg", rigid_body_modes(sys_.model, sys_.dofs), cg_rtol=rtol
            )
            tm["cg_iterations"] += info["cg_iterations"]
            if not info["cg_residual"] <= 10 * rtol:
                x = None
        if x is None:
            x = lu_factor(K, sys_.order).solve(rhs)
            tm["lu_solves"] += 1
        tm["solve_s"] += time.perf_counter() - t
        return x

    def newton(
        self, sys_: TLSystem, u: np.ndarray, lam: float
    ) -> tuple[np.ndarray, bool, list[float], dict]:
        """Newton-Raphson at load factor ``lam`` from ``u`` (free DOFs).

        Returns
        -------
        u, converged, residuals, timing
            ``residuals`` are the relative residuals before each iteration and after the last.
        """
        f = lam * sys_.f_ref
        fnorm = float(np.linalg.norm(f))
        res: list[float] = []
        tm: dict[str, Any] = {
            "assemble_s": 0.0,
            "solve_s": 0.0,
            "inverted": False,
            "cg_iterations": 0,
            "lu_solves": 0,
        }
        if sys_.min_jacobian(u) <= 0.0:
            tm["inverted"] = True  # a warm start from an inverted state
            return u, False, res, tm
        for it in range(self.max_newton_iterations + 1):
            t = time.perf_counter()
            fint, K, _ = sys_.evaluate(u, want_K=True)
            tm["assemble_s"] += time.perf_counter() - t
            R = fint - f
            r = float(np.linalg.norm(R)) / fnorm
            res.append(r)
            if not math.isfinite(r):
                return u, False, res, tm
            if r <= self.newton_tol:
                return u, True, res, tm
            if it == self.max_newton_iterations or (it >= 3 and r > 1e3):
                break
            try:
                # inexact Newton: the linear residual within min(FORCING_MAX, r) of |R| keeps the
                # outer convergence quadratic (Eisenstat-Walker's choice 2 with exponent 2)
                du = self._linear_solve(sys_, K, -R, max(self.cg_rtol, min(FORCING_MAX, r)), tm)
            except FEMError:
                break  # a singular tangent: cut the increment
            K = None  # not held while the next one is assembled
            for _ in range(INVERSION_HALVINGS + 1):
                if sys_.min_jacobian(u + du) > 0.0:
                    break
                du *= 0.5
            else:
                tm["inverted"] = True
                log.debug(
                    "fem-tl: every Newton step to load factor %.6g down to 1/%d inverts a voxel",
                    lam,
                    2**INVERSION_HALVINGS,
                )
                break
            u = u + du
        return u, False, res, tm

    def _failure_reason(self, target: float, inverted_last: bool) -> str:
        """Why the increment to load factor ``target`` failed after every cut."""
        reason = (
            f"increment to load factor {target:.6g} did not converge after {self.max_cuts} cuts"
        )
        if inverted_last:
            reason += (
                f" (its Newton steps invert voxels: at load factor {target:.6g} the "
                "load is too concentrated for the voxel model, "
                "whose St Venant-Kirchhoff voxels collapse in compression; spread it "
                "over a larger pad, e.g. the model's load_width)"
            )
        return reason

    def _march(
        self, sys_: TLSystem, u: np.ndarray, lam: float, load_factor: float, warm: bool
    ) -> tuple[np.ndarray, float, dict[str, Any]]:
        """Increments of Newton-Raphson from ``u`` (free dofs [m]) at ``lam`` to ``load_factor``
        (``warm``: ``u`` is a warm start), the step grown after easy increments and cut after
        failed ones; the last equilibrium, its load factor and the march's record (counts,
        residuals, times, ``converged`` and ``reason``)."""
        step = (load_factor - lam) / self.increments
        increments = newton_total = cuts = 0
        history: list[list[float]] = []
        t_asm = t_sol = 0.0
        cg_total = lu_total = 0
        converged = True
        reason = ""
        inverted_last = False
        while lam < load_factor * (1 - 1e-14) or (increments == 0 and warm):
            target = min(load_factor, lam + step) if step > 0 else load_factor
            u_try, ok, res, tm = self.newton(sys_, u, target)
            t_asm += tm["assemble_s"]
            t_sol += tm["solve_s"]
            cg_total += tm["cg_iterations"]
            lu_total += tm["lu_solves"]
            newton_total += max(len(res) - 1, 0)
            if not res:  # a warm start from an inverted state: start again from zero load
                log.info("fem-tl: the warm start has an inverted voxel; starting from zero load")
                cuts += 1
                u, lam, step = np.zeros_like(u), 0.0, load_factor / self.increments
                continue
            history.append(res)
            inverted_last = tm["inverted"]
            if ok:
                u, lam = u_try, target
                increments += 1
                if len(res) - 1 <= 4:
                    step *= 1.5
                if step == 0:
                    break
            else:
                cuts += 1
                if step == 0:  # a warm start at the same load failed: start again from zero load
                    u, lam, step = np.zeros_like(u), 0.0, load_factor / self.increments
                    continue
                step *= 0.5
                why = "inverts a voxel" if inverted_last else "diverged"
                log.info(
                    "fem-tl: increment to %.6g %s (residuals %s); cut to %.6g",
                    target,
                    why,
                    ", ".join(f"{r:.2e}" for r in res),
                    step,
                )
                if cuts > self.max_cuts or step <= 0:
                    converged = False
                    reason = self._failure_reason(target, inverted_last)
                    break
        return (
            u,
            lam,
            {
                "increments": increments,
                "newton_iterations": newton_total,
                "cuts": cuts,
                "history": history,
                "assemble_s": t_asm,
                "solve_s": t_sol,
                "cg_iterations": cg_total,
                "lu_solves": lu_total,
                "converged": converged,
                "reason": reason,
            },
        )

    def solve(
        self, model: VoxelModel, load_factor: float = 1.0, initial: Response | None = None
    ) -> Response:
        """Equilibrium at ``load_factor`` by incremental Newton-Raphson.

        ``initial`` warm-starts from a previous equilibrium: its displacement (nodes present
        in both designs; new nodes take the mean of their element neighbours) at its load
        factor, from which the increments continue to ``load_factor``.
        """
        t0 = time.perf_counter()
        if not (
            isinstance(load_factor, (int, float)) and math.isfinite(load_factor) and load_factor > 0
        ):
            raise ValueError(f"load_factor must be a finite number > 0, got {load_factor!r}")
        sys_ = self.system(model)
        u = np.zeros(sys_.dofs.n_free)
        lam = 0.0
        if initial is not None:
            u = _warm_start(sys_, initial)
            lam = min(float(initial.load_factor), float(load_factor))
        u, lam, rec = self._march(sys_, u, lam, load_factor, initial is not None)
        converged, reason, history = rec["converged"], rec["reason"], rec["history"]
        if not converged:
            log.warning(
                "fem-tl did not converge: %s; the result at load factor %.6g is flagged "
                "converged=False",
                reason,
                lam,
            )
        fint, _, We = sys_.evaluate(u, want_K=False)
        Ue = np.zeros(model.n_voxels)
        Ue[sys_.voxels] = We
        u_grid = sys_.dofs.to_grid(model, u)
        C = float(load_factor * sys_.f_ref @ u)
        info: dict[str, Any] = {
            "increments": rec["increments"],
            "newton_iterations": rec["newton_iterations"],
            "cuts": rec["cuts"],
            "residuals": history[-1] if history else [],
            "residual": history[-1][-1] if history else 0.0,
            "reached_load_factor": lam,
            "min_jacobian": sys_.min_jacobian(u),
            "dofs": sys_.dofs.n_free,
            "elements": int(len(sys_.voxels)),
            "assemble_s": rec["assemble_s"],
            "solve_s": rec["solve_s"],
            "cg_iterations": rec["cg_iterations"],
            "lu_solves": rec["lu_solves"],
            "wall_s": time.perf_counter() - t0,
        }
        if reason:
            info["reason"] = reason
        return Response(
            u=u_grid,
            element_energy=Ue.reshape(model.shape),
            compliance=C,
            strain_energy=float(We.sum()),
            load_factor=float(load_factor),
            converged=converged,
            info=info,
            active=model.active_nodes,
        )


def _no_operator(v: np.ndarray) -> np.ndarray:
    """The multigrid's fine operator between two Newton steps (none: each solve binds its own)."""
    raise RuntimeError("fem-tl: no tangent is bound to the multigrid between solves")


def _warm_start(sys_: TLSystem, initial: Response) -> np.ndarray:
    model = sys_.model
    if initial.u.shape != model.node_shape + (3,):
        raise ValueError(
            f"initial response is on node grid {initial.u.shape[:3]}, the model's is "
            f"{model.node_shape}"
        )
    u = initial.u.reshape(-1, 3)[sys_.dofs.grid_nodes].copy()
    known = (
        initial.active.reshape(-1)[sys_.dofs.grid_nodes]
        if initial.active is not None
        else np.ones(len(u), bool)
    )
    if not known.all():  # new nodes: mean of the known corners of their elements
        cp = sys_.corner_points
        k = known[cp]  # (Ne, 8)
        s = np.zeros_like(u)
        n = np.zeros(len(u))
        ksum = (u[cp] * k[..., None]).sum(axis=1)
        kcnt = k.sum(axis=1)
        np.add.at(s, cp, np.repeat(ksum[:, None, :], 8, axis=1))
        np.add.at(n, cp, np.repeat(kcnt[:, None], 8, axis=1))
        fill = ~known & (n > 0)
        u[fill] = s[fill] / n[fill, None]
        u[~known & (n == 0)] = 0.0
    return u.ravel()[sys_.dofs.free]


# -- the executable specification ---------------------------------------------------------
def _svk_fields(w: Any, lam: float, mu: float):  # noqa: ANN202
    """F and S of SVK at the quadrature points (written like the textbook, not like the kernel)."""
    from skfem.helpers import eye, grad, mul, trace, transpose

    G = grad(w["disp"])
    Id = eye(np.ones_like(G[0, 0]), 3)
    F = Id + G
    E = 0.5 * (mul(transpose(F), F) - Id)
    S = lam * trace(E) * Id + 2.0 * mu * E
    return F, S


def weak_form_residual(lam: float, mu: float):  # noqa: ANN201
    """scikit-fem ``LinearForm`` of the SVK internal virtual work ``int P : grad v dV``."""
    from skfem import LinearForm
    from skfem.helpers import ddot, grad, mul

    @LinearForm
    def residual(v, w):  # noqa: ANN001, ANN202
        F, S = _svk_fields(w, lam, mu)
        return ddot(mul(F, S), grad(v))

    return residual


def weak_form_tangent(lam: float, mu: float):  # noqa: ANN201
    """scikit-fem ``BilinearForm`` of the consistent SVK tangent: ``int (grad du S + F dS) : grad v
    dV``."""
    from skfem import BilinearForm
    from skfem.helpers import ddot, eye, grad, mul, trace, transpose

    @BilinearForm
    def tangent(du, v, w):  # noqa: ANN001, ANN202
        F, S = _svk_fields(w, lam, mu)
        dE = 0.5 * (mul(transpose(grad(du)), F) + mul(transpose(F), grad(du)))
        dS = lam * trace(dE) * eye(np.ones_like(F[0, 0]), 3) + 2.0 * mu * dE
        return ddot(mul(grad(du), S) + mul(F, dS), grad(v))

    return tangent
