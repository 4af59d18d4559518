"""Is a design stable on its loading path?  The judgement of a design, and its snap-through factor.

The methods of docs/optimize.md, "Finite deformation: every design judged on its loading path",
in the order a judgement (:func:`judge_path`, in every finite-deformation CA-IESO analysis)
runs them:

* **The set-up** (:class:`_Judgement`; the docs' point 1): the design's tangent
  (:class:`optimize.tangent.TangentModes`) and its linear response to the probe load
  (:data:`PROBE`), which gives the path's two bottom rungs.  The path is one list of
  :class:`Rung` (load factor, load-point displacement, tangent rate, ``K_t^-1 q``, state):
  pushing or popping a rung is one operation.
* **The short ramp** (:func:`_short_ramp`; "The fast judgement", points 1-3): a design whose
  parent (the design judged before it, at the same load) was stable on a path straight to
  :data:`STRAIGHT` is loaded at its design load alone, from the parent's state there, and kept
  stable if its own path is as straight and the tangent at the margin positive definite
  (:data:`SHORT_RAMP`, :data:`SHORT_MU`); anything else falls back to the ramp from zero.
* **The ramp** (:func:`_ramp`; points 1-4): static solves at :data:`RAMP` of the design load
  (and at the required margin), each from the stable rung below, every state judged by **the
  failure criteria** of :mod:`optimize.criteria` (a non-convex Newton solve, no convergence,
  an inverted voxel, a snap, a negative tangent eigenvalue, :meth:`_Judgement.judged`) and
  every step by the hidden-snap test of its tangent rates (:meth:`_Judgement.step_test`): a
  suspect step has its end's eigenvalue computed (past a bifurcation the eigenvalue narrows
  the failure), else it is halved until it is smooth or the failure tolerance wide.
* **The narrowing of the bracket** (:func:`_narrow`; point 5): between the last stable and the
  first failed load, to ``rel_tol`` (:data:`FAILURE_TOL`, 2 %), by linear interpolation of the
  lowest eigenvalue where both ends have one (it is nearly linear in the load through a
  bifurcation), by bisection otherwise; the stable end's eigenvalue is always checked and a
  rung found past a bifurcation is stepped back from (:func:`_step_back`).

Why the tests are these: a limit point crossed on the way shows as a jump of the load point
onto a remote branch (:func:`snapped`); a bifurcation as a negative eigenvalue of the tangent
at the state reached (a perfectly symmetric model relaxed symmetrically stays on its symmetric
branch past a bifurcation, under HMPS relaxation as under Newton, so that state is an unstable
equilibrium: the tangent tells); a state with an inverted voxel (:func:`min_jacobian`) is no
equilibrium at all.  With HMPS's Newton-Krylov solve, a solve from the last stable state that
keeps meeting negative curvature (:data:`hmps.newton.MAX_NEGATIVE`) is *non-convex*: the step
is halved, and one no wider than the failure tolerance that is still non-convex is a limit (no
stable state within 2 % ahead on the path; where FIRE relaxes on to an inverted or remote
state).  A limit point followed closely by a stable branch (a *mild* snap: the full beam's
1.6x design, limit at 0.98 of its load, a stable branch 1.0 mm further) is what a coarse ramp
steps over: the step lands on the upper branch, whose tangent is positive definite, and its
jump is under :data:`JUMP`; the tangent rates at the step's ends tell (:func:`hidden_snap`: on
a smooth path the secant lies between them, near enough).  Path following to limit points (arc
length on the HMPS energy) would make this exact.

:func:`hmps_snap_factor` (certificates and validation; :class:`_SnapRamp`) ramps an
(imperfect) model in 10 % steps until it snaps and bisects to 1 % (docs/formulation.md §5),
over the same rungs and criteria.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from voxel.backend import AssembledTangent, RampOptions, TangentProducts
from voxel.model import VoxelModel
from voxel.response import Response

from numerics.corners import min_jacobian, min_stretch  # noqa: F401  (re-exported: the judgement's inversion and stretch tests)

# the failure criteria and their constants, re-exported: callers import them from here
from .criteria import (  # noqa: F401
    HUMP,
    JUMP,
    REMOTE,
    SNAP,
    SOFT,
    bifurcated,
    hidden_snap,
    inverted,
    load_point,
    non_convex,
    snapped,
)

# the tangent's eigenvalues, rates and linear response (its tolerances re-exported: callers read
# them from here; its switches TANGENT_MULTIGRID, EIG_PENCIL and ONE_BLAS_THREAD are set there)
from .tangent import EIG_MAXITER, EIG_TOL, TangentModes  # noqa: F401

log = logging.getLogger(__name__)

#: The path judgement's ramp, as fractions of the design load: three static solves.  A failure
#: is narrowed afterwards and a step that hides one is halved (HUMP), so the ramp is coarse; its
#: 0.8 point keeps the last step short, where a limit close under the design load hides best
#: (1.23 against HUMP in one step from 0.5, 1.83 from 0.8).  It costs one warm solve and one
#: rate: measured on the full beam's small design, a stable judgement at 4 000x 8.1 s against
#: 6.8 s with the ramp (0.5, 1.0).  The eigenvalues are computed at the top only.
RAMP = (0.5, 0.8, 1.0)
#: Each rate solve of a judgement starts from the rate solution ``K_t^-1 q`` at the last stable
#: point of its path (the linear probe's at the first), not from zero: the states along a ramp
#: are close, so CG starts near the answer.  Measured on the full-block design at fill 0.36
#: (K_0's AMG, 1e-3): 7 iterations against 16, the rate 5e-6 from the 1e-5 value.  From a
#: start the rate's error is linear in the residual, |r| |x| / (q . x), not quadratic: 1e-3
#: divided by the cosine between the load and the response, ~1e-3-1e-2 even where the response
#: turns away from the load, which the HUMP and SNAP tests (a few per cent) allow.
RATE_WARM = True
#: Load fraction of the linear probe (the reference stiffness of :data:`SOFT` and the
#: extrapolation of the first ramp step): a linear solve, so any small value gives the same.
PROBE = 0.02
#: Relative width to which a failure load factor is narrowed (the issue's ~2 %).
FAILURE_TOL = 0.02
#: The fast judgement: each ramp point's static solve starts from the *parent*
#: design's equilibrium at the same load (the design judged before, which differs by 1-2 % of
#: its voxels), not from the ramp point below.  Newton then starts next to the answer, as the
#: unjudged analysis of a run does (~2 % of a judgement's cost at full scale).  Every test of
#: the full judgement is made on the state so reached, against the ramp point below, as
#: before; the state is kept only if all pass with room to spare (:data:`SMOOTH`,
#: :data:`BRANCH`), else the point is solved again from the ramp point below and judged
#: exactly as the full judgement judges it (a *fallback*).  The rate and linear solves start
#: from the parent's vectors too.  A parent that was not stable, or whose path was not
#: smooth, lends nothing: its child is judged in full.  Off by default: measured along the
#: half block's Case 1 run (2 500x; benchmarks/RESULTS.md, "Judged 3D runs faster: the short
#: ramp"), Newton from the parent's state took *more* iterations than from the ramp point below
#: on the curved paths where it applies (fill 0.05-0.13: 11-19 Newton / 137-221 CG iterations a
#: judgement against 10-12 / 107-140), the removed voxels' neighbourhood relaxing locally where
#: the point below is a smooth load increment; the short ramp (:data:`SHORT_RAMP`) takes the
#: straight paths.
PARENT_START = False
#: The short ramp on a straight path (:data:`STRAIGHT`); off: every design the whole ramp.
SHORT_RAMP = True
#: A parent-started ramp step is kept only if its secant (load-point displacement over load
#: factor) is at most this many times the larger end rate, below the full judgement's
#: :data:`HUMP` (1.1), where a step is halved.  On a monotone path the secant lies between
#: the end rates (ratio <= 1; measured on softening paths 0.90-0.99); a linear path gives 1 to
#: the rates' accuracy (RATE_TOL), so 1.0 itself would be a knife edge: 2 % above it is solver
#: noise, not a hump.  A step above it is judged from the ramp point below, in full.
SMOOTH = 1.02
#: ... and only if the whole field moved as the tangent says: the trapezoid of the two end
#: rate vectors (``K_t^-1 q`` at each end: the path's derivative on a smooth path) predicts
#: the step's displacement to this fraction of its norm.  A solve that landed on another
#: branch moved by a jump that no tangent explains; a smooth step's trapezoid error is of
#: the order of the step squared times the path's third derivative over twelve (measured on
#: the runs: benchmarks/RESULTS.md, "Measurements cited by the code").
BRANCH = 0.1
#: The short ramp: a design whose parent's path was *straight* (the state at the
#: design load and the tangent rate vectors at the probe and there agreeing to this fraction,
#: :func:`straightness`) is first loaded at the design load itself (from the parent's state
#: there), and its state at the margin extrapolated along the tangent; it is kept stable only
#: if its own path is as straight, every test of the full judgement passes at the design load,
#: no voxel of the margin's state is inverted and the lowest eigenvalue there is at least
#: :data:`SHORT_MU`; else the full ramp judges it from zero.  Why the
#: ramp's rungs may then be skipped: on a path straight to 1 % (a) no snap or hidden snap can
#: lie between the probe and the design load (the full judgement's tests fire at a secant 10 %
#: above the end rates, HUMP, or a jump of 10 % of the displacement, REMOTE: a path within 1 %
#: of its tangent at both ends and of the straight line has neither); (b) the tangent is
#: affine in the load to the same order (the stresses are linear in it), and the lowest
#: eigenvalue of an affine pencil is a concave function of the load, positive at the probe
#: (the linear CG converged on a design held by its supports) and at the top: so positive on
#: the whole path, no bifurcation before the top.  Measured: the half block's Case 1 designs
#: at 2 500x deviate 1e-4 from straight (benchmarks/RESULTS.md, "Measurements cited by the
#: code").
STRAIGHT = 0.01
#: ... and only if the lowest tangent eigenvalue at the margin is at least this: a design whose
#: eigenvalue there is within the eigensolve's accuracy of zero (EIG_TOL: ~1e-5) or near it is
#: judged on the full ramp, whose verdict then decides (the designs far from failure: 0.07-0.09 in
#: the pencil of earlier releases, the E_art floor; their structural modes' 0.27-0.63 now,
#: EIG_PENCIL).
SHORT_MU = 1e-3
#: Start each rung's Newton solve of the fast judgement (and each narrowing trial's, and each
#: step of the certificate's snap ramp) from the tangent predictor ``u_k + (a - a_k) K_t^-1 q``
#: of the stable state below, whose rate vector the hidden-snap test has just solved for,
#: instead of from ``u_k`` itself (a predictor that inverts a voxel falls back to ``u_k``).  It
#: saves Newton's first step (the full block's 5 % design: 10 against 14 Newton iterations,
#: the judgement 17.9 s against 21.6 s), but it is **off**: it changes verdicts on the unsafe
#: side near failure.  Measured along the half block's Case 2 run (7 500x, shadow run,
#: benchmarks/RESULTS.md, "The predictor changes verdicts near failure"), 3 of 79 designs:
#: Newton from the state below meets
#: negative curvature on its way to a rung near a bifurcation (the full judgement then calls a
#: limit), Newton from the predictor does not, and the design is then judged by the
#: eigenvalue at the top alone, which LOBPCG (one mode, started from the previous design's)
#: can miss: a design that bifurcates at 7 407x was called stable.  The non-convexity met
#: from the state below is one of the full judgement's nets, and a shortcut may not remove it.
PREDICTOR = False


class StabilityError(ValueError):
    """A judgement that cannot be made: the design is a mechanism, or a solve at a load in the
    linear range failed."""


def _start(
    model: VoxelModel, u: np.ndarray, load_factor: float, active: np.ndarray | None = None
) -> Response:
    """A displacement field as a warm start for a backend's solve at ``load_factor`` (``active``:
    the nodes where it is known, by default ``model``'s; a backend fills the others)."""
    return Response(
        u=u,
        element_energy=np.zeros(model.shape),
        compliance=0.0,
        strain_energy=0.0,
        load_factor=load_factor,
        converged=True,
        active=model.active_nodes if active is None else active,
    )


