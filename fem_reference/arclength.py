"""Limit loads by arc-length continuation of the Total-Lagrangian FEM (docs/formulation.md §3).

Crisfield's cylindrical arc-length method (:class:`numerics.continuation.Cylinder`, followed by
:func:`numerics.continuation.follow`): each step moves a distance ``dl`` along the equilibrium
path measured in displacement only, ``||Delta u|| = dl``.

* predictor: ``Delta lambda = s dl / ||K^-1 q||`` with the sign ``s`` of
  ``Delta u_prev . K^-1 q`` (Feng's rule, which follows the path through limit points);
* corrector (full Newton): ``du = -K^-1 R + d lambda K^-1 q`` with ``d lambda`` the root of the
  constraint's quadratic whose new increment makes the smaller angle with the old one;
* ``dl`` adapts to the iterations used (aim: 5), halves on failure;
* a converged step whose increment points backwards (``Delta u . Delta u_prev < 0``) is
  rejected and cut: near a bifurcation the tangent is nearly singular and the corrector can
  converge onto the path already traced, which then reverses and shows a false "limit"
  (measured: the 0.3-scale corner-block design turned back at 6704x, the full clamped beam
  at 6033x, both with the load-point displacement falling along the rising branch).  At a
  true limit point the displacement increment keeps its direction.

At every converged point the sign of ``det K`` (from the LU factors) tracks the parity of
the number of negative eigenvalues: the first sign change while the load factor still rises
is a bifurcation before the limit point; at a limit point it coincides with the load
maximum.  At the first new negative eigenvalue on a rising path the lowest eigenpair of the
tangent gives the bifurcation load (the eigenvalue interpolated linearly to zero between the
two points) and the buckling mode, once the next point shows the load still rising (at a
limit point it falls); :func:`buckled_limit_load` switches onto the bifurcated branch there
(or retraces the structure made imperfect by a small load in that mode), so FEM follows the
branch a real structure takes.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from voxel.model import VoxelModel

from numerics.continuation import (
    ArcLengthControl,
    Cylinder,
    PathPoint,
    SingularTangent,
    Trace,
    follow,
    parabola_peak,
)

from .assembly import FEMError, det_sign, lu_factor, negative_pivots
from .total_lagrangian import TLSystem

log = logging.getLogger(__name__)


@dataclass
class ArcLengthResult:
    """The traced path and what it shows.

    Attributes
    ----------
    path : list of PathPoint
    limit_load_factor : float or None
        First load maximum along the path (parabola through the three points around it), or
        None if the path never turned.
    limit_step : int or None
        Index in ``path`` of the highest point at the first maximum.
    lost_positive_definiteness_at : int or None
        First path point whose tangent has ``det K < 0``.
    bifurcation_before_limit : bool
        The tangent lost positive definiteness while the load factor was still rising: at a
        path point before the highest one of the first maximum, or at a crossing after which
        the load rose on.
    converged : bool
        Every step converged (the path may still end early at ``max_steps``).
    bifurcation_load_factor : float or None
        Load factor where the lowest tangent eigenvalue crosses zero on the rising path
        (linear interpolation between the two path points around the crossing).
    mode : ndarray or None
        (n_free,) eigenvector of that eigenvalue at the first indefinite point, unit norm.
    perturbation_ratio : float
        ``||p|| / ||q||`` of the load perturbation the path was traced with (0: perfect).
    branch_alignment : float or None
        For a path started on a bifurcated branch: ``|phi . Du| / ||Du||`` of its first step
        (near 1 on the branch, near 0 if the corrector fell back onto the fundamental path).
    """

    path: list[PathPoint]
    limit_load_factor: float | None
    limit_step: int | None
    lost_positive_definiteness_at: int | None
    bifurcation_before_limit: bool
    converged: bool
    bifurcation_load_factor: float | None = None
    mode: np.ndarray | None = field(default=None, repr=False)
    perturbation_ratio: float = 0.0
    branch_alignment: float | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        """The path as arrays: load_factor, load_point_displacement, det_sign, iterations."""
        return {
            "load_factor": np.array([p.load_factor for p in self.path]),
            "load_point_displacement": np.array([p.load_point_displacement for p in self.path]),
            "det_sign": np.array([p.det_sign for p in self.path]),
            "iterations": np.array([p.iterations for p in self.path]),
        }

    def write_csv(self, path: str | Path) -> Path:
        """Write the path as CSV with a header line (and the result in comment lines)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", newline="") as fh:
            fh.write(
                f"# limit_load_factor={self.limit_load_factor}, "
                f"bifurcation_before_limit={self.bifurcation_before_limit}\n"
            )
            w = csv.writer(fh)
            w.writerow(
                [
                    "step",
                    "load_factor",
                    "load_point_displacement_m",
                    "iterations",
                    "det_sign",
                    "arc_length_m",
                ]
            )
            for p in self.path:
                w.writerow(
                    [
                        p.step,
                        f"{p.load_factor:.10g}",
                        f"{p.load_point_displacement:.10g}",
                        p.iterations,
                        p.det_sign,
                        f"{p.arc_length:.6g}",
                    ]
                )
        return path


