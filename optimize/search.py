"""The CA-IESO search as a state and one step (docs/formulation.md §4), with no I/O.

:class:`SearchState` is everything a run carries from one step to the next; its checkpoint
(:func:`checkpoint_parts`, :func:`state_from_checkpoint`) is generated from its fields, so a
new field is checkpointed by declaring it.  :func:`step` is one step of the paper's §4:

1. *analyse* the design (the ``analysis`` passed in: the equilibrium, and in a judged run the
   verdict on its loading path);
2. *record* it: a design at the target volume is kept with its compliance, the best chosen
   among them;
3. *rank*: element energies (the stability rule: plus ``eta`` times the buckling mode's),
   the r_b filter, mirror-orbit averages (and the optional history average);
4. *remove or add*: above the target, IESO removes ``ceil(lambda N)`` design voxels of lowest
   sensitivity; at the target, CA adds ``ceil(lambda_CA N_L)`` void design voxels of highest
   sensitivity next to the structure; a judged run's stability rule
   (:func:`optimize.rules.stability_update`) grows failing designs instead; parts no support
   holds are removed, and a removal that would cut a load off is refused.

The run around it (:class:`optimize.driver.CAIESO`) writes the run folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from voxel.config import OptimizerConfig
from voxel.model import DESIGN, VoxelModel
from voxel.response import Response
from voxel.topology import parts

from . import rules
from .stability import ParentPath

log = logging.getLogger(__name__)

#: A run that has not come back to the target this many steps after its CA-IESO budget stops
#: (with lambda >= lambda_CA one removal step returns to the target; this only guards a loop).
MAX_EXTRA_STEPS = 100
#: A run that has not reached the target in this many steps stops (IESO at lambda = 0.01 from
#: the full domain to V_r = 0.05 takes 299; the stability rule's growth may add some).
MAX_IESO_STEPS = 2000
#: The checkpoint arrays of the last judgement's path (what it lends the next design's,
#: judgement = "fast").
PATH_PREFIX = "path_"

#: How a field is checkpointed (its metadata ``store``): ``json`` in the JSON state under its
#: name, ``mask`` / ``values`` as a bool / float array under its name, ``response`` as the
#: checkpoint's response, ``path`` as the :data:`PATH_PREFIX` arrays, ``none`` not at all
#: (a value that lives within one step).
STORES = ("json", "mask", "values", "response", "path", "none")


def _kept(
    default: Any = None,
    *,
    store: str = "json",
    run: bool = False,
    factory: Callable[[], Any] | None = None,
) -> Any:
    """A :class:`SearchState` field: how it is checkpointed (:data:`STORES`) and whether it
    belongs to the run (kept through the second start) rather than to the search."""
    meta = {"store": store, "run": run}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def _times() -> dict[str, float]:
    return {"analysis": 0.0, "update": 0.0, "output": 0.0}


@dataclass
class SearchState:
    """Everything a CA-IESO run carries from one step to the next.

    The ``run`` fields go on through the stability rule's second start; the others are the
    search's, which the second start begins afresh (:func:`restarted`).  Voxel arrays are
    (nx, ny, nz); node arrays (nx+1, ny+1, nz+1, 3).
    """

    solid: np.ndarray = _kept(store="mask")  # the design to analyse next, bool
    # -- the run's
    step: int = _kept(0, run=True)  # analyses done
    targets: list[dict[str, Any]] = _kept(store="json", run=True, factory=list)  # designs at V_r
    best: dict[str, Any] | None = _kept(None, run=True)  # {"step", "compliance"} of the best
    # seconds of analysis (a judged run's: its judgement), update and output
    times: dict[str, float] = _kept(store="json", run=True, factory=_times)
    second_from: int | None = _kept(None, run=True)  # the step the second start began at
    first_stop: str = _kept("", run=True)  # why the first start's search ended
    # -- the search's
    reached_target: bool = _kept(False)
    steps_after_target: int = _kept(0)
    prev_filtered: np.ndarray | None = _kept(store="values")  # the last sensitivity
    response: Response | None = _kept(store="response")  # the last equilibrium (the warm start)
    finished: bool = _kept(False)
    stop_reason: str = _kept("")
    eta: float = _kept(0.0)  # the buckling mode's weight in the sensitivity (stability rule)
    protected: np.ndarray | None = _kept(store="mask")  # voxels the last CA step added
    prev_mode: np.ndarray | None = _kept(store="values")  # the last lowest tangent mode (nodes)
    prev_path: ParentPath | None = _kept(store="path")  # what the last judgement lends the next
    mu_floor: float | None = _kept(None)  # lowest zero-load eigenvalue of the first judged design
    tabu: np.ndarray | None = _kept(store="mask")  # removals that made a stable design unstable
    stable_solid: np.ndarray | None = _kept(store="mask")  # the last stable design analysed ...
    stable_alpha: np.ndarray | None = _kept(store="values")  # ... and its sensitivity
    failed_removals: int = _kept(0)  # consecutive failed removal trials from the stable design
    trial: bool = _kept(False)  # the current design is a trial change of the stable design
    tried_adds: np.ndarray | None = _kept(store="mask")  # what the exchanges from it added
    min_stable: int | None = _kept(None)  # fewest solid voxels of a stable design so far
    exhausted: str = _kept("", store="none")  # why the stability rule has no change left to try


def restarted(state: SearchState, solid: np.ndarray) -> SearchState:
    """The state of a fresh search from ``solid`` that keeps ``state``'s run fields (the step
    count, the designs at the target, the best, the times, the second start)."""
    run = {f.name: getattr(state, f.name) for f in dataclasses.fields(state) if f.metadata["run"]}
    return SearchState(solid=solid, **run)


def checkpoint_parts(
    state: SearchState,
) -> tuple[dict[str, Any], Response | None, dict[str, np.ndarray | None]]:
    """The state as :func:`optimize.runfolder.save_checkpoint` takes it, field by field.

    Returns
    -------
    doc : dict
        The JSON fields by name.
    response : Response or None
        The last equilibrium.
    arrays : dict of ndarray
        The array fields by name (None: absent) and the parent path's :data:`PATH_PREFIX` ones.
    """
    doc: dict[str, Any] = {}
    response = None
    arrays: dict[str, np.ndarray | None] = {}
    for f in dataclasses.fields(state):
        value, store = getattr(state, f.name), f.metadata["store"]
        if store == "json":
            doc[f.name] = value
        elif store in ("mask", "values"):
            arrays[f.name] = value
        elif store == "response":
            response = value
        elif store == "path" and value is not None:
            arrays |= {f"{PATH_PREFIX}{k}": v for k, v in value.arrays().items()}
    return doc, response, arrays


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def state_from_checkpoint(
    doc: dict[str, Any], response: Response | None, arrays: dict[str, np.ndarray]
) -> SearchState:
    """The inverse of :func:`checkpoint_parts` (a checked checkpoint:
    :func:`optimize.runfolder.check_state`); a field the checkpoint lacks (one written before
    the field existed) takes its default.  Scalars take their default's type (bool, int,
    float); masks are read as bool."""
    values: dict[str, Any] = {}
    for f in dataclasses.fields(SearchState):
        store, default = f.metadata["store"], _default(f)
        if store == "json":
            value = doc.get(f.name, default)
            kind = type(default)
            values[f.name] = kind(value) if kind in (bool, int, float) else value
        elif store == "mask":
            values[f.name] = arrays[f.name].astype(bool) if f.name in arrays else None
        elif store == "values":
            values[f.name] = arrays.get(f.name)
        elif store == "response":
            values[f.name] = response
        elif store == "path":
            path = {
                k[len(PATH_PREFIX) :]: v for k, v in arrays.items() if k.startswith(PATH_PREFIX)
            }
            values[f.name] = ParentPath.from_arrays(path) if path else None
    return SearchState(**values)


@dataclass(frozen=True)
class Setting:
    """What a step reads and never changes: the model, its orbits and load pads, the
    counts, the load factor, the optimiser's settings and whether designs are judged."""

    model: VoxelModel  # the start model (its kind, loads, symmetry; the design is the state's)
    orbits: np.ndarray  # rules.orbit_labels of the model, int64 (nx, ny, nz)
    loaded: np.ndarray  # rules.loaded_voxels of the model, bool (nx, ny, nz)
    n_design: int  # design voxels of the domain
    n_target: int  # design voxels at the target volume
    load_factor: float
    opt: OptimizerConfig
    judging: bool  # every design is judged on its loading path
    stability_rule: bool  # ... and updated by the stability rule