def _predicted(
    model: VoxelModel,
    dofs: Any,
    u: np.ndarray,
    below: float,
    load_factor: float,
    vector: np.ndarray,
) -> Response | None:
    """The tangent predictor ``u + (load_factor - below) K_t^-1 q`` of the state ``u`` at ``below``
    (``vector``: its free-DOF ``K_t^-1 q`` in the numbering ``dofs``) as a warm start at
    ``load_factor`` (:data:`PREDICTOR`), or None if it inverts a voxel."""
    w = u + (load_factor - below) * dofs.to_grid(model, vector)
    return _start(model, w, load_factor) if min_jacobian(model, w) > 0.0 else None


# -- the path judgement ------------------------------------------------------------------------
def ramp_solver(backend: Any) -> dict[str, Any]:
    """Keyword arguments of the judgement's and the snap ramp's static solves.

    A backend that declares them (:class:`voxel.backend.RampOptions`: HMPS stopping on the
    residual asks for Newton-Krylov, whatever relaxation the run analyses with; the
    equilibria are the backend's own, so the verdicts are those of its FIRE, the arch's
    bracket identical, tests/test_newton.py, at a fraction of the cost: the padded full
    beam's 112-step 1.6x run took 16.1 min against 43.5 min, benchmarks/RESULTS.md).  Other
    backends: nothing.
    """
    return backend.ramp_options() if isinstance(backend, RampOptions) else {}