class _TLPath:
    """The Total-Lagrangian equilibrium ``f_int(u) - lambda q = 0`` as the path follower sees it.

    A converged point's tangent is the last corrector's (one Newton update, residual < tol,
    before the point): it serves the next predictor and the stability check.

    Parameters
    ----------
    model : VoxelModel
    reference : VoxelModel or None
        The model whose loads define the load-point displacement (default ``model``).
    keep_states : bool
        Keep each point's free-DOF displacement in ``PathPoint.u``.
    """

    def __init__(self, model: VoxelModel, reference: VoxelModel | None, keep_states: bool) -> None:
        self.sys = TLSystem.build(model)
        self.model = model
        self.q = self.sys.f_ref
        ref = model if reference is None else reference
        self.q0 = self.sys.dofs.from_grid(ref.loads)
        self.qabs = float(np.abs(ref.loads).sum())
        self.loaded = np.argwhere(model.loaded_nodes)
        self.load_norm = float(np.linalg.norm(self.q))
        self.keep = keep_states
        self.luc = None

    def load_point(self, uv: np.ndarray) -> float:
        """``q0 . u / sum |q0|`` [m], the displacement along the reference loads."""
        return float(self.q0 @ uv) / self.qabs

    def loaded_u(self, uv: np.ndarray) -> np.ndarray:
        """(n_loaded, 3) displacement of the loaded nodes [m]."""
        grid = self.sys.dofs.to_grid(self.model, uv)
        return grid[self.loaded[:, 0], self.loaded[:, 1], self.loaded[:, 2]].copy()

    def linearise(self, u: np.ndarray) -> None:
        """Factor the tangent at ``u`` [m], the start of the path."""
        _, self.K, _ = self.sys.evaluate(u)
        self.lu = lu_factor(self.K, self.sys.order)
        self.ut = self.lu.solve(self.q)

    def point(
        self, step: int, lam: float, u: np.ndarray, its: int = 0, dl: float = 0.0
    ) -> PathPoint:
        """The path point at ``u`` [m], load factor ``lam``, with the current tangent's inertia."""
        keep = u.copy() if self.keep else None
        return PathPoint(
            step,
            lam,
            self.load_point(u),
            its,
            det_sign(self.lu),
            dl,
            negative_pivots(self.lu),
            self.loaded_u(u),
            keep,
        )

    def tangent(self, x: np.ndarray, lam: float) -> np.ndarray:
        """``K^-1 q`` [m] at the last point (a step begins: no corrector tangent yet)."""
        self.luc = None
        return self.ut

    def residual(self, x: np.ndarray, lam: float) -> np.ndarray:
        """``f_int(x) - lam q`` [N]; keeps the tangent at ``x``."""
        fint, self.Kc, _ = self.sys.evaluate(x)
        return fint - lam * self.q

    def corrections(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(-K^-1 r, K^-1 q)`` [m] by LU of the last residual's tangent."""
        try:
            self.luc, self.Kluc = lu_factor(self.Kc, self.sys.order), self.Kc
        except FEMError as exc:
            raise SingularTangent(str(exc)) from exc
        return self.luc.solve(-r), self.luc.solve(self.q)

    def record(
        self, x: np.ndarray, lam: float, iterations: int, step: float, path: list[PathPoint]
    ) -> PathPoint:
        """The converged point; its tangent (the corrector's last) becomes the current one."""
        if self.luc is None:  # converged before any correction: factor the tangent here
            _, self.Kluc, _ = self.sys.evaluate(x)
            self.luc = lu_factor(self.Kluc, self.sys.order)
        self.lu_prev, self.K_prev, self.K = self.lu, self.K, self.Kluc  # K: the matrix lu factors
        self.lu = self.luc
        self.ut = self.lu.solve(self.q)
        return self.point(path[-1].step + 1, lam, x, iterations, step)


class _Watch:
    """The stop test :func:`limit_load` builds from its arguments (a :data:`Stop`).

    Asked once after every converged point, it also tracks what the path shows: the first load
    maximum (``limit_step``) and the first bifurcation on the rising path (``bifurcation``,
    ``mode``).  A new negative tangent eigenvalue on a rising path is a crossing; the next point
    tells a bifurcation (the load rises on) from a limit point (it falls).
    """

    def __init__(
        self,
        tl: _TLPath,
        bifurcation: float | None,
        steps_after_limit: int,
        stop_load_factor: float | None,
        stop_displacement: float | None,
        stop: Callable[[PathPoint], bool] | None,
        stop_at_bifurcation: bool,
    ) -> None:
        self.tl = tl
        self.bifurcation = bifurcation
        self.mode: np.ndarray | None = None
        self.pending: tuple[float, np.ndarray] | None = None
        self.limit_step: int | None = None
        self.after = steps_after_limit
        self.load_factor = stop_load_factor
        self.displacement = stop_displacement
        self.stop = stop
        self.at_bifurcation = stop_at_bifurcation

    def __call__(self, path: list[PathPoint]) -> str | None:
        """Why the path ends at its last point, or None."""
        prev, cur = path[-2], path[-1]
        if self.pending is not None:
            if cur.load_factor > prev.load_factor:
                self.bifurcation, self.mode = self.pending
                log.info("bifurcation at load factor %.6g", self.bifurcation)
                if self.at_bifurcation:
                    return "bifurcation"
            self.pending = None
        elif (
            self.bifurcation is None
            and self.limit_step is None
            and cur.load_factor > prev.load_factor
            and _more_negative(prev, cur)
        ):
            self.pending = self._crossing(prev, cur)
        lf = [p.load_factor for p in path[-3:]]
        if self.limit_step is None and len(lf) >= 3 and lf[-1] < lf[-2] and lf[-2] >= lf[-3]:
            self.limit_step = len(path) - 2
        if self.limit_step is not None and cur.step - self.limit_step >= self.after:
            return "past the limit"
        if self.load_factor is not None and cur.load_factor >= self.load_factor:
            return "load factor"
        if self.displacement is not None and abs(cur.load_point_displacement) >= self.displacement:
            return "displacement"
        if self.stop is not None and self.stop(cur):
            return "stop"
        return None

    def _crossing(self, prev: PathPoint, cur: PathPoint) -> tuple[float, np.ndarray]:
        """The load factor where the lowest eigenvalue crosses zero (linear) and its mode."""
        tl = self.tl
        (e0, _), (e1, v1) = _lowest_eigenpair(tl.K_prev, tl.lu_prev), _lowest_eigenpair(tl.K, tl.lu)
        t = e0 / (e0 - e1) if e0 > 0 > e1 else 1.0
        log.info(
            "a tangent eigenvalue crossed zero between load factors %.6g and %.6g"
            " (lowest eigenvalue %.3g -> %.3g)",
            prev.load_factor,
            cur.load_factor,
            e0,
            e1,
        )
        return prev.load_factor + t * (cur.load_factor - prev.load_factor), v1


def limit_load(
    model: VoxelModel,
    first_load_factor: float | None = None,
    max_steps: int = 100,
    steps_after_limit: int = 5,
    stop_load_factor: float | None = None,
    stop_displacement: float | None = None,
    stop: Callable[[PathPoint], bool] | None = None,
    tol: float = 1e-8,
    max_iterations: int = 15,
    desired_iterations: int = 5,
    max_cuts: int = 8,
    csv_path: str | Path | None = None,
    keep_states: bool = False,
    stop_at_bifurcation: bool = False,
    reference: VoxelModel | None = None,
    branch: BranchStart | None = None,
) -> ArcLengthResult:
    """Trace the equilibrium path of ``model`` under ``lambda x loads`` past its first limit point.

    Parameters
    ----------
    model : VoxelModel
    first_load_factor : float, optional
        Load factor of the first step (sets the initial arc length); default: the load that
        moves the load point by 0.5 % of the largest box dimension in the linear response.
    max_steps : int
        Most path steps.
    steps_after_limit : int
        Steps to continue past the first load maximum (to show the path passes it).
    stop_load_factor, stop_displacement : float, optional
        Also stop when the load factor or the load-point displacement [m] exceeds these.
    stop : callable, optional
        ``stop(point) -> bool`` after each converged point, to end the path early.
    tol : float
        Relative residual of the corrector.
    max_iterations, desired_iterations, max_cuts : int
        Corrector iterations before a step is cut; the aim that scales ``dl``; step halvings
        before giving up.
    csv_path : path, optional
        Write the path there (CSV with a header).
    keep_states : bool
        Keep each point's free-DOF displacement in ``PathPoint.u`` (for inspecting modes).
    stop_at_bifurcation : bool
        End the path at the first bifurcation found on the rising branch.
    reference : VoxelModel, optional
        The model whose loads define the load-point displacement (default ``model``): the
        perfect model, when ``model`` is its :func:`imperfect_model`.
    branch : BranchStart, optional
        Start on a bifurcated branch instead of at the unloaded state: the path begins with
        ``branch.prefix`` and its first step goes ``branch.arc_length`` along ``branch.direction``
        from the bifurcation point (see :func:`switch_branch`).
    """
    tl = _TLPath(model, reference, keep_states)
    path, u, lam, dl = _start(tl, branch, first_load_factor)
    constraint = Cylinder(None if branch is None else branch.direction)
    watch = _Watch(
        tl,
        None if branch is None else branch.load_factor,
        steps_after_limit,
        stop_load_factor,
        stop_displacement,
        stop,
        stop_at_bifurcation,
    )
    control = ArcLengthControl(
        tol, max_iterations, desired_iterations, len(path) + max_steps, max_cuts=max_cuts
    )
    trace = follow(tl, constraint, path, u, lam, dl, watch, control)
    result = _result(tl, trace, watch, constraint.alignment)
    if csv_path is not None:
        result.write_csv(csv_path)
    return result


def _start(
    tl: _TLPath, branch: BranchStart | None, first_load_factor: float | None
) -> tuple[list[PathPoint], np.ndarray, float, float]:
    """The path's start: its points, the state [m] and load factor there, the first arc length [m].

    At the unloaded state, or (with ``branch``) the fundamental path then the bifurcation point.
    """
    u = np.zeros(tl.sys.dofs.n_free) if branch is None else branch.u.copy()
    lam = 0.0 if branch is None else branch.load_factor
    tl.linearise(u)
    if first_load_factor is None:  # the 0.5 % of the box limit_load's docstring promises
        shape, l0 = tl.model.shape, tl.model.l0
        first_load_factor = 0.005 * max(shape) * l0 / max(tl.load_point(tl.ut), 1e-300)
    dl = abs(first_load_factor) * float(np.linalg.norm(tl.ut))
    if branch is None:
        lu = tl.lu
        return (
            [PathPoint(0, 0.0, 0.0, 0, det_sign(lu), 0.0, negative_pivots(lu), tl.loaded_u(u))],
            u,
            lam,
            dl,
        )
    prefix = list(branch.prefix)
    return prefix + [tl.point(prefix[-1].step + 1, lam, u)], u, lam, branch.arc_length


def _result(tl: _TLPath, trace: Trace, watch: _Watch, alignment: float | None) -> ArcLengthResult:
    """What the traced path shows."""
    path, k = trace.path, watch.limit_step
    limit = None if k is None else _parabolic_max(path, k)
    lost = next(
        (i for i, p in enumerate(path) if p.det_sign < 0 or (p.negative_eigenvalues or 0) > 0), None
    )
    # the first point past a limit point (det < 0) can itself be the highest sampled point: only a
    # loss of definiteness *before* it, with the load still rising, is a bifurcation (or a
    # crossing confirmed by a rising next point)
    bif = watch.bifurcation is not None or (lost is not None and k is not None and lost < k)
    ratio = float(np.linalg.norm(tl.q - tl.q0)) / float(np.linalg.norm(tl.q0))
    converged = trace.reason != "failed"
    return ArcLengthResult(
        path, limit, k, lost, bif, converged, watch.bifurcation, watch.mode, ratio, alignment
    )


def _parabolic_max(path: list[PathPoint], k: int) -> float:
    """Load maximum of the parabola through points k-1, k, k+1 against the path length."""
    s = np.cumsum([0.0] + [p.arc_length for p in path[1:]])
    y = np.array([path[i].load_factor for i in range(k - 1, k + 2)])
    return parabola_peak(s[k - 1 : k + 2], y)


def _more_negative(prev: PathPoint, cur: PathPoint) -> bool:
    """The tangent gained a negative eigenvalue between two path points."""
    if prev.negative_eigenvalues is not None and cur.negative_eigenvalues is not None:
        return cur.negative_eigenvalues > prev.negative_eigenvalues
    return prev.det_sign > 0 > cur.det_sign


def _lowest_eigenpair(K, lu) -> tuple[float, np.ndarray]:  # noqa: ANN001
    """The eigenvalue of ``K`` nearest zero and its unit eigenvector, by shift-invert Lanczos on the
    LU factors."""
    import scipy.sparse.linalg as sla

    n = K.shape[0]
    op = sla.LinearOperator((n, n), matvec=lu.solve, dtype=float)
    # a fixed start vector: deterministic results (ARPACK's default start is random)
    v0 = np.ones(n) / np.sqrt(n)
    vals, vecs = sla.eigsh(K, k=1, sigma=0.0, which="LM", OPinv=op, v0=v0)
    return float(vals[0]), vecs[:, 0] / np.linalg.norm(vecs[:, 0])


def _signed(mode: np.ndarray) -> np.ndarray:
    """``mode`` with the sign that makes its largest component positive (an eigenvector's sign is
    arbitrary)."""
    return mode * math.copysign(1.0, float(mode[np.argmax(np.abs(mode))]))


#: Imperfection load as a fraction of the reference load's norm.  Small enough that the
#: imperfect limit load stays within ~1 % of the perfect bifurcation load (asymmetric
#: bifurcation: reduction ~ sqrt(1e-4) = 1 %; unstable symmetric ~ (1e-4)^(2/3) = 0.2 %),
#: large enough that the path leaves the unstable fundamental branch within a few steps.
IMPERFECTION = 1e-4


@dataclass
class Imperfection:
    """A model made imperfect in its first buckling mode, and the perfect path that found it."""

    # the perfect model with the mode load added (the model itself if it does not bifurcate)
    model: VoxelModel
    perfect: ArcLengthResult  # traced to the first bifurcation (or its whole path)
    amplitude: float  # ||p|| / ||q||, 0 when no bifurcation was found


def imperfect_model(
    model: VoxelModel,
    amplitude: float = IMPERFECTION,
    perfect: ArcLengthResult | None = None,
    **kwargs,
) -> Imperfection:  # noqa: ANN003
    """Trace the perfect path to its first bifurcation and add a load ``amplitude ||q|| phi`` in its
    mode.

    The buckling mode ``phi`` (sign: its largest component positive) becomes a load scaled with
    the load factor like the design load: an imperfection both backends can solve, so HMPS and
    FEM follow the branch a real structure takes instead of the unstable symmetric one (a
    perfectly symmetric model stays symmetric under explicit relaxation as under Newton).
    Without a bifurcation before the first limit point the model is returned unchanged.
    ``perfect``: the perfect path, if already traced (with ``stop_at_bifurcation``);
    ``kwargs`` go to :func:`limit_load`.
    """
    if perfect is None:
        perfect = limit_load(model, stop_at_bifurcation=True, keep_states=True, **kwargs)
    if perfect.bifurcation_load_factor is None or perfect.mode is None:
        return Imperfection(model, perfect, 0.0)
    phi = _signed(perfect.mode)
    sys_ = TLSystem.build(model)
    p = amplitude * float(np.linalg.norm(sys_.f_ref)) * phi
    log.info(
        "a %.1e imperfection in the buckling mode (bifurcation at %.6g)",
        amplitude,
        perfect.bifurcation_load_factor,
    )
    # the mode load breaks the mirror symmetry the model may declare
    return Imperfection(
        model.replace(loads=model.loads + sys_.dofs.to_grid(model, p), symmetry=()),
        perfect,
        amplitude,
    )


@dataclass
class BranchStart:
    """Where :func:`limit_load` starts a bifurcated branch."""

    u: np.ndarray  # (n_free,) displacement at the bifurcation point [m]
    load_factor: float  # its load factor
    direction: np.ndarray  # (n_free,) unit buckling mode
    arc_length: float  # first step along it [m]
    prefix: list[PathPoint]  # the fundamental path up to the bifurcation


#: A first branch step this aligned with the mode is on the bifurcated branch (1 = along it);
#: measured 0.9+ on the arch and the beam design, well below 0.5 when the corrector went
#: back to the fundamental path.
BRANCH_ALIGNMENT = 0.5


def switch_branch(perfect: ArcLengthResult) -> BranchStart:
    """The bifurcation point of a path traced with ``stop_at_bifurcation`` and ``keep_states``.

    The point is interpolated between the two path points around the crossing (linear in the
    load factor); the first branch step is a quarter of the fundamental step that crossed it,
    small enough that the corrector, started off the fundamental path along the mode, lands
    on the bifurcated branch.
    """
    if perfect.bifurcation_load_factor is None or perfect.mode is None:
        raise ValueError("the path has no bifurcation to switch at")
    k = max(
        i for i, p in enumerate(perfect.path) if p.load_factor <= perfect.bifurcation_load_factor
    )
    a, b = perfect.path[k], perfect.path[k + 1]
    if a.u is None or b.u is None:
        raise ValueError("switch_branch needs the path's states: trace it with keep_states=True")
    t = (perfect.bifurcation_load_factor - a.load_factor) / (b.load_factor - a.load_factor)
    u = a.u + t * (b.u - a.u)
    phi = _signed(perfect.mode)
    return BranchStart(
        u,
        perfect.bifurcation_load_factor,
        phi,
        0.25 * float(np.linalg.norm(b.u - a.u)),
        perfect.path[: k + 1],
    )


def buckled_limit_load(
    model: VoxelModel, perfect: ArcLengthResult | None = None, **kwargs
) -> ArcLengthResult:  # noqa: ANN003
    """The first limit load of the path a real structure takes.

    Traces the perfect path to its first bifurcation (or takes ``perfect``, traced with
    ``stop_at_bifurcation`` and ``keep_states``); past a bifurcation the fundamental path is
    unstable, so the trace switches onto the bifurcated branch (:func:`switch_branch`) and
    follows it to its first load maximum.  An unstable bifurcation (the branch falls at once)
    gives a limit at the bifurcation load.  Without a bifurcation: the perfect path.

    An imperfect trace (a small mode load) is no substitute here: with 1e-4 of the load in
    the mode the arc-length step that crossed the bifurcation of the quarter-size clamped-beam
    design (764x -> 1187x, bifurcation 986x) converged onto the complementary, unstable
    branch of the imperfect structure (a negative tangent eigenvalue all along it).
    ``kwargs`` go to :func:`limit_load`.
    """
    keep = kwargs.pop("keep_states", False)
    if perfect is None:
        perfect = limit_load(model, stop_at_bifurcation=True, keep_states=True, **kwargs)
    if perfect.bifurcation_load_factor is None:
        return perfect
    start = switch_branch(perfect)
    log.info("switching to the bifurcated branch at load factor %.6g", start.load_factor)
    res = limit_load(model, branch=start, keep_states=keep, **kwargs)
    if res.branch_alignment is None or res.branch_alignment < BRANCH_ALIGNMENT:
        # a multiple eigenvalue (the corner block's square symmetry gives pairs): the mode the
        # eigensolver returned need not point along a branch; the imperfect structure's path
        # finds its own way
        log.info(
            "branch switch fell back onto the fundamental path (alignment %s); tracing the "
            "imperfect structure",
            res.branch_alignment,
        )
        imp = imperfect_model(model, perfect=perfect)
        res = limit_load(imp.model, reference=model, keep_states=keep, **kwargs)
        res.bifurcation_load_factor = perfect.bifurcation_load_factor
    res.mode = perfect.mode
    return res
