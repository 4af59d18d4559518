"""Limit loads by arc-length continuation of the Total-Lagrangian FEM (docs/formulation.md §3).

Crisfield's cylindrical arc-length method: each step moves a distance ``dl`` along the
equilibrium path measured in displacement only, ``||Delta u|| = dl``.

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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from voxel.model import VoxelModel

from .assembly import FEMError, det_sign, lu_factor, negative_pivots
from .total_lagrangian import TLSystem

log = logging.getLogger(__name__)


@dataclass
class PathPoint:
    """One converged point of the equilibrium path."""

    step: int
    load_factor: float
    load_point_displacement: float  # q . u / sum |q| [m], along the load
    iterations: int
    det_sign: int
    arc_length: float
    negative_eigenvalues: int | None
    loaded_u: np.ndarray = field(repr=False)  # (n_loaded, 3) displacement of the loaded nodes [m]
    u: np.ndarray | None = field(default=None, repr=False)  # free-DOF displacement, with keep_states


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
            fh.write(f"# limit_load_factor={self.limit_load_factor}, bifurcation_before_limit={self.bifurcation_before_limit}\n")
            w = csv.writer(fh)
            w.writerow(["step", "load_factor", "load_point_displacement_m", "iterations", "det_sign", "arc_length_m"])
            for p in self.path:
                w.writerow([p.step, f"{p.load_factor:.10g}", f"{p.load_point_displacement:.10g}", p.iterations, p.det_sign, f"{p.arc_length:.6g}"])
        return path


def limit_load(
    model: VoxelModel,
    first_load_factor: float | None = None,
    max_steps: int = 100,
    steps_after_limit: int = 5,
    stop_load_factor: float | None = None,
    stop_displacement: float | None = None,
    stop: "Callable[[PathPoint], bool] | None" = None,
    tol: float = 1e-8,
    max_iterations: int = 15,
    desired_iterations: int = 5,
    max_cuts: int = 8,
    csv_path: str | Path | None = None,
    keep_states: bool = False,
    stop_at_bifurcation: bool = False,
    reference: VoxelModel | None = None,
    branch: "BranchStart | None" = None,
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
    sys_ = TLSystem.build(model)
    q = sys_.f_ref
    ref = model if reference is None else reference
    q0 = sys_.dofs.from_grid(ref.loads)
    qabs = float(np.abs(ref.loads).sum())
    loaded = np.argwhere(model.loaded_nodes)
    qnorm = float(np.linalg.norm(q))
    qnorm0 = float(np.linalg.norm(q0))
    n = sys_.dofs.n_free
    u = np.zeros(n) if branch is None else branch.u.copy()
    lam = 0.0 if branch is None else branch.load_factor

    def load_point(uv: np.ndarray) -> float:
        return float(q0 @ uv) / qabs

    def loaded_u(uv: np.ndarray) -> np.ndarray:
        grid = sys_.dofs.to_grid(model, uv)
        return grid[loaded[:, 0], loaded[:, 1], loaded[:, 2]].copy()

    _, K, _ = sys_.evaluate(u)
    lu = lu_factor(K, sys_.order)
    ut = lu.solve(q)
    bif_lf: float | None = None
    mode: np.ndarray | None = None
    pending: tuple[float, np.ndarray] | None = None  # a crossing, until the next point tells limit from bifurcation
    if first_load_factor is None:
        first_load_factor = 0.005 * max(model.shape) * model.l0 / max(load_point(ut), 1e-300)
    dl = abs(first_load_factor) * float(np.linalg.norm(ut))
    path = [PathPoint(0, 0.0, 0.0, 0, det_sign(lu), 0.0, negative_pivots(lu), loaded_u(u))]
    du_prev: np.ndarray | None = None
    first_direction: np.ndarray | None = None
    alignment: float | None = None
    if branch is not None:  # the fundamental path, then the bifurcation point itself
        path = list(branch.prefix) + [PathPoint(branch.prefix[-1].step + 1, lam, load_point(u), 0, det_sign(lu), 0.0, negative_pivots(lu), loaded_u(u), u.copy() if keep_states else None)]
        dl = branch.arc_length
        first_direction = branch.direction
        bif_lf = branch.load_factor
    converged_all = True
    limit_step = None
    cuts = 0
    step = path[-1].step if branch is not None else 0
    max_steps += step
    while step < max_steps:
        # predictor at the last converged point (K, lu, ut belong to it)
        if first_direction is not None and du_prev is None:  # branch switch: along the mode, load fixed
            dlam = 0.0
            Du = dl * first_direction
        else:
            s = 1.0 if du_prev is None else math.copysign(1.0, float(du_prev @ ut))
            dlam = s * dl / float(np.linalg.norm(ut))
            Du = dlam * ut
        ok = False
        its = 0
        luc = None
        for its in range(1, max_iterations + 1):
            fint, Kc, _ = sys_.evaluate(u + Du)
            R = fint - (lam + dlam) * q
            r = float(np.linalg.norm(R)) / (max(abs(lam + dlam), 1e-300) * qnorm)
            if not math.isfinite(r):
                break
            if r <= tol:
                ok = True
                break
            try:
                luc, Kluc = lu_factor(Kc, sys_.order), Kc
            except FEMError:
                break
            dur = luc.solve(-R)
            dut = luc.solve(q)
            a = float(dut @ dut)
            b = 2.0 * float(dut @ (Du + dur))
            c = float((Du + dur) @ (Du + dur)) - dl * dl
            disc = b * b - 4.0 * a * c
            if disc < 0.0:
                break
            roots = ((-b + math.sqrt(disc)) / (2 * a), (-b - math.sqrt(disc)) / (2 * a))
            cand = [Du + dur + d * dut for d in roots]
            k = int(np.argmax([float(cv @ Du) for cv in cand]))  # the smaller angle with the old increment
            Du = cand[k]
            dlam += roots[k]
        if ok and du_prev is not None and float(Du @ du_prev) < 0.0:
            ok = False  # converged back onto the traced path: cut and retry
            log.info("arc-length step %d converged backwards along the path", step + 1)
        if not ok:
            cuts += 1
            dl *= 0.5
            log.info("arc-length step %d did not converge; arc length halved to %.3g", step + 1, dl)
            if cuts > max_cuts:
                converged_all = False
                log.warning("arc-length stopped at step %d: no convergence after %d cuts", step + 1, max_cuts)
                break
            continue
        cuts = 0
        if first_direction is not None and du_prev is None:
            alignment = abs(float(first_direction @ Du)) / float(np.linalg.norm(Du))
        u = u + Du
        lam += dlam
        du_prev = Du
        step += 1
        if luc is None:  # converged before any correction: factor the tangent here
            _, Kluc, _ = sys_.evaluate(u)
            luc = lu_factor(Kluc, sys_.order)
        # the last corrector's tangent, one update (residual < tol) before this point, serves
        # the next predictor and the stability check
        lu_prev, K_prev, K = lu, K, Kluc  # K: the matrix lu factors
        lu = luc
        ut = lu.solve(q)
        path.append(PathPoint(step, lam, load_point(u), its, det_sign(lu), dl, negative_pivots(lu), loaded_u(u), u.copy() if keep_states else None))
        prev, cur = path[-2], path[-1]
        if pending is not None:
            # a crossing at a limit point is followed by a falling load; past a bifurcation the
            # fundamental path rises on
            if cur.load_factor > prev.load_factor:
                bif_lf, mode = pending
                log.info("bifurcation at load factor %.6g", bif_lf)
                if stop_at_bifurcation:
                    break
            pending = None
        elif bif_lf is None and limit_step is None and cur.load_factor > prev.load_factor and _more_negative(prev, cur):
            (e0, _), (e1, v1) = _lowest_eigenpair(K_prev, lu_prev), _lowest_eigenpair(K, lu)
            t = e0 / (e0 - e1) if e0 > 0 > e1 else 1.0
            pending = (prev.load_factor + t * (cur.load_factor - prev.load_factor), v1)
            log.info("a tangent eigenvalue crossed zero between load factors %.6g and %.6g (lowest eigenvalue %.3g -> %.3g)", prev.load_factor, cur.load_factor, e0, e1)
        dl *= min(2.0, max(0.5, math.sqrt(desired_iterations / max(its, 1))))
        lf = [p.load_factor for p in path]
        if limit_step is None and len(lf) >= 3 and lf[-1] < lf[-2] and lf[-2] >= lf[-3]:
            limit_step = len(lf) - 2
        if limit_step is not None and step - limit_step >= steps_after_limit:
            break
        if stop_load_factor is not None and lam >= stop_load_factor:
            break
        if stop_displacement is not None and abs(load_point(u)) >= stop_displacement:
            break
        if stop is not None and stop(path[-1]):
            break
    limit = None
    if limit_step is not None:
        limit = _parabolic_max(path, limit_step)
    lost = next((i for i, p in enumerate(path) if p.det_sign < 0 or (p.negative_eigenvalues or 0) > 0), None)
    # the first point past a limit point (det < 0) can itself be the highest sampled point: only a
    # loss of definiteness *before* it, with the load still rising, is a bifurcation (or a
    # crossing confirmed by a rising next point)
    bif = bif_lf is not None or (lost is not None and limit_step is not None and lost < limit_step)
    ratio = float(np.linalg.norm(q - q0)) / qnorm0
    result = ArcLengthResult(path, limit, limit_step, lost, bif, converged_all, bif_lf, mode, ratio, alignment)
    if csv_path is not None:
        result.write_csv(csv_path)
    return result


def _parabolic_max(path: list[PathPoint], k: int) -> float:
    """Load maximum of the parabola through points k-1, k, k+1 against the path length."""
    s = np.cumsum([0.0] + [p.arc_length for p in path[1:]])
    x = s[k - 1 : k + 2]
    y = np.array([path[i].load_factor for i in range(k - 1, k + 2)])
    if not np.all(np.diff(x) > 0.0):
        # two points at the same path length (a zero-length step, e.g. where a bifurcated
        # branch's prefix meets its first step): no parabola through them; the sampled peak
        # (a certificate crashed on this, stability sweep 2026-12-16, beam 0.35 at 1.394x)
        return float(y.max())
    A = np.vstack([x**2, x, np.ones(3)]).T
    a, b, c = np.linalg.solve(A, y)
    if a >= 0:
        return float(y.max())
    xm = -b / (2 * a)
    return float(max(y.max(), a * xm * xm + b * xm + c))


def _more_negative(prev: PathPoint, cur: PathPoint) -> bool:
    """The tangent gained a negative eigenvalue between two path points."""
    if prev.negative_eigenvalues is not None and cur.negative_eigenvalues is not None:
        return cur.negative_eigenvalues > prev.negative_eigenvalues
    return prev.det_sign > 0 > cur.det_sign


def _lowest_eigenpair(K, lu) -> tuple[float, np.ndarray]:  # noqa: ANN001
    """The eigenvalue of ``K`` nearest zero and its unit eigenvector, by shift-invert Lanczos on the LU factors."""
    import scipy.sparse.linalg as sla

    n = K.shape[0]
    op = sla.LinearOperator((n, n), matvec=lu.solve, dtype=float)
    # a fixed start vector: deterministic results (ARPACK's default start is random)
    v0 = np.ones(n) / np.sqrt(n)
    vals, vecs = sla.eigsh(K, k=1, sigma=0.0, which="LM", OPinv=op, v0=v0)
    return float(vals[0]), vecs[:, 0] / np.linalg.norm(vecs[:, 0])


def _signed(mode: np.ndarray) -> np.ndarray:
    """``mode`` with the sign that makes its largest component positive (an eigenvector's sign is arbitrary)."""
    return mode * math.copysign(1.0, float(mode[np.argmax(np.abs(mode))]))


#: Imperfection load as a fraction of the reference load's norm.  Small enough that the
#: imperfect limit load stays within ~1 % of the perfect bifurcation load (asymmetric
#: bifurcation: reduction ~ sqrt(1e-4) = 1 %; unstable symmetric ~ (1e-4)^(2/3) = 0.2 %),
#: large enough that the path leaves the unstable fundamental branch within a few steps.
IMPERFECTION = 1e-4


@dataclass
class Imperfection:
    """A model made imperfect in its first buckling mode, and the perfect path that found it."""

    model: VoxelModel  # the perfect model with the mode load added (the model itself if it does not bifurcate)
    perfect: ArcLengthResult  # traced to the first bifurcation (or its whole path)
    amplitude: float  # ||p|| / ||q||, 0 when no bifurcation was found


def imperfect_model(model: VoxelModel, amplitude: float = IMPERFECTION, perfect: ArcLengthResult | None = None, **kwargs) -> Imperfection:  # noqa: ANN003
    """Trace the perfect path to its first bifurcation and add a load ``amplitude ||q|| phi`` in its mode.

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
    log.info("a %.1e imperfection in the buckling mode (bifurcation at %.6g)", amplitude, perfect.bifurcation_load_factor)
    # the mode load breaks the mirror symmetry the model may declare
    return Imperfection(model.replace(loads=model.loads + sys_.dofs.to_grid(model, p), symmetry=()), perfect, amplitude)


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
    k = max(i for i, p in enumerate(perfect.path) if p.load_factor <= perfect.bifurcation_load_factor)
    a, b = perfect.path[k], perfect.path[k + 1]
    if a.u is None or b.u is None:
        raise ValueError("switch_branch needs the path's states: trace it with keep_states=True")
    t = (perfect.bifurcation_load_factor - a.load_factor) / (b.load_factor - a.load_factor)
    u = a.u + t * (b.u - a.u)
    phi = _signed(perfect.mode)
    return BranchStart(u, perfect.bifurcation_load_factor, phi, 0.25 * float(np.linalg.norm(b.u - a.u)), perfect.path[: k + 1])


def buckled_limit_load(model: VoxelModel, perfect: ArcLengthResult | None = None, **kwargs) -> ArcLengthResult:  # noqa: ANN003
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
        log.info("branch switch fell back onto the fundamental path (alignment %s); tracing the imperfect structure", res.branch_alignment)
        imp = imperfect_model(model, perfect=perfect)
        res = limit_load(imp.model, reference=model, keep_states=keep, **kwargs)
        res.bifurcation_load_factor = perfect.bifurcation_load_factor
    res.mode = perfect.mode
    return res