@dataclass
class ParentPath:
    """What a stable judgement lends the next design's (:data:`SHORT_RAMP`, :data:`PARENT_START`).

    Attributes
    ----------
    design_load : float
        The load factor ``alpha`` it was judged at.
    states : dict of float to ndarray, shape (nx+1, ny+1, nz+1, 3)
        The equilibrium [m] at the design load; with :data:`PARENT_START`, at each ramp load
        factor (design load and margin included).
    rates : dict of float to ndarray, shape (nx+1, ny+1, nz+1, 3)
        ``K_t^-1 q`` [m] (per unit load factor) at each of those states.
    linear : ndarray, shape (nx+1, ny+1, nz+1, 3)
        ``K^-1 q`` at zero displacement [m] (the linear probe's, per unit load factor).
    active : ndarray of bool, shape (nx+1, ny+1, nz+1)
        The parent design's active nodes (a warm start fills the others from their neighbours).
    straight : bool
        Its path from the probe to the design load was straight to :data:`STRAIGHT`
        (:func:`straightness`): its child tries the short ramp.
    """

    design_load: float
    states: dict[float, np.ndarray]
    rates: dict[float, np.ndarray]
    linear: np.ndarray
    active: np.ndarray
    straight: bool = False

    def arrays(self) -> dict[str, np.ndarray]:
        """The path as named arrays (a run's checkpoint keeps it: a resumed run judges its next
        design as the uninterrupted run does)."""
        loads = sorted(self.states)
        return {
            "loads": np.array([self.design_load] + loads),
            "states": np.stack([self.states[a] for a in loads]),
            "rates": np.stack([self.rates[a] for a in loads]),
            "linear": self.linear,
            "active": self.active,
            "straight": np.array(self.straight),
        }

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> ParentPath:
        """The inverse of :meth:`arrays`."""
        loads = [float(x) for x in a["loads"][1:]]
        return cls(
            float(a["loads"][0]),
            dict(zip(loads, a["states"])),
            dict(zip(loads, a["rates"])),
            a["linear"],
            a["active"].astype(bool),
            bool(a["straight"]) if "straight" in a else False,
        )


@dataclass
class PathVerdict:
    """What loading a design from zero to its design load showed.

    Attributes
    ----------
    stable : bool
        The design reached ``required_margin x`` the design load on a stable equilibrium path.
    design_load : float
        The design load factor ``alpha``.
    failure_factor : float or None
        Load factor at which it fails (limit point or bifurcation), to ``rel_tol``; None if stable.
    bracket : (float, float) or None
        Last stable and first failed load factors.
    kind : str
        ``"stable"``, ``"bifurcation"`` (a negative tangent eigenvalue on the path reached),
        ``"limit"`` (a snap onto a remote branch), ``"inversion"`` (a voxel turned inside out:
        :func:`min_jacobian`, the material's own collapse, e.g. under a point load) or
        ``"no-convergence"``.
    lowest_eigenvalue : float or None
        Lowest eigenvalue of ``(K_t, K_0)`` at the design load (stable) or at the last stable
        state of the bracket where it was computed.
    response : Response
        The equilibrium at the design load if stable, else the last stable state (the state
        whose sensitivities an optimiser should use).
    mode : ndarray or None
        (n_free,) the lowest tangent mode at that state (``TangentModes`` numbering).
    curve : list of (float, float)
        (load factor, load-point displacement [m]) of the stable states, increasing load.
    solves, eigensolves, rate_solves : int
        Static solves, eigenvalue computations and tangent-rate solves spent.
    seconds : float
    required_margin : float
        The margin the judgement asked for (1: the design load itself).
    """

    stable: bool
    design_load: float
    failure_factor: float | None
    bracket: tuple[float, float] | None
    kind: str
    lowest_eigenvalue: float | None
    response: Response
    mode: np.ndarray | None = field(default=None, repr=False)
    modes: TangentModes | None = field(default=None, repr=False)
    curve: list[tuple[float, float]] = field(default_factory=list)
    solves: int = 0
    eigensolves: int = 0
    seconds: float = 0.0
    required_margin: float = 1.0
    rate_solves: int = 0
    #: What the judgement lends the next design's (None: it was not stable, or not smooth).
    path: ParentPath | None = field(default=None, repr=False)
    #: Ramp points kept from a start at the parent's state (the short ramp's: 1), and the
    #: fallbacks to the full judgement because a test did not pass with room to spare.
    parent_points: int = 0
    fallbacks: int = 0
    #: Seconds [s] and work by part: "setup", "linear", "static", "rates", "eigen" (seconds);
    #: "newton" (Newton iterations), "krylov" (their CG iterations), "products" (tangent
    #: products of the linear, rate and eigenvalue solves); "short" (1: the short ramp gave
    #: the verdict); "straightness" (of the path to the design load, where it lends).
    cost: dict[str, float] = field(default_factory=dict)

    @property
    def mode_grid(self) -> np.ndarray | None:
        """:attr:`mode` as a node-grid field (nx+1, ny+1, nz+1, 3), largest component 1."""
        if self.mode is None or self.modes is None:
            return None
        return self.modes.mode_field(self.mode)

    def mode_energy(self) -> np.ndarray | None:
        """The strain energy of :attr:`mode` per voxel, (nx, ny, nz), sum 1 (see
        :meth:`TangentModes.mode_energy`)."""
        if self.mode is None or self.modes is None:
            return None
        return self.modes.mode_energy(self.mode)

    @property
    def margin(self) -> float | None:
        """``failure_factor / design_load`` (below 1: fails before the design load); None if
        stable."""
        return None if self.failure_factor is None else self.failure_factor / self.design_load

    def summary(self) -> str:
        """One line for logs and history notes."""
        m = self.required_margin
        if self.stable:
            mu = (
                ""
                if self.lowest_eigenvalue is None
                else f", lowest tangent eigenvalue {self.lowest_eigenvalue:.3g}"
            )
            upto = f" and up to {m:g}x it" if m > 1.0 else ""
            return f"stable at {self.design_load:g}x{upto}{mu}"
        short = (
            f": carries the load, short of the required margin {m:g}" if self.margin >= 1.0 else ""
        )
        return (
            f"fails at {self.failure_factor:.5g}x ({self.kind}, {self.margin:.3f} of the design "
            f"load{short})"
        )


def straightness(
    u1: np.ndarray, v1: np.ndarray, a1: float, u2: np.ndarray, v2: np.ndarray, a2: float
) -> float:
    """How far a path step is from straight (docs/optimize.md, "The fast judgement", point 2).

    The larger of ``|v2 - v1| / |v1|`` (the tangent rate vectors ``K_t^-1 q`` at its ends,
    free DOFs [m]) and ``|u2 - u1 - (a2 - a1) v1| / |u2 - u1|`` (the step's displacement
    against the tangent at its start).  0 on a linear path; a quadratic path, which the
    trapezoid of :data:`BRANCH` cannot see, shows in the first term."""
    du = u2 - u1
    n1, nd = float(np.linalg.norm(v1)), float(np.linalg.norm(du))
    if n1 == 0.0 or nd == 0.0:
        return math.inf
    return max(float(np.linalg.norm(v2 - v1)) / n1, float(np.linalg.norm(du - (a2 - a1) * v1)) / nd)


# -- the rungs of a loading path ----------------------------------------------------------------
@dataclass
class Rung:
    """One load level a path has reached stably: what the judgement and the snap ramp keep of it.

    Attributes
    ----------
    load : float
        The load factor.
    displacement : float
        The load-point displacement there [m] (:func:`load_point`).
    rate : float
        The tangent rate of the load-point displacement, ``d(load point)/d(load factor)`` [m]
        (:meth:`TangentModes.rate`; NaN where not known).
    start : ndarray, shape (n_free,), or None
        Its ``K_t^-1 q`` [m] (per unit load factor): the next rate solve's start
        (:data:`RATE_WARM`) and the tangent predictor (:data:`PREDICTOR`).
    state : Response or None
        The equilibrium; None for the bottom rungs that no static solve reached (zero load,
        and the linear probe until the narrowing solves at it).
    """

    load: float
    displacement: float
    rate: float
    start: np.ndarray | None
    state: Response | None = None


