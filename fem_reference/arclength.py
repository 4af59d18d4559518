"""Limit loads by arc-length continuation of the Total-Lagrangian FEM (FORMULATION.md §3).

Crisfield's cylindrical arc-length method: each step moves a distance ``dl`` along the
equilibrium path measured in displacement only, ``||Delta u|| = dl``.

* predictor: ``Delta lambda = s dl / ||K^-1 q||`` with the sign ``s`` of
  ``Delta u_prev . K^-1 q`` (Feng's rule, which follows the path through limit points);
* corrector (full Newton): ``du = -K^-1 R + d lambda K^-1 q`` with ``d lambda`` the root of the
  constraint's quadratic whose new increment makes the smaller angle with the old one;
* ``dl`` adapts to the iterations used (aim: 5), halves on failure.

At every converged point the sign of ``det K`` (from the LU factors) tracks the parity of
the number of negative eigenvalues: the first sign change while the load factor still rises
is a bifurcation before the limit point; at a limit point it coincides with the load
maximum.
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
        path point before the highest one of the first maximum (or anywhere, if the path
        never turned).
    converged : bool
        Every step converged (the path may still end early at ``max_steps``).
    """

    path: list[PathPoint]
    limit_load_factor: float | None
    limit_step: int | None
    lost_positive_definiteness_at: int | None
    bifurcation_before_limit: bool
    converged: bool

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
    """
    sys_ = TLSystem.build(model)
    q = sys_.f_ref
    qabs = float(np.abs(model.loads).sum())
    loaded = np.argwhere(model.loaded_nodes)
    qnorm = float(np.linalg.norm(q))
    n = sys_.dofs.n_free
    u = np.zeros(n)
    lam = 0.0

    def load_point(uv: np.ndarray) -> float:
        return float(q @ uv) / qabs

    def loaded_u(uv: np.ndarray) -> np.ndarray:
        grid = sys_.dofs.to_grid(model, uv)
        return grid[loaded[:, 0], loaded[:, 1], loaded[:, 2]].copy()

    _, K, _ = sys_.evaluate(u)
    lu = lu_factor(K)
    ut = lu.solve(q)
    if first_load_factor is None:
        first_load_factor = 0.005 * max(model.shape) * model.l0 / max(load_point(ut), 1e-300)
    dl = abs(first_load_factor) * float(np.linalg.norm(ut))
    path = [PathPoint(0, 0.0, 0.0, 0, det_sign(lu), 0.0, negative_pivots(lu), loaded_u(u))]
    du_prev: np.ndarray | None = None
    converged_all = True
    limit_step = None
    cuts = 0
    step = 0
    while step < max_steps:
        # predictor at the last converged point (K, lu, ut belong to it)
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
                luc = lu_factor(Kc)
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
        u = u + Du
        lam += dlam
        du_prev = Du
        step += 1
        if luc is None:  # converged before any correction: factor the tangent here
            _, K, _ = sys_.evaluate(u)
            luc = lu_factor(K)
        # the last corrector's tangent, one update (residual < tol) before this point, serves
        # the next predictor and the stability check
        lu = luc
        ut = lu.solve(q)
        path.append(PathPoint(step, lam, load_point(u), its, det_sign(lu), dl, negative_pivots(lu), loaded_u(u), u.copy() if keep_states else None))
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
    # loss of definiteness *before* it, with the load still rising, is a bifurcation
    bif = lost is not None and (limit_step is None or lost < limit_step)
    result = ArcLengthResult(path, limit, limit_step, lost, bif, converged_all)
    if csv_path is not None:
        result.write_csv(csv_path)
    return result


def _parabolic_max(path: list[PathPoint], k: int) -> float:
    """Load maximum of the parabola through points k-1, k, k+1 against the path length."""
    s = np.cumsum([0.0] + [p.arc_length for p in path[1:]])
    x = s[k - 1 : k + 2]
    y = np.array([path[i].load_factor for i in range(k - 1, k + 2)])
    A = np.vstack([x**2, x, np.ones(3)]).T
    a, b, c = np.linalg.solve(A, y)
    if a >= 0:
        return float(y.max())
    xm = -b / (2 * a)
    return float(max(y.max(), a * xm * xm + b * xm + c))