@dataclass(frozen=True)
class StepRecord:
    """What one step did (also a history row)."""

    step: int
    phase: str
    at_target: bool
    solid: int
    design_solid: int
    volume_ratio: float
    compliance: float
    strain_energy: float
    converged: bool
    solver_work: str
    analysis_s: float
    update_s: float
    output_s: float
    note: str
    stable: bool | None = None  # None: not judged (small deformation, or stability = "off")
    failure_load_factor: float | None = None
    # the load factor of the analysed state (the last stable one if the design fails)
    state_load_factor: float | None = None
    lowest_eigenvalue: float | None = None
    judge_solves: int = 0
    judge_s: float = 0.0

    def row(self) -> dict[str, Any]:
        """The history.csv row."""

        def num(x: float | None, fmt: str) -> str:
            return "" if x is None else format(x, fmt)

        judged = self.stable is not None
        return {
            "step": self.step,
            "phase": self.phase,
            "at_target": self.at_target,
            "solid": self.solid,
            "design_solid": self.design_solid,
            "volume_ratio": f"{self.volume_ratio:.6f}",
            "compliance_J": f"{self.compliance:.17g}",
            "strain_energy_J": f"{self.strain_energy:.17g}",
            "converged": self.converged,
            "solver_work": self.solver_work,
            "analysis_s": f"{self.analysis_s:.3f}",
            "update_s": f"{self.update_s:.3f}",
            "output_s": f"{self.output_s:.3f}",
            "stable": "" if self.stable is None else self.stable,
            "failure_load_factor": num(self.failure_load_factor, ".6g"),
            "state_load_factor": num(self.state_load_factor, ".6g"),
            "lowest_eigenvalue": num(self.lowest_eigenvalue, ".4g"),
            "judge_solves": self.judge_solves if judged else "",
            "judge_s": f"{self.judge_s:.3f}" if judged else "",
            "note": self.note,
        }