def curve_of(rungs: list[Rung]) -> list[tuple[float, float]]:
    """(load factor, load-point displacement [m]) of each rung: the path :func:`snapped` reads."""
    return [(g.load, g.displacement) for g in rungs]


def _ramp_extra(backend: Any, newton: bool) -> dict[str, Any]:
    """Keyword arguments of the judgement's static solves.

    HMPS: Newton-Krylov without its FIRE fallback: a solve that meets negative curvature
    repeatedly has left the stable path (:func:`non_convex`), and FIRE's relaxation to a
    remote or inverted state costs 10-40x a Newton solve only to be judged failed.  With
    ``newton`` False, the FIRE judgement, whatever the backend's own relaxation."""
    extra = ramp_solver(backend)
    if extra and not newton:
        extra = {"relaxation": "fire"}
    elif extra:
        extra["fallback"] = False
    return extra


class _Judgement:
    """One design's judgement while it runs: the design, its tangent, one list of rungs, the
    eigenvalues computed and the counters; its methods are the steps the ramp and the narrowing
    share (docs/optimize.md, "Finite deformation: every design judged on its loading path").

    Set up as the docs' point 1 says: the linear response to the probe load (conjugate
    gradients on the tangent at rest, from the parent's ``K^-1 q`` where it lends one) gives
    the two bottom rungs, zero and the probe, whose rate is the linear one.
    """

    def __init__(
        self,
        backend: Any,
        model: VoxelModel,
        alpha: float,
        rel_tol: float,
        loads: list[float],
        margin: float,
        newton: bool,
        predict: bool,
        first: float,
        parent: ParentPath | None,
        start_mode: np.ndarray | None,
    ) -> None:
        self.t0 = time.perf_counter()
        self.backend, self.model, self.alpha, self.rel_tol = backend, model, alpha, rel_tol
        self.loads, self.top, self.margin, self.predict = loads, loads[-1], margin, predict
        self.cost = dict.fromkeys(
            ("setup", "linear", "static", "rates", "eigen", "newton", "krylov", "products"), 0.0
        )
        with self.timed("setup"):
            self.modes = modes = TangentModes(model, backend)
        # the parent's path, where it is of the same load (SHORT_RAMP, PARENT_START); dropped
        # at the first fallback
        same = (
            parent is not None
            and parent.design_load == alpha
            and parent.linear.shape == model.node_shape + (3,)
        )
        self.lend = parent if (PARENT_START or SHORT_RAMP) and same else None
        self.solves = self.eigensolves = self.rate_solves = 0
        self.parent_points = self.fallbacks = 0
        self.refined = False  # a ramp step was halved: the path lends nothing (not smooth)
        # the largest secant / larger end rate of the ramp steps kept (a smooth path: <= SMOOTH)
        self.max_ratio = 0.0
        self.short = False  # the verdict came from the short ramp (STRAIGHT)
        self.probe = probe = PROBE * alpha
        with self.timed("linear"):
            lin = None if self.lend is None else modes.dofs.from_grid(self.lend.linear)
            self.u_lin = modes.linear_response(probe, start=lin)
        d = load_point(model, self.u_lin)
        vec = modes.rate_vector  # the next rate solve's start (RATE_WARM)
        self.rungs = [Rung(0.0, 0.0, d / probe, vec), Rung(probe, d, d / probe, vec)]
        #: the first ramp point's start: the linear response, scaled
        self.first = _start(model, self.u_lin * (first / PROBE), first * alpha)
        #: load factor -> (lowest eigenvalue, its vectors)
        self.eig: dict[float, tuple[float, np.ndarray]] = {}
        #: the eigensolves' start while none was computed (the caller's mode), then the last
        self.hint = None if start_mode is None else modes.dofs.from_grid(start_mode)
        self.extra = _ramp_extra(backend, newton)

    @contextlib.contextmanager
    def timed(self, part: str) -> Any:
        """Add the block's seconds to :attr:`cost` ``[part]``."""
        t = time.perf_counter()
        try:
            yield
        finally:
            self.cost[part] += time.perf_counter() - t

    @property
    def last(self) -> Rung:
        """The highest rung reached."""
        return self.rungs[-1]

    def solve(self, a: float, initial: Response) -> Response | None:
        """A static solve; None if the backend blew up (a divergence is a failure to converge)."""
        self.solves += 1
        try:
            with self.timed("static"):
                r = self.backend.solve(self.model, load_factor=a, initial=initial, **self.extra)
        except (RuntimeError, FloatingPointError) as exc:  # HMPSDivergence is a RuntimeError
            log.info("the solve at %.6g x diverged: %s", a, exc)
            return None
        self.cost["newton"] += r.info.get("newton_iterations", 0) if r.info else 0
        self.cost["krylov"] += r.info.get("krylov_iterations", 0) if r.info else 0
        return r

    def from_below(self, a: float) -> Response:
        """The start of a solve at ``a`` above the last stable state: that state, or (``predict``)
        its tangent predictor, where the rate vector is known and no voxel of it is inverted."""
        last = self.last
        if not (self.predict and PREDICTOR and last.start is not None and a > last.load):
            return last.state
        return (
            _predicted(self.model, self.modes.dofs, last.state.u, last.load, a, last.start)
            or last.state
        )

    def lowest(self, a: float, r: Response) -> float:
        """The lowest tangent eigenvalue at the state ``r`` at ``a`` (kept in :attr:`eig`)."""
        self.eigensolves += 1
        # start from the most critical mode met so far in this judgement, not the last one: a
        # state below the bifurcation has the E_art particle modes (~0.08) lowest, and LOBPCG
        # started from one of them stays in that cluster while the buckling mode has fallen
        # below it.  Measured on the half block's small design (benchmarks/RESULTS.md): started
        # from the 1 250x state's particle mode, the 1 905x state gave 0.0793 where its lowest
        # is -0.0178, and the judgement put the bifurcation at 1 928x, not 1 848x
        start = min(self.eig.values(), key=lambda e: e[0])[1] if self.eig else self.hint
        with self.timed("eigen"):
            vals, vecs = self.modes.lowest(r.u, start)
        if not np.all(np.isfinite(vals)):
            raise StabilityError(
                f"{self.model.name}: the tangent's eigenvalues at {a:g}x are not finite"
            )
        self.hint = vecs
        self.eig[a] = (float(vals[0]), vecs)
        return float(vals[0])

    def judged(self, a: float, r: Response | None, at_end: bool) -> str:
        """'' if the state ``r`` at ``a`` is stable on the path so far, else how it failed: the
        failure criteria of docs/optimize.md's points 1-4, in this order."""
        if non_convex(r):
            return "non-convex"
        if r is None or not r.converged:
            return "no-convergence"
        if inverted(self.model, r.u):
            return "inversion"
        if snapped(curve_of(self.rungs), a, load_point(self.model, r)):
            return "limit"
        # Newton's last CG met negative curvature: the state is unstable; the eigenvalue says
        # by how much (and steers the narrowing), wherever on the ramp it is
        if (at_end or r.info.get("unstable")) and bifurcated(self.lowest(a, r)):
            return "bifurcation"
        return ""

    def step_test(self, a: float, r: Response) -> tuple[str, float, np.ndarray | None]:
        """:func:`hidden_snap` of the step from the last stable state to ``r``; ``r``'s rate and
        its ``K_t^-1 q`` (docs/optimize.md, the judgement's point 2)."""
        self.rate_solves += 1
        with self.timed("rates"):
            rate = self.modes.rate(r.u, start=self.last.start if RATE_WARM else None)
        a1, d1, s1 = self.last.load, self.last.displacement, self.last.rate
        d = load_point(self.model, r)
        ratio = (d - d1) / (a - a1) / max(s1, rate) if math.isfinite(rate) else math.inf
        log.debug("step %.6g -> %.6g x: secant / larger end rate %.3g", a1, a, ratio)
        how = hidden_snap(a1, d1, s1, a, d, rate, self.rel_tol)
        if not how:
            self.max_ratio = max(self.max_ratio, ratio)
        return how, rate, self.modes.rate_vector

    def lent_step(self, a: float, r: Response | None) -> tuple[float, np.ndarray] | None:
        """The state ``r`` at ``a``, solved from the parent's state there: its rate and
        ``K_t^-1 q`` if every test of the full judgement passes with room to spare (a smooth
        step, :data:`SMOOTH`; the field moved as the end tangents say, :data:`BRANCH`), else
        None (:data:`PARENT_START`)."""
        if r is None or self.judged(a, r, a == self.top):
            return None
        modes, last = self.modes, self.last
        self.rate_solves += 1
        with self.timed("rates"):
            rate = modes.rate(r.u, start=[modes.dofs.from_grid(self.lend.rates[a]), last.start])
        vec = modes.rate_vector
        a1, d1, s1 = last.load, last.displacement, last.rate
        if vec is None or not math.isfinite(rate) or last.start is None:
            return None
        ratio = (load_point(self.model, r) - d1) / (a - a1) / max(s1, rate)
        below = last.state.u if last.state is not None else self.u_lin
        du = modes.dofs.from_grid(r.u) - modes.dofs.from_grid(below)
        trapezoid = du - 0.5 * (a - a1) * (last.start + vec)
        defect = float(np.linalg.norm(trapezoid) / max(float(np.linalg.norm(du)), 1e-300))
        log.debug(
            "step %.6g -> %.6g x from the parent's state: secant / larger end rate %.3g, "
            "trapezoid defect %.3g",
            a1,
            a,
            ratio,
            defect,
        )
        if not (ratio <= SMOOTH and defect <= BRANCH):
            log.info(
                "%s: the step %.6g -> %.6g x from the parent's state is not smooth enough to "
                "keep: secant / larger end rate %.3g (at most %g), trapezoid defect %.3g "
                "(at most %g)",
                self.model.name,
                a1,
                a,
                ratio,
                SMOOTH,
                defect,
                BRANCH,
            )
            return None
        self.max_ratio = max(self.max_ratio, ratio)
        self.cost["defect"] = max(self.cost.get("defect", 0.0), defect)
        return rate, vec

    def lends(self) -> ParentPath | None:
        """What a stable judgement lends the next design's, if its path was smooth (no step
        halved, every ratio at most :data:`SMOOTH`, every rate vector known), else None."""
        rungs, modes, alpha = self.rungs, self.modes, self.alpha
        if not (
            self.max_ratio <= SMOOTH
            and not self.refined
            and all(g.start is not None for g in rungs[1:])
        ):
            return None
        at = {g.load: k for k, g in enumerate(rungs)}
        grid = lambda x: modes.dofs.to_grid(self.model, x)  # noqa: E731
        # what the next judgement can use: the state and rate at every ramp point for the
        # parent's starts, else at the design load alone (the short ramp's start): the run's
        # checkpoint keeps it, 2 node-grid fields a point (6.7 MB each on the full block)
        kept = [b for b in self.loads if b in at] if PARENT_START else [alpha]
        k = at[alpha]
        dev = straightness(
            modes.dofs.from_grid(self.u_lin),
            rungs[1].start,
            self.probe,
            modes.dofs.from_grid(rungs[k].state.u),
            rungs[k].start,
            alpha,
        )
        self.cost["straightness"] = dev
        return ParentPath(
            alpha,
            {b: rungs[at[b]].state.u for b in kept},
            {b: grid(rungs[at[b]].start) for b in kept},
            grid(rungs[1].start),
            self.model.active_nodes,
            straight=dev <= STRAIGHT,
        )

    def verdict(
        self,
        stable: bool,
        kind: str,
        failure: float | None,
        bracket: tuple[float, float] | None,
        r: Response,
        a: float,
    ) -> PathVerdict:
        """The verdict, with the eigenvalue and mode at ``a`` (the state ``r``'s load)."""
        mu, vecs = self.eig.get(a, (None, None))
        mode = None if vecs is None else vecs[:, 0]
        self.cost["products"] = self.modes.products
        lent = self.lends() if stable else None
        self.cost["short"] = float(self.short)
        v = PathVerdict(
            stable,
            self.alpha,
            failure,
            bracket,
            kind,
            mu,
            r,
            mode,
            self.modes,
            curve_of(self.rungs)[1:],
            self.solves,
            self.eigensolves,
            time.perf_counter() - self.t0,
            self.margin,
            self.rate_solves,
            path=lent,
            parent_points=self.parent_points,
            fallbacks=self.fallbacks,
            cost=self.cost,
        )
        log.info(
            "path judgement of %s at %gx: %s (%d solves, %d rates, %d eigensolves, %d of %d "
            "ramp points from the parent's, %.1f s)",
            self.model.name,
            self.alpha,
            v.summary(),
            self.solves,
            self.rate_solves,
            self.eigensolves,
            self.parent_points,
            len(self.loads),
            v.seconds,
        )
        return v

    def probe_state(self) -> None:
        """The static solve at the probe load (from the linear response) onto the probe rung:
        the lowest stable state the narrowing can fall back to."""
        model, probe = self.model, self.probe
        r = self.solve(probe, _start(model, self.u_lin, probe))
        if r is None or not r.converged:
            raise StabilityError(
                f"{model.name}: the static solve at {probe:g}x (the linear range) did not converge"
            )
        self.last.displacement = load_point(model, r)
        self.last.state = r


