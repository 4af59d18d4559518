"""The failure criteria of a loading path: snap, hidden snap, inversion, bifurcation.

Each test is the one docs/optimize.md, "Finite deformation: every design judged on its loading
path", states: **a snap** (its point 2, docs/formulation.md §5's jump and softening tests:
:func:`snapped`), **a snap that the step hides** (point 2, the tangent rates at a step's ends:
:func:`hidden_snap`), **an inverted voxel** (point 3: :func:`inverted`), **a bifurcation**
(point 4, a negative lowest eigenvalue of the tangent: :func:`bifurcated`) and the Newton
solve that left the stable path (point 1, negative curvature met three times:
:func:`non_convex`).  They read a path as (load factor, load-point displacement) pairs and a
state as a :class:`voxel.response.Response`; the ramp that asks them is
:func:`optimize.stability.judge_path`.
"""

from __future__ import annotations

import math

import numpy as np

from voxel.model import VoxelModel
from voxel.response import Response

from numerics.corners import min_jacobian

#: A load-point displacement increment this many times the extrapolated one is a snap: the
#: stable branch near a limit softens by a factor of a few at most within one ramp step of
#: 10 %, while a snap multiplies the displacement by far more (measured on the arch: 8-20x).
JUMP = 5.0
#: ... and a snap lands on a remote branch: the jump must also exceed this fraction of the
#: load-point displacement.  A kink of the path (a stable bifurcation: the quarter-size
#: clamped-beam design's branch is ~5x softer) moves it ~5 % in a 1 % load step; a snap
#: moves it further (measured: arches 2.2x and 3.1x itself, the top-loaded beam design 27x,
#: the 3D block design 0.12 onto a plateau; ``SnapResult.jump`` reports each).
REMOTE = 0.1
#: ... or a step whose secant stiffness (load factor over load-point displacement) is below
#: this fraction of the initial one (the linear probe's) is a snap: the structure has lost its
#: stiffness, at a limit point or onto a plateau.  Measured (secant / initial): the 3D 10 000x
#: corner-block design softens gradually (0.18 and 0.17 on the ramp steps to 14 421x and
#: 15 863x), so the steps across its limit never reached 5x the extrapolated increment (the
#: ramp of the jump test alone crept on to 42 mm at 19 700x); the stable states below 0.05
#: (arches 0.026-0.047, block 0.028-0.041) all lie within 1 % of the snap load and move under
#: REMOTE; the quarter-size clamped-beam design's stable post-bifurcation branch is 0.18.
SOFT = 0.05
#: A ramp step whose secant (load-point displacement over load factor) exceeds this many times
#: the tangent rate at both of its ends hides something (see :func:`hidden_snap`): it is halved.
#: On a smooth path the secant equals the rate somewhere inside (the mean-value theorem), so a
#: secant above the rate at both ends needs a rate that peaks inside the step: a near-limit or a
#: limit stepped over.  Measured (HMPS, full beam): smooth steps 0.90-0.99 (the small design to
#: 4 080x; the 1.6x design up to 0.9 of its load, one step spanning a near-limit included);
#: steps across the 1.6x design's limit at 0.98 of its load, landing on a stable branch 1.0 mm
#: further: 1.23 (0.5-1.0 of the load), 1.83 (0.8-1.0), 2.02, 3.21 as they are halved.
HUMP = 1.1
#: ... and a step no wider than the failure tolerance whose secant still exceeds this many
#: times the larger end rate is a snap: a jump of the path, not a steep stretch.  Measured on
#: the same design in 1 % steps: across its limit (6 725x, a 1.04 mm jump) 7x, so >= 3.5 for
#: any 2 % step across it; across its near-limit at 6 040x (the lowest tangent eigenvalue down
#: to 0.003 and back up, the path continuous) 1.6 at most (1 % and 0.15 % steps).
SNAP = 2.5