@dataclass(frozen=True)
class StepResult:
    """One step's outcome besides the new state: its record, and what the run writes of it."""

    record: StepRecord  # output_s 0: the run adds the time of its own output
    design: VoxelModel  # the analysed design
    response: Response  # its equilibrium (ranked by the backend's design energies)
    verdict: Any  # its path verdict (optimize.stability.PathVerdict), None when not judged
    stored: dict[str, Any] | None  # its entry in the designs at the target (None: above it)


#: ``analysis(design, state) -> (response, verdict)``: the equilibrium whose energies drive the
#: update and the path verdict (None when the run is not judged); no state changes.
Analysis = Callable[[VoxelModel, SearchState], tuple[Response, Any]]


def design_hash(solid: np.ndarray) -> str:
    """A short fingerprint of a solid mask (repeat detection)."""
    return hashlib.sha1(np.packbits(solid.ravel()).tobytes()).hexdigest()[:16]


def solver_work(r: Response) -> str:
    """A backend's effort in one word: HMPS steps or force passes, Newton iterations, or the
    linear solver."""
    if "krylov_iterations" in r.info:
        return f"{r.info['force_evaluations']} force passes"
    if "steps" in r.info:
        return f"{r.info['steps']} steps"
    if "newton_iterations" in r.info:
        return f"{r.info['newton_iterations']} newton"
    return str(r.info.get("solver", ""))


def design_file(step: int) -> str:
    """The run-folder path of the design of ``step`` at the target."""
    return f"designs/step_{step:04d}.npz"


def at_target(solid: np.ndarray, setting: Setting) -> bool:
    """No orbit of design voxels can be removed without going below the target."""
    kind = setting.model.kind
    above = int(np.count_nonzero(solid & (kind == DESIGN))) - setting.n_target
    smallest = rules.smallest_removable_orbit(solid, kind, setting.orbits)
    return above < max(smallest, 1)