# -- the short ramp (docs/optimize.md, "The fast judgement") --------------------------------------
def _short_ramp(j: _Judgement) -> PathVerdict | None:
    """The short ramp: the design load from the parent's state there; its verdict if the path to
    it is straight and the state at the margin (its straight extrapolation) is stable, else None
    after counting the fallback (the full ramp from zero follows, as the full judgement).

    docs/optimize.md, "The fast judgement", points 1-3 (:data:`SHORT_RAMP`, :data:`STRAIGHT`,
    :data:`SHORT_MU`)."""
    model, modes, alpha, lend = j.model, j.modes, j.alpha, j.lend
    ok = False
    r = j.solve(alpha, _start(model, lend.states[alpha], alpha, lend.active))
    if r is not None and not j.judged(alpha, r, alpha == j.top):
        j.rate_solves += 1
        with j.timed("rates"):
            rate = modes.rate(r.u, start=[modes.dofs.from_grid(lend.rates[alpha]), j.last.start])
        vec = modes.rate_vector
        if vec is not None and math.isfinite(rate):
            dev = straightness(
                modes.dofs.from_grid(j.u_lin),
                j.rungs[1].start,
                j.probe,
                modes.dofs.from_grid(r.u),
                vec,
                alpha,
            )
            ok = dev <= STRAIGHT and not snapped(curve_of(j.rungs), alpha, load_point(model, r))
            if not ok:
                log.info(
                    "%s: the path to %.6g x is not straight (%.3g, at most %g): the full ramp",
                    model.name,
                    alpha,
                    dev,
                    STRAIGHT,
                )
    if ok:
        ok, points = _short_top(j, Rung(alpha, load_point(model, r), rate, vec, r))
    if ok:
        j.short = True
        j.parent_points = 1
        j.rungs.extend(points)
        return j.verdict(True, "stable", None, None, points[0].state, j.top)
    j.fallbacks += 1
    j.lend = None  # the full ramp from zero, as the full judgement
    j.eig.clear()
    return None