def load_point(model: VoxelModel, r: Response | np.ndarray) -> float:
    """Load-weighted displacement along the loads, ``q . u / sum |q|`` [m] (``r``: a response
    or a node-grid displacement field)."""
    u = getattr(r, "u", r)  # a response (or any object with .u), or the field itself
    return float((model.loads * u).sum() / np.abs(model.loads).sum())


def snapped(curve: list[tuple[float, float]], a: float, d: float) -> bool:
    """Whether the load-point displacement ``d`` at load factor ``a`` left the path ``curve``.

    docs/optimize.md, the judgement's point 2 (docs/formulation.md §5's tests).  ``curve`` holds
    (load factor, displacement) of stable states, ``(0, 0)`` first, then the linear probe: a
    jump beyond :data:`JUMP` times the extrapolated increment, or a secant stiffness below
    :data:`SOFT` of the probe's, by more than :data:`REMOTE` of the displacement, is a snap.
    """
    if not math.isfinite(d):
        return True
    (a1, d1), (a0, d0) = curve[-1], curve[-2]
    predicted = (d1 - d0) / (a1 - a0) * (a - a1)
    # no reference stiffness: the soft test is off
    initial = curve[1][0] / curve[1][1] if len(curve) > 1 and curve[1][1] > 0 else 0.0
    jumped = d - d1 > JUMP * max(predicted, 1e-12 * abs(d1) + 1e-30)
    soft = d > d1 and (a - a1) < SOFT * initial * (d - d1)
    return bool((jumped or soft) and d - d1 > REMOTE * abs(d1))


def hidden_snap(
    a1: float, d1: float, s1: float, a2: float, d2: float, s2: float, rel_tol: float
) -> str:
    """Whether the path between two stable states may cross a limit that load control stepped over.

    docs/optimize.md, the judgement's point 2, "a snap that the step hides".  ``(a, d, s)``:
    load factor, load-point displacement [m] and tangent rate
    (:meth:`optimize.tangent.TangentModes.rate`) at each end.  A snap onto a stable branch
    close beyond it leaves both end states stable and a jump too small for :func:`snapped`; but
    the secant of the step then exceeds the tangent rate at both ends, which on a smooth path
    it cannot by much.

    Returns
    -------
    str
        ``""``: the step is smooth; ``"refine"``: its secant exceeds :data:`HUMP` x both end
        rates (or a rate is not known) and the step is wider than ``rel_tol``: halve it;
        ``"limit"``: a step no wider than ``rel_tol`` whose secant exceeds :data:`SNAP` x both.
    """
    secant = (d2 - d1) / (a2 - a1)
    if math.isfinite(s1) and math.isfinite(s2) and secant <= HUMP * max(s1, s2):
        return ""
    if (a2 - a1) / a1 > rel_tol:
        return "refine"
    known = math.isfinite(s1) and math.isfinite(s2)
    return "limit" if not known or secant > SNAP * max(s1, s2) else ""


def inverted(model: VoxelModel, u: np.ndarray) -> bool:
    """Whether some solid voxel of ``model`` is turned inside out by the node-grid displacement
    ``u`` [m] (``det F <= 0`` at a corner, :func:`numerics.corners.min_jacobian`): no admissible
    equilibrium, however small its residual (docs/optimize.md, the judgement's point 3)."""
    return min_jacobian(model, u) <= 0.0


def bifurcated(lowest_eigenvalue: float) -> bool:
    """Whether a state past a bifurcation: the lowest eigenvalue of its tangent stiffness (in
    the pencil of :meth:`optimize.tangent.TangentModes.lowest`) is negative (docs/optimize.md,
    the judgement's point 4)."""
    return lowest_eigenvalue < 0.0


def non_convex(r: Response | None) -> bool:
    """Whether a Newton solve from the last stable state met negative curvature
    (:data:`hmps.newton.MAX_NEGATIVE` times) and stopped: the energy ahead is not convex, the
    step is halved and one no wider than the failure tolerance is a limit (docs/optimize.md,
    the judgement's point 1)."""
    return r is not None and not r.converged and r.info.get("criterion") == "negative-curvature"