def step(
    state: SearchState,
    analysis: Analysis,
    setting: Setting,
    clock: Callable[[], float] = time.perf_counter,
) -> tuple[SearchState, StepResult]:
    """One CA-IESO step: analyse, record, rank, remove or add (see the module's docstring).

    Parameters
    ----------
    state : SearchState
        The state before (not changed).
    analysis : Analysis
        The analysis of a design.
    setting : Setting
        The model and the optimiser's settings.
    clock : callable
        Seconds, for the record's analysis and update times.

    Returns
    -------
    state : SearchState
        The state after: the next design, the step count one up (its times not yet added).
    result : StepResult
        The record and what the run writes.
    """
    s = dataclasses.replace(state, targets=list(state.targets))
    m = setting.model.with_solid(s.solid)
    t0 = clock()
    r, v = analysis(m, s)
    t_analysis = clock() - t0
    if v is not None:
        if v.mode is not None:
            # the next design's eigensolve start: in the reference pencil
            # (optimize.tangent.EIG_PENCIL) the lowest mode is structural, and close to the next
            # design's
            s.prev_mode = v.mode_grid
        s.prev_path = v.path
    here = at_target(s.solid, setting)
    phase = "target" if here else ("ieso" if not s.reached_target else "ca-ieso")
    note = [] if r.converged else ["analysis did not converge"]
    if v is not None:
        note.append(v.summary())
    stored = _record_target(s, setting, m, r, v, note) if here else None
    t = clock()
    if not s.finished:
        before = s.solid
        s = dataclasses.replace(s, exhausted="")
        s, solid, change = update(s, setting, r, here, v)
        s.solid = solid
        note.append(change)
        s.finished, s.stop_reason = _stop(s, setting, before)
    if v is not None and v.modes is not None:
        v.modes.release()  # the judgement's solves' machinery goes with its step (the mode stays)
    t_update = clock() - t
    rec = StepRecord(
        step=s.step,
        phase=phase,
        at_target=here,
        solid=m.solid_count,
        design_solid=m.design_solid_count,
        volume_ratio=m.design_solid_count / setting.n_design,
        compliance=r.compliance,
        strain_energy=r.strain_energy,
        converged=r.converged,
        solver_work=solver_work(r) if v is None else f"{v.solves} solves",
        analysis_s=t_analysis,
        update_s=t_update,
        output_s=0.0,
        note="; ".join(note),
    )
    if v is not None:
        rec = dataclasses.replace(
            rec,
            stable=v.stable,
            failure_load_factor=v.failure_factor,
            state_load_factor=r.load_factor,
            lowest_eigenvalue=v.lowest_eigenvalue,
            judge_solves=v.solves,
            judge_s=v.seconds,
        )
    s.response = r
    s.step += 1
    return s, StepResult(record=rec, design=m, response=r, verdict=v, stored=stored)


def _stop(s: SearchState, setting: Setting, before: np.ndarray) -> tuple[bool, str]:
    """Whether the run ends after an update from ``before`` to ``s.solid``, and why (the
    later tests win)."""
    opt = setting.opt
    finished, reason = s.finished, s.stop_reason
    if s.exhausted:
        finished, reason = True, s.exhausted
    elif np.array_equal(before, s.solid):
        reason = "no design change is possible (every removal would cut a load off)"
        finished = True
    after_budget = s.reached_target and s.steps_after_target > opt.steps
    if setting.stability_rule and after_budget and not finished:
        # the stability rule may be above the target when the budget ends (growing, or
        # trying removals): the budget holds, the designs at the target were judged
        reason = f"{opt.steps} CA-IESO steps done (the last design above the target)"
        finished = True
    if s.reached_target and s.steps_after_target > opt.steps + MAX_EXTRA_STEPS:
        finished, reason = True, f"no return to the target within {MAX_EXTRA_STEPS} steps"
    if not s.reached_target and s.step >= MAX_IESO_STEPS:
        finished, reason = True, f"the target was not reached in {MAX_IESO_STEPS} steps"
    return finished, reason