def _short_top(j: _Judgement, design: Rung) -> tuple[bool, list[Rung]]:
    """The short ramp's test at the top: the rung at the design load, and at the margin its
    state extrapolated along the tangent, not inverted and with its lowest eigenvalue at least
    :data:`SHORT_MU` (at the design load itself where it is the top)."""
    alpha, top = j.alpha, j.top
    if top > alpha:
        # the margin's state, extrapolated along the tangent: on a path straight to STRAIGHT its
        # error is below STRAIGHT x (top - alpha)^2 / 2 alpha of the displacement (2e-6 at
        # 1.02x), far under what moves the eigenvalue's sign; a lowest eigenvalue there under
        # SHORT_MU is judged on the full ramp all the same
        u_top = design.state.u + (top - alpha) * j.modes.dofs.to_grid(j.model, design.start)
        at_top = _start(j.model, u_top, top)
        ok = not inverted(j.model, u_top) and j.lowest(top, at_top) >= SHORT_MU
        margin = Rung(top, load_point(j.model, at_top), design.rate, design.start, at_top)
        return ok, [design, margin]
    return j.eig[alpha][0] >= SHORT_MU, [design]


# -- the ramp (docs/optimize.md, the judgement's points 1-4) --------------------------------------
def _ramp(j: _Judgement) -> tuple[str, float]:
    """Load the design up the ramp (the design load's fractions, then the margin), each rung
    solved from the stable one below, and judge each state by the failure criteria.

    docs/optimize.md, the judgement's points 1-4: a failure is a non-convex solve that halving
    cannot make convex, an inverted voxel, a snap between two rungs (a jump, or a step that
    hides a limit however it is halved: :func:`hidden_snap`) or a negative eigenvalue at the
    top, or at a rung whose Newton solve met negative curvature, or at the end of a suspect
    step (past a bifurcation the bracket is narrowed by the eigenvalue, not by halving).

    Returns
    -------
    kind : str
        ``""`` if every rung is stable, else how the first failed one failed.
    failed_at : float
        The failed rung's load factor (0 if none failed).
    """
    pending = list(j.loads)
    while pending:
        a = pending[0]
        lend = j.lend
        if PARENT_START and lend is not None and a in lend.states and not lend.straight:
            if _rung_from_parent(j, a):
                pending.pop(0)
                continue
        r = j.solve(a, j.from_below(a) if j.last.state is not None else j.first)
        kind, how, rate, start = _judge_rung(j, a, r)
        if how == "refine":  # halve the step; the state at a is solved again from the midpoint
            j.refined = True
            pending.insert(0, 0.5 * (j.last.load + a))
            j.eig.pop(a, None)  # that state is another one
            continue
        if kind:
            return kind, a
        j.rungs.append(Rung(a, load_point(j.model, r), rate, start, r))
        pending.pop(0)
    return "", 0.0


def _judge_rung(
    j: _Judgement, a: float, r: Response | None
) -> tuple[str, str, float, np.ndarray | None]:
    """The failure criteria on the ramp's state ``r`` at ``a``: how it failed (``""``: stable),
    ``"refine"`` where the step must be halved, and the state's rate and ``K_t^-1 q``."""
    # at the top the eigenvalue first: past a bifurcation the symmetric branch may have humps of
    # its own, and refining them would be wasted
    kind = j.judged(a, r, a == j.top)
    how, rate, start = "", math.nan, None
    if kind == "non-convex":
        # Newton from the last stable state met negative curvature: a step too long, or no
        # stable state ahead; halved down to the failure tolerance, then a limit
        wide = (a - j.last.load) / j.last.load > j.rel_tol
        kind, how = ("", "refine") if wide else ("limit", "")
    elif not kind:
        how, rate, start = j.step_test(a, r)
        if how and a not in j.eig and bifurcated(j.lowest(a, r)):
            # a suspect step that ends past a bifurcation: no refinement, the bracket is
            # narrowed by the eigenvalue
            how = "bifurcation"
        if how != "refine":
            kind = how
    return kind, how, rate, start


def _rung_from_parent(j: _Judgement, a: float) -> bool:
    """The rung at ``a`` solved from the parent's state there (:data:`PARENT_START`): pushed if
    every test passes with room to spare (True), else the fallback counted (False; from here on
    the full judgement)."""
    r = j.solve(a, _start(j.model, j.lend.states[a], a, j.lend.active))
    kept = j.lent_step(a, r)
    if kept is not None:
        j.parent_points += 1
        j.rungs.append(Rung(a, load_point(j.model, r), kept[0], kept[1], r))
        return True
    log.info(
        "%s at %.6g x: the state from the parent's did not pass every test with room to "
        "spare; solved again from %.6g x",
        j.model.name,
        a,
        j.last.load,
    )
    j.fallbacks += 1
    j.lend = None
    j.eig.pop(a, None)  # that state is another one
    return False


# -- the narrowing of the bracket (docs/optimize.md, the judgement's point 5) ---------------------
def _narrow(j: _Judgement, kind: str, failed_at: float) -> PathVerdict:
    """Narrow the failure to ``rel_tol`` between the last stable rung ``lo`` (its state starts
    every trial) and the first failed load ``hi``, and give the failed verdict.

    docs/optimize.md, the judgement's point 5: linear interpolation of the eigenvalue where both
    ends have one (it is nearly linear in the load through a bifurcation), bisection otherwise;
    the stable end's eigenvalue is always checked, and a rung found past a bifurcation is
    stepped back from.  A failure before the first ramp point is narrowed from the probe."""
    if j.last.state is None:  # failed before the first ramp point: narrow down from the probe
        j.probe_state()
    lo, hi = j.last.load, failed_at
    while True:
        narrow = (hi - lo) / lo <= j.rel_tol
        mu_hi = j.eig.get(hi, (None,))[0]
        # the stable end's eigenvalue where it steers the narrowing, and always at the end: a
        # rung judged by the snap and rate tests alone may lie past a bifurcation
        if lo in j.eig:
            mu_lo = j.eig[lo][0]
        else:
            mu_lo = j.lowest(lo, j.last.state) if mu_hi is not None or narrow else None
        if mu_lo is not None and bifurcated(mu_lo):
            # the rung below was judged by the snap test alone and is past a bifurcation too:
            # it becomes the failed end, the rung below it the stable one
            hi, kind = lo, "bifurcation"
            lo = _step_back(j, lo)
            continue
        if narrow:
            break
        trial = _trial_load(lo, hi, mu_lo, mu_hi)
        how, rung = _try(j, trial)
        if how:
            hi, kind = trial, how
        else:
            lo = trial
            j.rungs.append(rung)
    return j.verdict(False, kind, _failure_load(j.eig, lo, hi), (lo, hi), j.last.state, lo)