def _record_target(
    s: SearchState, setting: Setting, m: VoxelModel, r: Response, v: Any, note: list[str]
) -> dict[str, Any]:
    """Keep a design at the target (in ``s``, changed): its entry, the best, the stop tests of
    a repeat and of the budget; returns the entry (the run writes the design's file)."""
    opt = setting.opt
    h = design_hash(s.solid)
    repeat = any(t["hash"] == h for t in s.targets)
    judged = {} if v is None else {"stable": v.stable, "failure_load_factor": v.failure_factor}
    entry = {
        "step": s.step,
        "hash": h,
        "compliance": r.compliance,
        "converged": r.converged,
        "file": design_file(s.step),
    } | judged
    s.targets.append(entry)
    eligible = r.converged and (v is None or v.stable)
    if eligible and (s.best is None or r.compliance < s.best["compliance"]):
        s.best = {"step": s.step, "compliance": r.compliance}
    first = not s.reached_target
    s.reached_target = True
    if repeat and opt.stop_on_repeat:
        s.finished, s.stop_reason = True, f"the design of step {s.step} repeats an earlier one"
    elif s.steps_after_target >= opt.steps and not (first and opt.steps > 0):
        s.finished = True
        done = f"{opt.steps} CA-IESO steps done" if opt.steps else "IESO reached the target"
        s.stop_reason = done
    if not eligible:
        why = "" if r.converged else " (not converged)"
        note.append(f"not eligible as best{why}")
    return entry


# -- the update -------------------------------------------------------------------------------
def zero_load_floor(v: Any) -> float:
    """The lowest eigenvalue of ``(K_t, K_0)`` at zero load of the design judged in ``v``:
    HMPS ~0.09 (its E_art-stiffened particle modes), FEM 1."""
    vals, _ = v.modes.lowest(np.zeros(v.modes.model.node_shape + (3,)), pencil="K0")
    log.info("lowest tangent eigenvalue at zero load: %.4g", float(vals[0]))
    return float(vals[0])


def ranked_energy(
    s: SearchState, setting: Setting, r: Response, v: Any
) -> tuple[SearchState, np.ndarray]:
    """The element values the filter smooths, (nx, ny, nz): strain energies, plus (stability
    rule) ``eta`` times the buckling mode's strain energy, each scaled to mean 1 over the
    solid; and the state with ``eta`` (and the zero-load eigenvalue floor, measured once)."""
    if not setting.stability_rule or v is None:
        return s, r.element_energy
    n = max(int(np.count_nonzero(s.solid)), 1)
    e = rules.scaled_energy(r.element_energy, n)
    floor = s.mu_floor
    if v.stable and v.lowest_eigenvalue is not None and floor is None:
        floor = zero_load_floor(v)  # computed once, on the start's first such design
    eta = rules.eta_next(s.eta, v.stable, v.lowest_eigenvalue, floor, setting.opt.stability_weight)
    s = dataclasses.replace(s, eta=eta, mu_floor=floor)
    return s, rules.with_mode(e, eta, v.mode_energy(), n)


def update(
    s: SearchState, setting: Setting, r: Response, here: bool, v: Any = None
) -> tuple[SearchState, np.ndarray, str]:
    """The design update after the analysis ``r`` (verdict ``v``) of ``s.solid``.

    Returns
    -------
    state : SearchState
        The state after (a copy; its ``solid`` not yet the new design).
    solid : ndarray of bool
        The next design.
    note : str
        What the update did.
    """
    opt = setting.opt
    s, energy = ranked_energy(s, setting, r, v)
    alpha = rules.sensitivity(energy, opt.filter_radius, setting.model.symmetry)
    if opt.history_average and s.prev_filtered is not None:
        alpha = 0.5 * (alpha + s.prev_filtered)
    s = dataclasses.replace(
        s, prev_filtered=alpha, steps_after_target=s.steps_after_target + int(s.reached_target)
    )
    n_add = int(np.ceil(opt.ca_rate * setting.n_target))
    kind, orbits = setting.model.kind, setting.orbits
    if setting.stability_rule and v is not None:
        moves = rules.Moves(
            kind=kind,
            orbits=orbits,
            n_add=n_add,
            remove=lambda base, a, keep, halvings: remove(setting, base, a, s.step, keep, halvings),
            clean=lambda solid, a, removed, base: clean(setting, solid, a, removed, base, s.step),
        )
        s, solid, note, why = rules.stability_update(
            s, s.solid, alpha, here, v.stable, moves, setting.load_factor
        )
        return dataclasses.replace(s, exhausted=why or s.exhausted), solid, note
    if here:
        solid, added = rules.add_highest(alpha, s.solid, kind, n_add, orbits)
        return s, solid, f"CA added {added}"
    solid, note = remove(setting, s.solid, alpha, s.step)
    return s, solid, note


def remove(
    setting: Setting,
    base: np.ndarray,
    alpha: np.ndarray,
    step_no: int,
    keep: np.ndarray | None = None,
    halvings: int = 0,
) -> tuple[np.ndarray, str]:
    """IESO removal from ``base`` (never below the target, ``keep`` excepted), then the
    clean-up (:func:`clean`; ``step_no`` names the step in its warning).

    ``halvings``: remove ``2^-halvings`` of the usual count (at least one orbit): a retry
    after failed trials takes smaller steps."""
    kind, orbits, opt = setting.model.kind, setting.orbits, setting.opt
    n_now = int(np.count_nonzero(base & (kind == DESIGN)))
    n_rm = rules.removal_count(
        n_now, setting.n_target, opt.removal_rate, opt.removal_mode, setting.n_design
    )
    if halvings and n_rm > 0:
        least = int(rules.smallest_removable_orbit(base, kind, orbits)) or 1
        n_rm = min(max(n_rm >> halvings, least), n_now - setting.n_target)
    solid, removed = rules.remove_lowest(alpha, base, kind, n_rm, orbits, keep=keep)
    out, note = clean(setting, solid, alpha, removed, base, step_no)
    refused = keep
    while removed and np.array_equal(out, base):
        # every one of the lowest-ranked voxels is a bridge that carries a load (a thin 3D
        # cantilever near its target, whose averaged sensitivities keep ranking the same
        # bridges lowest): spare them this step and take the next-lowest instead of ending
        # the run with no change (the run used to stop there, above its target)
        refused = rules.union(refused, base & ~solid)
        solid, removed = rules.remove_lowest(alpha, base, kind, n_rm, orbits, keep=refused)
        out, note = clean(setting, solid, alpha, removed, base, step_no)
        note += "; the lowest-ranked voxels are all load bridges: the next-lowest removed"
    return out, note


def clean(
    setting: Setting,
    solid: np.ndarray,
    alpha: np.ndarray,
    removed: int,
    base: np.ndarray,
    step_no: int,
) -> tuple[np.ndarray, str]:
    """Remove unheld parts; refuse removals from ``base`` that would cut a load off (keep
    those voxels: :func:`keep_bridges`; ``step_no`` names the step in the warning)."""
    m = setting.model
    held = parts(m, solid).held_voxels()
    note = f"IESO removed {removed}"
    if not rules.loads_held(held, m.kind, setting.loaded):
        solid, kept = keep_bridges(setting, solid, alpha, base)
        held = parts(m, solid).held_voxels()
        note = (
            f"IESO removed {removed - kept}; refused {kept} removals that would disconnect a "
            "load from the supports (kept)"
        )
        log.warning(
            "step %d: %d voxel removals would disconnect a load from the supports; they are kept",
            step_no,
            kept,
        )
    islands = solid & ~held & (m.kind == DESIGN)
    if islands.any():
        solid = solid & ~islands
        note += f"; removed {int(islands.sum())} voxels no support holds"
    return solid, note


def keep_bridges(
    setting: Setting, proposed: np.ndarray, alpha: np.ndarray, base: np.ndarray
) -> tuple[np.ndarray, int]:
    """Redo a removal orbit by orbit (lowest sensitivity first), keeping each orbit whose
    removal would cut a load off.  The longest harmless prefix is found by bisection
    (removing more can only cut more), so a step costs O(bridges x log n) checks.

    Returns the design and the voxels kept."""
    m, orbits = setting.model, setting.orbits
    todo, _ = rules.orbits_in_order(alpha, base & ~proposed, orbits, descending=False)
    current = base.copy()
    kept = 0

    def ok(k: int) -> bool:
        trial = current & ~np.isin(orbits, todo[:k])
        return rules.loads_held(parts(m, trial).held_voxels(), m.kind, setting.loaded)

    while len(todo):
        lo, hi = 0, len(todo)  # the largest k with ok(k); ok(0) holds: current is connected
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if ok(mid):
                lo = mid
            else:
                hi = mid - 1
        current &= ~np.isin(orbits, todo[:lo])
        if lo == len(todo):
            break
        kept += int(np.count_nonzero(orbits == todo[lo]))  # a bridge: keep it
        todo = todo[lo + 1 :]
    return current, kept