def _step_back(j: _Judgement, lo: float) -> float:
    """Pop the rung at ``lo`` (found past a bifurcation); the new stable end's load (the probe's
    static solve where no solved rung is left)."""
    j.rungs.pop()
    if j.last.state is None:
        if lo == j.probe:
            raise StabilityError(
                f"{j.model.name}: the tangent is not positive definite at "
                f"{j.probe:g}x (the linear range): a mechanism"
            )
        j.probe_state()
    return j.last.load


def _trial_load(lo: float, hi: float, mu_lo: float | None, mu_hi: float | None) -> float:
    """The next trial inside ``(lo, hi)``: the eigenvalue's zero where the ends' eigenvalues
    bracket one (regula falsi, kept inside 10-90 % of the bracket), else the geometric mean."""
    if mu_hi is not None and mu_lo is not None and mu_lo > 0 > mu_hi:
        t = mu_lo / (mu_lo - mu_hi)
        return lo + min(0.9, max(0.1, t)) * (hi - lo)
    return math.sqrt(lo * hi)


def _try(j: _Judgement, trial: float) -> tuple[str, Rung | None]:
    """A narrowing trial from the stable end: how it failed and None, or ``""`` and its rung.
    The bracket only narrows: a trial off the stable path, or a step that may hide a limit,
    counts as a failed end (a limit)."""
    r = j.solve(trial, j.from_below(trial))
    how = j.judged(trial, r, True)
    if how == "non-convex":
        how = "limit"
    if how:
        return how, None
    hidden, rate, start = j.step_test(trial, r)
    if hidden:
        return "limit", None
    return "", Rung(trial, load_point(j.model, r), rate, start, r)


def _failure_load(eig: dict[float, tuple[float, np.ndarray]], lo: float, hi: float) -> float:
    """The failure load in the bracket ``[lo, hi]``: the eigenvalue's zero, linear between the
    ends, where both have one of opposite signs; else the midpoint."""
    mu_lo, mu_hi = eig.get(lo, (None,))[0], eig.get(hi, (None,))[0]
    if mu_lo is not None and mu_hi is not None and mu_lo > 0 > mu_hi:
        return lo + mu_lo / (mu_lo - mu_hi) * (hi - lo)
    return 0.5 * (lo + hi)


def judge_path(
    backend: Any,
    model: VoxelModel,
    alpha: float,
    rel_tol: float = FAILURE_TOL,
    ramp: tuple[float, ...] = RAMP,
    start_mode: np.ndarray | None = None,
    margin: float = 1.0,
    newton: bool = True,
    parent: ParentPath | None = None,
    predict: bool = False,
) -> PathVerdict:
    """Load ``model`` from zero to ``alpha`` and tell whether it carries it (see the module text).

    docs/optimize.md, "Finite deformation: every design judged on its loading path": the short
    ramp where the parent's path was straight ("The fast judgement"), else the ramp from the
    linear response up the ``ramp`` fractions of ``alpha`` (and the margin), each rung from the
    one below, every state judged by the failure criteria (:mod:`optimize.criteria`), and a
    failure narrowed between the last stable and the first failed load.  A solve that diverges
    counts as not converged.

    Parameters
    ----------
    backend : Backend
        A finite-deformation backend with a tangent (``hmps``, ``fem-tl``).
    model : VoxelModel
    alpha : float
        The design load factor.
    rel_tol : float
        Relative width to which a failure load factor is narrowed.
    ramp : tuple of float
        Load fractions of the ramp, increasing, the last 1.
    start_mode : ndarray, shape (nx+1, ny+1, nz+1, 3), optional
        A starting vector for the eigenvalues, as a node-grid field (e.g. the previous
        design's :attr:`PathVerdict.mode_grid`).
    margin : float
        Required margin (>= 1): the design is *stable* only if it is stable up to
        ``margin x alpha`` (one more ramp point, where the eigenvalue test is made); the
        state returned is still the one at ``alpha``.  A design that fails between ``alpha``
        and ``margin x alpha`` is reported failed, with its failure factor above ``alpha``.
    newton : bool
        HMPS: ramp with Newton-Krylov (:func:`ramp_solver`; default) or, False, with the
        backend's own relaxation (FIRE, the judgement's first relaxation, for comparison).
    parent : ParentPath, optional
        The path of the design judged before (:attr:`PathVerdict.path`; ignored at another
        load): where it was straight, this design is first judged by the short ramp
        (:data:`SHORT_RAMP`), else (with :data:`PARENT_START`) each ramp point is solved from
        its state at the same load first; any test that does not pass with room to spare
        falls back to the full judgement.  None: the full judgement, every point from the one
        below.
    predict : bool
        Start each static solve above the first rung from the tangent predictor of the
        stable state below (:data:`PREDICTOR`; the fast judgement), not from that state.

    Returns
    -------
    PathVerdict
    """
    increasing = all(x < y for x, y in zip((0.0,) + tuple(ramp), ramp))
    if not (len(ramp) >= 1 and ramp[-1] == 1.0 and increasing):
        raise ValueError(
            f"the stability ramp must be increasing fractions in (0, 1] ending with 1, got {ramp!r}"
        )
    if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 1.0):
        raise ValueError(f"the required stability margin must be a number >= 1, got {margin!r}")
    loads = [f * alpha for f in ramp] + ([margin * alpha] if margin > 1.0 else [])
    j = _Judgement(
        backend, model, alpha, rel_tol, loads, margin, newton, predict, ramp[0], parent, start_mode
    )
    if SHORT_RAMP and j.lend is not None and j.lend.straight and alpha in j.lend.states:
        v = _short_ramp(j)
        if v is not None:
            return v
    kind, failed_at = _ramp(j)
    if not kind:  # the state at alpha (the last is at margin x alpha)
        at_design = next(g.state for g in j.rungs[2:] if g.load == alpha)
        return j.verdict(True, "stable", None, None, at_design, j.top)
    return _narrow(j, kind, failed_at)


# -- snap-through factor by a fine ramp (certificates, validation) -------------------------------
@dataclass
class SnapResult:
    """HMPS snap-through factor and the ramp that found it."""

    factor: float | None  # midpoint of the final bracket, None if no snap up to max_factor
    bracket: tuple[float, float] | None
    # (load factor, load-point displacement) of stable states
    curve: list[tuple[float, float]] = field(default_factory=list)
    solves: int = 0
    # load-point displacement jump of the confirming solve / that of the last stable state
    # (inf: no convergence)
    jump: float | None = None


class _SnapRamp:
    """The snap ramp of :func:`hmps_snap_factor` while it runs: its rungs (the stable states,
    zero first), the solves spent, the last jump and the last tangent rate."""

    def __init__(
        self, model: VoxelModel, backend: Any, reference: VoxelModel, rel_tol: float
    ) -> None:
        self.model, self.backend, self.ref, self.rel_tol = model, backend, reference, rel_tol
        self.rungs = [Rung(0.0, 0.0, math.nan, None, None)]
        self.solves = 0
        self.jump = 0.0
        # the tangent rates of the hidden-snap test, where the backend has a tangent
        has_tangent = isinstance(backend, (TangentProducts, AssembledTangent))
        self.tangent = TangentModes(model, backend) if has_tangent else None
        # a stand-in model (tests) has no voxels to invert
        self.voxels = isinstance(model, VoxelModel)
        self.rate = math.nan
        # HMPS: Newton-Krylov, FIRE where it meets negative curvature
        self.extra = ramp_solver(backend)

    @property
    def last(self) -> Rung:
        """The highest stable rung."""
        return self.rungs[-1]

    def is_snap(self, a: float, r: Response | None) -> bool:
        """Whether the state ``r`` at ``a`` snapped from the last stable one: no convergence, a
        jump (:func:`snapped`), an inverted voxel (:func:`inverted`) or, where the backend has a
        tangent, a step that may hide a limit (:func:`hidden_snap`; the rate kept as
        :attr:`rate`)."""
        if r is None or not r.converged:
            self.jump = float("inf")
            return True
        d = load_point(self.ref, r)
        d1 = self.last.displacement
        self.jump = (d - d1) / max(abs(d1), 1e-30)
        log.debug(
            "load %.6g: displacement %.6g (jump %.3g of the last stable one)", a, d, self.jump
        )
        if snapped(curve_of(self.rungs), a, d) or (self.voxels and inverted(self.model, r.u)):
            return True
        if self.tangent is None or len(self.rungs) < 2:
            return False
        self.rate = self.tangent.rate(r.u, reference=self.ref)
        # a step that may hide a limit is bracketed like a snap; the confirming step, no wider
        # than rel_tol, is a snap only if it still jumps (SNAP)
        return bool(hidden_snap(self.last.load, d1, self.last.rate, a, d, self.rate, self.rel_tol))

    def solve(self, a: float) -> Response | None:
        """A static solve at ``a`` from the last stable state; None if it diverged."""
        self.solves += 1
        last = self.last
        initial = last.state
        if PREDICTOR and last.start is not None and a > last.load:
            # the tangent predictor of the last stable state: Newton's first step from it (the
            # load increment times K_t^-1 q), known from its rate (only a voxel model has one)
            initial = (
                _predicted(self.model, self.tangent.dofs, initial.u, last.load, a, last.start)
                or initial
            )
        try:
            return self.backend.solve(self.model, load_factor=a, initial=initial, **self.extra)
        except (RuntimeError, FloatingPointError) as exc:  # a divergence: no equilibrium near
            log.info("the solve at %.6g x diverged: %s", a, exc)
            return None

    def stable(self, a: float, r: Response, rate: float) -> None:
        """Push the stable state ``r`` at ``a`` with its tangent rate (and its ``K_t^-1 q``: the
        one of :meth:`is_snap`'s rate, which was of ``r``; the probe has none)."""
        has_rate = self.tangent is not None and len(self.rungs) >= 2
        vector = self.tangent.rate_vector if has_rate else None
        self.rungs.append(Rung(a, load_point(self.ref, r), rate, vector, r))

    def bisect(self, lo: float, hi: float) -> tuple[float, float]:
        """Bisect the bracket ``[lo, hi]`` (``lo`` the last stable rung) to :attr:`rel_tol`."""
        while (hi - lo) / lo > self.rel_tol:
            mid = math.sqrt(lo * hi)
            r = self.solve(mid)
            if self.is_snap(mid, r):
                hi = mid
            else:
                lo = mid
                self.stable(mid, r, self.rate)
        return lo, hi


def hmps_snap_factor(
    model: VoxelModel,
    start: float,
    max_factor: float,
    growth: float = 1.1,
    rel_tol: float = 0.01,
    backend: Any = None,
    reference: VoxelModel | None = None,
) -> SnapResult:
    """Ramp the load by ``growth`` from ``start`` until a snap, then bisect the bracket to
    ``rel_tol``.

    A snap is a jump (:func:`snapped`), an inverted voxel (:func:`min_jacobian`) or, where the
    backend has a tangent, a step that may hide a limit (:func:`hidden_snap`): it is bracketed
    and bisected like one, and the confirming step (no wider than ``rel_tol``, from the last
    stable state) decides.

    Parameters
    ----------
    model : VoxelModel
    start, max_factor : float
        First and largest load factors of the ramp.
    growth : float
        Ratio between ramp steps (10 %).
    rel_tol : float
        Relative width of the final bracket (1 %).
    backend : HMPSBackend, optional
        Default: residual tolerance 1e-5, which fixes the load-point displacement to ~1e-4
        of itself: ample to tell a snap (a jump of JUMP = 5x the extrapolated increment) from
        the stable branch; 1e-6 made the full-size beam's ramp to 2e5x take over 30 min.
    reference : VoxelModel, optional
        The model whose loads define the load-point displacement (default ``model``): the
        perfect model when ``model`` is its imperfect version.
    """
    if backend is None:
        from hmps import HMPSBackend

        backend = HMPSBackend(tol=1e-5, max_steps=200_000)
    ref = model if reference is None else reference
    ramp = _SnapRamp(model, backend, ref, rel_tol)
    # a probe in the linear range gives the first slope, so even the first ramp load is judged
    r = ramp.solve(0.01 * start)
    if r is None or not r.converged:
        raise StabilityError(
            f"the solve at {0.01 * start:g}x (the linear probe of the snap ramp) did not converge"
        )
    # linear: the rate is the secant
    ramp.stable(0.01 * start, r, load_point(ref, r) / (0.01 * start))
    a = start
    while a <= max_factor:
        r = ramp.solve(a)
        if not ramp.is_snap(a, r):
            ramp.stable(a, r, ramp.rate)
            if a >= max_factor:
                break
            # the last step lands on max_factor: "no snap up to" it holds
            a = min(a * growth, max_factor)
            continue
        lo, hi = ramp.bisect(ramp.last.load, a)
        # confirm from the state 1 % below: a ramp step across a kink of the path (a stable
        # bifurcation) can look like a jump that a small step does not repeat
        r = ramp.solve(hi)
        if ramp.is_snap(hi, r):
            return SnapResult(
                0.5 * (lo + hi), (lo, hi), curve_of(ramp.rungs)[1:], ramp.solves, ramp.jump
            )
        ramp.stable(hi, r, ramp.rate)
        if hi >= max_factor:
            break
        a = min(hi * growth, max_factor)
    return SnapResult(None, None, curve_of(ramp.rungs)[1:], ramp.solves)
