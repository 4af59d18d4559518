"""The CA-IESO loop (docs/formulation.md §4), over any :class:`voxel.backend.Backend`.

One *step* is one analysis followed by one design update:

1. analyse the current design (warm-started from the previous equilibrium); in a judged
   (finite-deformation) run, load it from zero and judge its stability instead
   (:func:`optimize.stability.judge_path`);
2. record it; a design at the target volume is stored with its compliance;
3. sensitivities: element energies, the r_b filter, mirror-orbit averages (and the optional
   history average);
4. update: above the target, IESO removes ``ceil(lambda N)`` design voxels of lowest
   sensitivity (the step that reaches the target removes only what it needs); at the
   target, CA adds ``ceil(lambda_CA N_L)`` void design voxels of highest sensitivity next to
   the structure, and removal brings the design back to the target;
5. clean up: parts no support holds are removed; a removal that would cut a load off the
   supports is refused (those voxels are kept, and the run says so).

The run stops ``steps`` analyses after the target is first reached (0: IESO alone), or when
a design at the target repeats.  The best design is the converged one of lowest compliance
among those at the target; in a judged run, among those stable at the design load (a design
analysed beyond its limit sits on a post-snap branch and its C gives no warning).  A judged
run updates by the stability rule (:meth:`CAIESO._stability_update`, docs/optimize.md).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from voxel import io, untrusted
from voxel.backend import Backend, DesignRanking, HeldState
from voxel.config import MAX_CONFIG_BYTES, Config, dumps
from voxel.model import DESIGN, VoxelModel
from voxel.response import Response
from voxel.topology import parts

from hmps import HMPSBackend

from . import pictures, rules, stops
from . import runfolder as rf
from .faults import RunFailure, solver_failure_types
from .stability import ParentPath, judge_path

log = logging.getLogger(__name__)

#: A run that has not come back to the target this many steps after its CA-IESO budget stops
#: (with lambda >= lambda_CA one removal step returns to the target; this only guards a loop).
MAX_EXTRA_STEPS = 100
#: A run that has not reached the target in this many steps stops (IESO at lambda = 0.01 from
#: the full domain to V_r = 0.05 takes 299; the stability rule's growth may add some).
MAX_IESO_STEPS = 2000


def _union(*masks: np.ndarray | None) -> np.ndarray | None:
    """The union of the masks that are not None (None if all are)."""
    present = [x for x in masks if x is not None]
    return np.logical_or.reduce(present) if present else None


def judged_run(config: Config) -> bool:
    """Whether a run judges each design on its loading path (``[optimizer] stability``)."""
    mode = config.optimizer.stability
    if mode == "auto":
        return config.solver.backend in FINITE_DEFORMATION and config.optimizer.steps > 0
    return mode == "on"


#: A stable design whose lowest tangent eigenvalue at the design load is below this fraction of
#: the zero-load one is near-critical: its lowest mode is a buckling mode, and the stability
#: rule keeps its weight (measured on the quarter beam at 1329x: the stable designs that one
#: removal made unstable had 5.6e-5 to 0.011 against the zero-load 0.089).
NEAR_CRITICAL = 0.5

#: ... and such a design's buckling-mode weight decays by this factor per stable analysis
#: (0.5 when it is far from critical), so compliance regains the lead slowly.
NEAR_CRITICAL_DECAY = 0.9
#: Removal trials from one stable design that may fail (each one's voxels become tabu) before
#: the rule moves material instead: CA adds to the stable design and removal starts afresh.
MAX_FAILED_REMOVALS = 3

#: The backends that solve finite deformation (and have a tangent stiffness).
FINITE_DEFORMATION = ("hmps", "fem-tl")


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
    state_load_factor: float | None = (
        None  # the load factor of the analysed state (the last stable one if the design fails)
    )
    lowest_eigenvalue: float | None = None
    judge_solves: int = 0
    judge_s: float = 0.0

    def row(self) -> dict[str, Any]:
        """The history.csv row."""

        def num(x: float | None, fmt: str) -> str:
            return "" if x is None else format(x, fmt)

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
            "judge_solves": self.judge_solves if self.stable is not None else "",
            "judge_s": f"{self.judge_s:.3f}" if self.stable is not None else "",
            "note": self.note,
        }


#: Checkpoint arrays of the backend's held state (:meth:`hmps.HMPSBackend.held_state`): a resumed
#: run solves as an uninterrupted one, to the bit.
HELD_PREFIX = "backend_"
#: The checkpoint arrays of the last judgement's path (what it lends the next design's, judgement =
#: "fast").
PATH_PREFIX = "path_"
#: What a resume may change in ``config.resolved.toml``: how each analysis is solved and how
#: long the run goes on.  Everything else (the model, the material, the backend, the load
#: factor, the optimiser's targets, rates and filter) defines the run and is checked.
RESUMABLE = (
    "[solver.hmps], [solver.fem], and [optimizer] steps, stop_on_repeat, second_start, certify, "
    "stop_unreached, time_budget_s, judgement "
    "and initial (read only when a run starts)"
)


def fixed_settings(config: Config) -> dict[str, str]:
    """The settings a resume may not change, per table, as text (see :data:`RESUMABLE`)."""
    opt = dataclasses.asdict(config.optimizer)
    for k in (
        "steps",
        "stop_on_repeat",
        "certify",
        "second_start",
        "initial",
        "stop_unreached",
        "time_budget_s",
        "judgement",
    ):
        opt.pop(k, None)
    # its canonical text (a box: the STL path absolute, whatever folder the config sits in)
    if config.problem.dumper is not None:
        model = "\n".join(config.problem.dumper(config.model.params))
    else:
        model = repr((config.model.problem, config.model.params))
    return {
        "[model]": model,
        "[material]": repr(config.material),
        "[solver] backend / load_factor": repr((config.solver.backend, config.solver.load_factor)),
        "[optimizer]": repr(sorted(opt.items())),
        # steps may change, but not across 0 when stability = "auto": that would switch judging
        "whether designs are judged (stability, steps > 0)": repr(judged_run(config)),
    }


def design_hash(solid: np.ndarray) -> str:
    """A short fingerprint of a solid mask (repeat detection)."""
    return hashlib.sha1(np.packbits(solid.ravel()).tobytes()).hexdigest()[:16]


def solver_work(r: Response) -> str:
    """A backend's effort in one word: HMPS steps or force passes, Newton iterations, or the linear
    solver."""
    if "krylov_iterations" in r.info:
        return f"{r.info['force_evaluations']} force passes"
    if "steps" in r.info:
        return f"{r.info['steps']} steps"
    if "newton_iterations" in r.info:
        return f"{r.info['newton_iterations']} newton"
    return str(r.info.get("solver", ""))


class CAIESO:
    """A CA-IESO run in a run folder.

    Parameters
    ----------
    config : Config
        The resolved configuration (model, solver, optimiser).
    backend : Backend
        The analysis backend.
    run_dir : path
        The run folder (see :mod:`optimize.runfolder`).
    initial_solid : ndarray of bool, optional
        Start from this design instead of the full domain (a two-stage run); None: the
        configuration's ``[optimizer] initial``, which the caller reads (:func:`start_solid`;
        ``run_in_folder`` and ``hmps-topopt run`` do), else the full domain.
    start_line : str, optional
        What the start is, for the report (:meth:`voxel.initial.Start.line`).
    on_step : callable, optional
        ``on_step(record)`` after every step (the CLI prints a line).
    """

    def __init__(
        self,
        config: Config,
        backend: Backend,
        run_dir: Path,
        initial_solid: np.ndarray | None = None,
        on_step: Callable[[StepRecord], None] | None = None,
        start_line: str = "",
    ) -> None:
        self.config = config
        self.start_line = start_line or ("" if initial_solid is None else "a given design")
        self._given = None if initial_solid is None else np.asarray(initial_solid, dtype=bool)
        self.opt = config.optimizer
        self.backend = backend
        self.run = Path(run_dir)
        self.on_step = on_step
        self.model = config.build_model()
        m = self.model
        if initial_solid is not None:
            self.model = m = m.with_solid(initial_solid | (m.kind == rules.FIXED_SOLID))
        self.n_design = m.design_count
        self.n_target = int(np.ceil(self.opt.volume_ratio * self.n_design - 1e-9))
        self.orbits = rules.orbit_labels(m.shape, m.symmetry)
        self.loaded = rules.loaded_voxels(m.loads)
        self.load_factor = config.solver.load_factor
        self.judging = judged_run(config)
        self.stability_rule = self.judging and self.opt.update_rule == "stability"
        self.series = io.PVDSeries(self.run / "fields" / "series.pvd")
        # the state (checkpointed)
        self.step = 0
        self.targets: list[dict[str, Any]] = []
        self.best: dict[str, Any] | None = None
        # a judged run's analysis is its judgement
        self.times = {
            "analysis": 0.0,
            "update": 0.0,
            "output": 0.0,
        }
        self._start_search(m.solid.copy())
        self.second_from: int | None = (
            None  # the step at which the second start began (stability rule), None before
        )
        self.first_stop = ""  # why the first start's search ended (the second start's reason)
        self.certificate = None  # the best design's certificate (finish)
        self.certificate_error = ""
        self.fixed = fixed_settings(config)  # what a resume must find unchanged (checkpointed)
        self.stop_requested: str | None = None  # set by a signal handler: stop after this step
        self.restored_from = ""  # the checkpoint file restore() read

    # -- state ------------------------------------------------------------------------------
    def _start_search(self, solid: np.ndarray) -> None:
        """The search's state at its start from ``solid`` (a new run, or the second start):
        everything but the step count, the designs at the target, the best and the times."""
        self.solid = solid
        self.reached_target = False
        self.steps_after_target = 0
        self.prev_filtered: np.ndarray | None = None
        self.response: Response | None = None
        self.finished = False
        self.stop_reason = ""
        self.eta = 0.0  # weight of the buckling mode's energy in the sensitivity (stability rule)
        self.protected: np.ndarray | None = (
            None  # voxels the last CA step added (kept through the next removal)
        )
        self.prev_mode: np.ndarray | None = (
            None  # the last judged lowest tangent mode (node grid), the next eigensolve's start
        )
        self.prev_path: ParentPath | None = (
            None  # what the last judgement lends the next (judgement = "fast")
        )
        self._mu_floor: float | None = None  # measured on the start's first judged design
        self.tabu: np.ndarray | None = (
            None  # voxels whose removal made a stable design unstable (stability rule)
        )
        self.stable_solid: np.ndarray | None = (
            None  # the last stable design analysed, and its sensitivity
        )
        self.stable_alpha: np.ndarray | None = None
        self.failed_removals = (
            0  # consecutive removal trials from the last stable design that failed
        )
        self.trial = False  # the current design is a trial change of the last stable design
        self.tried_adds: np.ndarray | None = (
            None  # voxels the exchanges from the last stable design added
        )
        self.min_stable: int | None = (
            # fewest solid voxels of a stable design so far (above the target, tabu lasts until it
            # falls)
            None
        )
        self.exhausted = ""  # why the stability rule has no change left to try (ends the run)

    def _state(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "reached_target": self.reached_target,
            "steps_after_target": self.steps_after_target,
            "targets": self.targets,
            "best": self.best,
            "finished": self.finished,
            "stop_reason": self.stop_reason,
            "history_rows": self.step,
            "pvd": self.series.entries,
            "times": self.times,
            "eta": self.eta,
            "mu_floor": self._mu_floor,
            "failed_removals": self.failed_removals,
            "trial": self.trial,
            "min_stable": self.min_stable,
            "fixed_config": self.fixed,
            "second_from": self.second_from,
            "first_stop": self.first_stop,
        }

    def checkpoint(self) -> None:
        """Save everything needed to continue (atomically)."""
        # what the backend carries to the next design
        held = self.backend.held_state() if isinstance(self.backend, HeldState) else {}
        rf.save_checkpoint(
            self.run / rf.CHECKPOINT,
            self._state(),
            self.response,
            {
                "solid": self.solid,
                "prev_filtered": self.prev_filtered,
                "protected": self.protected,
                "prev_mode": self.prev_mode,
                "tabu": self.tabu,
                "stable_solid": self.stable_solid,
                "stable_alpha": self.stable_alpha,
                "tried_adds": self.tried_adds,
            }
            | {f"{HELD_PREFIX}{k}": v for k, v in held.items()}
            | (
                {}
                if self.prev_path is None
                else {f"{PATH_PREFIX}{k}": v for k, v in self.prev_path.arrays().items()}
            ),
        )

    def restore(self) -> None:
        """Continue from the run folder's checkpoint (history rows after it are dropped)."""
        state, response, arrays = rf.load_checkpoint(self.run / rf.CHECKPOINT)
        self.restored_from = state.get("_source", rf.CHECKPOINT)
        damaged = self.run / rf.CHECKPOINT
        if self.restored_from != rf.CHECKPOINT and damaged.exists():
            # set aside, or the next checkpoint would keep it as the previous generation
            damaged.replace(self.run / rf.DAMAGED_NAME)
        if arrays["solid"].shape != self.model.shape:
            raise rf.RunFolderError(
                f"{self.run}: the checkpoint's design grid {arrays['solid'].shape} is not the "
                f"configuration's {self.model.shape}"
            )
        fixed = state.get("fixed_config")
        if fixed is not None:
            changed = [k for k in self.fixed if fixed.get(k) != self.fixed[k]]
            if changed:
                raise rf.RunFolderError(
                    f"{self.run}: config.resolved.toml changed {', '.join(changed)} since the run "
                    "started; a resume may change only "
                    f"{RESUMABLE}: put the rest back, or start a new run"
                )
        self.step = int(state["step"])
        self.reached_target = bool(state["reached_target"])
        self.steps_after_target = int(state["steps_after_target"])
        self.targets = state["targets"]
        self.best = state["best"]
        self.finished = bool(state["finished"])
        self.stop_reason = state["stop_reason"]
        self.times = state["times"]
        if "eta" not in state and self.judging and self.opt.stability == "auto":
            # a checkpoint written before runs were judged: finish it as it was started
            log.warning(
                "%s: the checkpoint predates the stability judgement; the run goes on unjudged",
                self.run,
            )
            self.judging = self.stability_rule = False
        self.eta = float(state.get("eta", 0.0))
        self._mu_floor = state.get("mu_floor")
        self.failed_removals = int(state.get("failed_removals", 0))
        self.trial = bool(state.get("trial", False))
        self.min_stable = state.get("min_stable")
        self.second_from = state.get("second_from")
        self.first_stop = state.get("first_stop", "")
        self.protected = arrays["protected"].astype(bool) if "protected" in arrays else None
        self.prev_mode = arrays.get("prev_mode")
        self.tabu = arrays["tabu"].astype(bool) if "tabu" in arrays else None
        self.stable_solid = (
            arrays["stable_solid"].astype(bool) if "stable_solid" in arrays else None
        )
        self.stable_alpha = arrays.get("stable_alpha")
        self.tried_adds = arrays["tried_adds"].astype(bool) if "tried_adds" in arrays else None
        self.series.entries = [tuple(e) for e in state["pvd"]]
        self.solid = arrays["solid"].astype(bool)
        self.prev_filtered = arrays.get("prev_filtered")
        self.response = response
        path = {k[len(PATH_PREFIX) :]: v for k, v in arrays.items() if k.startswith(PATH_PREFIX)}
        self.prev_path = ParentPath.from_arrays(path) if path else None
        held = {k[len(HELD_PREFIX) :]: v for k, v in arrays.items() if k.startswith(HELD_PREFIX)}
        if held and isinstance(self.backend, HeldState):
            self.backend.restore_held_state(self.model, held)
        rf.truncate_history(self.run / "history.csv", int(state["history_rows"]))
        log.info("resumed %s at step %d", self.run, self.step)

    def start(self, command: list[str]) -> None:
        """Write the configuration and metadata of a new run."""
        io.atomic_write_text(self.run / "config.resolved.toml", dumps(self.config))
        info = rf.meta(command) | {
            "target_design_voxels": self.n_target,
            "design_voxels": self.n_design,
            "backend": self.backend.name,
        }
        io.atomic_write_text(self.run / "meta.json", json.dumps(info, indent=1))
        if self.start_line:  # method 2: the start beside the result (report.md)
            io.save_design(self.run / "initial.npz", self.model, source=self.start_line)
            # what a resumed study compares (same_run)
            np.save(self.run / "initial_solid.npy", self._given)
            pictures.design_png(
                self.run / "initial.png", self.solid, None, f"start: {self.start_line}"[:110]
            )
        self.checkpoint()  # step 0: a run whose first analysis fails can be resumed too

    # -- the loop ---------------------------------------------------------------------------
    def at_target(self, solid: np.ndarray) -> bool:
        """No orbit of design voxels can be removed without going below the target."""
        above = int(np.count_nonzero(solid & (self.model.kind == DESIGN))) - self.n_target
        smallest = rules.smallest_removable_orbit(solid, self.model.kind, self.orbits)
        return above < max(smallest, 1)

    def run_to_end(self, stop_when: Callable[[CAIESO], str] | None = None) -> None:
        """Step until the run stops (or, after the step in progress, a signal asks it to:
        :attr:`stop_requested`; then the folder holds that step's checkpoint and no report).

        ``stop_when(run)``: asked after each step; a non-empty answer ends the run there, as
        its stop reason (e.g. a benchmark's shorter budget that a stable design already met),
        after the configuration's own ends (``[optimizer] time_budget_s``, ``stop_unreached``:
        :func:`optimize.stops.from_config`)."""
        stop_when = stops.from_config(self.opt, stop_when)
        while True:
            while not self.finished:
                self.advance()
                reason = (
                    stop_when(self)
                    if stop_when is not None and not self.finished and self.second_from is None
                    else ""
                )
                if reason:
                    self.finished, self.stop_reason = True, reason
                    self.checkpoint()
                # a step that ended the run still gets its report
                if self.stop_requested and not self.finished:
                    log.info(
                        "%s: stopped after step %d (%s)",
                        self.run,
                        self.step - 1,
                        self.stop_requested,
                    )
                    return
            if not self.begin_second_start():
                break
        self.finish()

    def begin_second_start(self) -> bool:
        """The stability rule's second start (``[optimizer] second_start``): a run that ended
        with no design at the target carrying the load goes on from
        :func:`optimize.rules.corridor_start`, with the rule's state reset and the same
        CA-IESO budget (``steps``); the step count, the designs at the target and the best
        go on.  Returns whether it began (not for the paper's rule, a second time, a run
        that has a best design, or a start that would not hold the load)."""
        if not (
            self.stability_rule
            and self.opt.second_start == "corridor"
            and self.second_from is None
            and self.best is None
        ):
            return False
        m = self.model
        start = rules.corridor_start(m.kind, m.loads, m.fixed, self.n_target, self.orbits)
        if not rules.loads_held(parts(m, start).held_voxels(), m.kind, self.loaded):
            log.warning(
                "%s: the corridor start does not join the load to the supports; no second start",
                self.run,
            )
            return False
        log.info(
            "%s: no design at the target carries %gx (%s); second start from the load-to-support "
            "corridors at step %d",
            self.run,
            self.load_factor,
            self.stop_reason,
            self.step,
        )
        self.first_stop, self.second_from = self.stop_reason, self.step
        # a fresh run from the corridors: the step count and the designs go on
        self._start_search(start)
        self.checkpoint()
        return True

    def analyse(self, m: VoxelModel):  # noqa: ANN201
        """The analysis of one design: the equilibrium whose energies drive the update, and
        the path verdict (None when the run is not judged)."""
        if not self.judging:
            return self._ranked(
                m, self.backend.solve(m, load_factor=self.load_factor, initial=self.response)
            ), None
        parent = self.prev_path if self.opt.judgement == "fast" else None
        v = judge_path(
            self.backend,
            m,
            self.load_factor,
            start_mode=self.prev_mode,
            margin=self.opt.stability_margin,
            parent=parent,
            predict=self.opt.judgement == "fast",
        )
        if v.mode is not None:
            # the next design's eigensolve start: in the reference pencil
            # (optimize.tangent.EIG_PENCIL)
            # the lowest mode is structural, and close to the next design's
            self.prev_mode = v.mode_grid
        self.prev_path = v.path
        return self._ranked(m, v.response), v

    def _ranked(self, m: VoxelModel, r):  # noqa: ANN001, ANN202
        """``r`` with the element values the backend ranks voxels by (its ``design_energies``,
        where it has one: HMPS's removal energies; otherwise the response's own)."""
        if not isinstance(self.backend, DesignRanking):
            return r
        e = self.backend.design_energies(m, r)
        return r if e is r.element_energy else dataclasses.replace(r, element_energy=e)

    def advance(self) -> StepRecord:
        """One step: analyse, record, update, checkpoint."""
        m = self.model.with_solid(self.solid)
        t0 = time.perf_counter()
        try:
            r, v = self.analyse(m)
        except solver_failure_types() as exc:
            # the checkpoint on disk is the one before this step; the history says what happened
            rf.append_history(
                self.run / "history.csv",
                {
                    "step": self.step,
                    "phase": "failed",
                    "solid": m.solid_count,
                    "design_solid": m.design_solid_count,
                    "volume_ratio": f"{m.design_solid_count / self.n_design:.6g}",
                    "converged": False,
                    "analysis_s": f"{time.perf_counter() - t0:.3f}",
                    "note": f"analysis FAILED: {type(exc).__name__}: {' '.join(str(exc).split())}",
                },
            )
            raise RunFailure(self.step, exc, self.run) from exc
        t_analysis = time.perf_counter() - t0
        at_target = self.at_target(self.solid)
        phase = "target" if at_target else ("ieso" if not self.reached_target else "ca-ieso")
        note = [] if r.converged else ["analysis did not converge"]
        if v is not None:
            note.append(v.summary())
        t_output = 0.0
        if at_target:
            t = time.perf_counter()
            self._store_target(m, r, note, v)
            t_output += time.perf_counter() - t
        t = time.perf_counter()
        if not self.finished:
            before = self.solid
            self.exhausted = ""
            self.solid, change = self._update(r, at_target, v)
            note.append(change)
            if self.exhausted:
                self.finished, self.stop_reason = True, self.exhausted
            elif np.array_equal(before, self.solid):
                self.finished, self.stop_reason = (
                    True,
                    "no design change is possible (every removal would cut a load off)",
                )
            if (
                self.stability_rule
                and self.reached_target
                and self.steps_after_target > self.opt.steps
                and not self.finished
            ):
                # the stability rule may be above the target when the budget ends (growing, or
                # trying removals): the budget holds, the designs at the target were judged
                self.finished, self.stop_reason = (
                    True,
                    f"{self.opt.steps} CA-IESO steps done (the last design above the target)",
                )
            if self.reached_target and self.steps_after_target > self.opt.steps + MAX_EXTRA_STEPS:
                self.finished, self.stop_reason = (
                    True,
                    f"no return to the target within {MAX_EXTRA_STEPS} steps",
                )
            if not self.reached_target and self.step >= MAX_IESO_STEPS:
                self.finished, self.stop_reason = (
                    True,
                    f"the target was not reached in {MAX_IESO_STEPS} steps",
                )
        t_update = time.perf_counter() - t
        t = time.perf_counter()
        rf.save_fields(self.run, self.step, m, r, self.series)
        t_output += time.perf_counter() - t
        rec = StepRecord(
            step=self.step,
            phase=phase,
            at_target=at_target,
            solid=m.solid_count,
            design_solid=m.design_solid_count,
            volume_ratio=m.design_solid_count / self.n_design,
            compliance=r.compliance,
            strain_energy=r.strain_energy,
            converged=r.converged,
            solver_work=solver_work(r) if v is None else f"{v.solves} solves",
            analysis_s=t_analysis,
            update_s=t_update,
            output_s=t_output,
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
        rf.append_history(self.run / "history.csv", rec.row())
        self.times["analysis"] += t_analysis
        self.times["update"] += t_update
        self.times["output"] += t_output
        self.response = r
        self.step += 1
        self.checkpoint()
        if self.on_step is not None:
            self.on_step(rec)
        return rec

    def _store_target(self, m: VoxelModel, r: Response, note: list[str], v=None) -> None:  # noqa: ANN001
        h = design_hash(self.solid)
        repeat = any(t["hash"] == h for t in self.targets)
        judged = {} if v is None else {"stable": v.stable, "failure_load_factor": v.failure_factor}
        path = io.save_design(
            self.run / "designs" / f"step_{self.step:04d}.npz",
            m,
            step=self.step,
            compliance=r.compliance,
            converged=r.converged,
            load_factor=self.load_factor,
            volume_ratio=m.design_solid_count / self.n_design,
            **judged,
        )
        title = f"step {self.step}: C = {r.compliance:.4g} J" + (
            ""
            if v is None
            else (" (stable)" if v.stable else f" (fails at {v.failure_factor:.4g}x)")
        )
        pictures.design_png(
            self.run / "snapshots" / f"step_{self.step:04d}.png", m.solid, r.element_energy, title
        )
        self.targets.append(
            {
                "step": self.step,
                "hash": h,
                "compliance": r.compliance,
                "converged": r.converged,
                "file": str(path.relative_to(self.run)),
            }
            | judged
        )
        eligible = r.converged and (v is None or v.stable)
        if eligible and (self.best is None or r.compliance < self.best["compliance"]):
            self.best = {"step": self.step, "compliance": r.compliance}
        first = not self.reached_target
        self.reached_target = True
        if repeat and self.opt.stop_on_repeat:
            self.finished, self.stop_reason = (
                True,
                f"the design of step {self.step} repeats an earlier one",
            )
        elif self.steps_after_target >= self.opt.steps and not (first and self.opt.steps > 0):
            self.finished, self.stop_reason = (
                True,
                f"{self.opt.steps} CA-IESO steps done"
                if self.opt.steps
                else "IESO reached the target",
            )
        if not eligible:
            note.append(
                "not eligible as best" if r.converged else "not eligible as best (not converged)"
            )

    def _energy(self, r: Response, v) -> np.ndarray:  # noqa: ANN001
        """The element values the filter smooths: strain energies, plus (stability rule)
        ``eta`` times the buckling mode's strain energy, each scaled to mean 1 over the solid."""
        if not self.stability_rule or v is None:
            return r.element_energy
        n = max(int(np.count_nonzero(self.solid)), 1)
        e = r.element_energy * (n / max(float(r.element_energy.sum()), 1e-300))
        if not v.stable:
            self.eta += self.opt.stability_weight
        elif v.lowest_eigenvalue is None or v.lowest_eigenvalue >= NEAR_CRITICAL * self.mu_floor(v):
            # far from critical: the lowest mode is no buckling mode, let compliance lead again
            self.eta *= 0.5
        else:
            self.eta *= NEAR_CRITICAL_DECAY
        phi = v.mode_energy()
        if phi is None or self.eta == 0.0:
            return e
        return e + self.eta * phi * n

    def mu_floor(self, v) -> float:  # noqa: ANN001
        """The lowest eigenvalue of ``(K_t, K_0)`` at zero load of the first judged design
        (computed once): HMPS ~0.09 (its E_art-stiffened particle modes), FEM 1."""
        if self._mu_floor is None:
            vals, _ = v.modes.lowest(np.zeros(v.modes.model.node_shape + (3,)), pencil="K0")
            self._mu_floor = float(vals[0])
            log.info("lowest tangent eigenvalue at zero load: %.4g", self._mu_floor)
        return self._mu_floor

    def _update(self, r: Response, at_target: bool, v=None) -> tuple[np.ndarray, str]:  # noqa: ANN001
        m = self.model
        kind = m.kind
        alpha = rules.sensitivity(self._energy(r, v), self.opt.filter_radius, m.symmetry)
        if self.opt.history_average and self.prev_filtered is not None:
            alpha = 0.5 * (alpha + self.prev_filtered)
        self.prev_filtered = alpha
        if self.reached_target:
            self.steps_after_target += 1
        n_add = int(np.ceil(self.opt.ca_rate * self.n_target))
        if self.stability_rule and v is not None:
            return self._stability_update(alpha, at_target, v.stable, n_add)
        if at_target:
            solid, added = rules.add_highest(alpha, self.solid, kind, n_add, self.orbits)
            return solid, f"CA added {added}"
        return self._remove(self.solid, alpha)

    def _remove(
        self, base: np.ndarray, alpha: np.ndarray, keep: np.ndarray | None = None, halvings: int = 0
    ) -> tuple[np.ndarray, str]:
        """IESO removal from ``base`` (never below the target, ``keep`` excepted), then the
        clean-up.

        ``halvings``: remove ``2^-halvings`` of the usual count (at least one orbit): a retry
        after failed trials takes smaller steps."""
        kind = self.model.kind
        n_now = int(np.count_nonzero(base & (kind == DESIGN)))
        n_rm = rules.removal_count(
            n_now, self.n_target, self.opt.removal_rate, self.opt.removal_mode, self.n_design
        )
        if halvings and n_rm > 0:
            n_rm = min(
                max(
                    n_rm >> halvings,
                    int(rules.smallest_removable_orbit(base, kind, self.orbits)) or 1,
                ),
                n_now - self.n_target,
            )
        solid, removed = rules.remove_lowest(alpha, base, kind, n_rm, self.orbits, keep=keep)
        out, note = self._clean(solid, alpha, removed, base)
        refused = keep
        while removed and np.array_equal(out, base):
            # every one of the lowest-ranked voxels is a bridge that carries a load (a thin 3D
            # cantilever near its target, whose averaged sensitivities keep ranking the same
            # bridges lowest): spare them this step and take the next-lowest instead of ending
            # the run with no change (the run used to stop there, above its target)
            refused = _union(refused, base & ~solid)
            solid, removed = rules.remove_lowest(alpha, base, kind, n_rm, self.orbits, keep=refused)
            out, note = self._clean(solid, alpha, removed, base)
            note += "; the lowest-ranked voxels are all load bridges: the next-lowest removed"
        return out, note

    def _stability_update(
        self, alpha: np.ndarray, at_target: bool, stable: bool, n_add: int
    ) -> tuple[np.ndarray, str]:
        """The stability rule's update (docs/optimize.md, "Finite deformation").

        * stable: this is now *the* stable design ``S`` (its sensitivity kept); at the target
          CA adds, above it IESO removes (sparing the voxels the last CA step added); either
          change is a *trial* of ``S``;
        * unstable, a trial of ``S``: the change broke it: back to ``S``, the voxels the trial
          removed become tabu (until a stable design at the target, or one smaller than any
          before), and the next-lowest ones are
          removed instead, half as many each retry; after :data:`MAX_FAILED_REMOVALS` failed trials
          in a row, an
          exchange (CA adds to ``S``, as many of the lowest are removed) moves material;
        * unstable before any stable design (the start design, or one CA growth has not yet
          made stable): CA adds, nothing is removed: the design grows until it is stable.

        After the first stable design the volume never rises above it: every trial is
        checked, and only a stable one is built on.
        """
        kind = self.model.kind
        if stable:
            # the tabu and tried exchanges are forgotten when the rule has made progress: at the
            # target, any new stable design; above it, only a stable design smaller than every
            # one before (measured, full beam with a pad at 1.6x: forgetting them at every new
            # stable design above the target cycled with period ~10 at 0.2016-0.2036 volume for
            # 50 steps, the same 44-voxel removal failing at 1.010x each time)
            n_solid = int(np.count_nonzero(self.solid))
            changed = self.stable_solid is None or not np.array_equal(self.stable_solid, self.solid)
            if changed and (at_target or self.min_stable is None or n_solid < self.min_stable):
                self.tabu, self.tried_adds = None, None
            self.min_stable = n_solid if self.min_stable is None else min(self.min_stable, n_solid)
            self.stable_solid, self.stable_alpha = self.solid.copy(), alpha
            self.failed_removals = 0
            self.trial = True
            if at_target:
                solid, added = rules.add_highest(alpha, self.solid, kind, n_add, self.orbits)
                self.protected = solid & ~self.solid
                return solid, f"CA added {added}"
            solid, note = self._remove(self.solid, alpha, self._keep())
            self.protected = None
            if np.array_equal(solid, self.solid):  # every removal is tabu or just added
                return self._exchange(self.solid, n_add)
            return solid, note
        base = self.stable_solid
        if self.trial and base is not None:
            culprit = base & ~self.solid
            if culprit.any():
                self.tabu = culprit if self.tabu is None else self.tabu | culprit
            self.failed_removals += 1
            if self.failed_removals < MAX_FAILED_REMOVALS:
                solid, note = self._remove(
                    base, self.stable_alpha, self._keep(), halvings=self.failed_removals
                )
                if np.any(base & ~solid):
                    return (
                        solid,
                        f"back to the last stable design, {int(culprit.sum())} voxels tabu; {note}",
                    )
            return self._exchange(base, n_add)
        solid, added = rules.add_highest(alpha, self.solid, kind, n_add, self.orbits)
        if added == 0:
            self.exhausted = (
                f"the design fails before the design load {self.load_factor:g}x and no void "
                "design voxel next to it is left to add"
            )
        self.protected = solid & ~self.solid
        self.trial = False
        return solid, f"CA added {added} (the design fails: it grows until it is stable)"

    def _exchange(self, base: np.ndarray, n_add: int) -> tuple[np.ndarray, str]:
        """Removals from the stable design ``base`` keep failing (or none is left): move
        material instead, CA adding voxels not tried before and removing as many."""
        kind = self.model.kind
        self.failed_removals = 0
        tried = self.tried_adds if self.tried_adds is not None else np.zeros_like(base)
        grown, added = rules.add_highest(
            self.stable_alpha, base, kind, n_add, self.orbits, exclude=tried
        )
        new = grown & ~base
        self.tried_adds = tried | new
        keep = _union(new, self.tabu)
        solid, removed = rules.remove_lowest(
            self.stable_alpha, grown, kind, added, self.orbits, keep=keep
        )
        solid, note = self._clean(solid, self.stable_alpha, removed, grown)
        if added == 0 or removed < added or np.array_equal(solid, base):
            self.exhausted = (
                "every change of the last stable design that the rule tries fails (no untried "
                "exchange is left)"
            )
            return base.copy(), "back to the last stable design: no untried change is left"
        return (
            solid,
            "back to the last stable design, whose removals keep failing: exchange, CA added "
            f"{added}, {note}",
        )

    def _keep(self) -> np.ndarray | None:
        """Voxels a removal must spare: the last CA step's and the tabu ones."""
        return _union(self.tabu, self.protected)

    def _clean(
        self, solid: np.ndarray, alpha: np.ndarray, removed: int, base: np.ndarray | None = None
    ) -> tuple[np.ndarray, str]:
        """Remove unheld parts; refuse removals from ``base`` (default: the current design) that
        would cut a load off (keep those voxels)."""
        m = self.model
        base = self.solid if base is None else base
        held = parts(m, solid).held_voxels()
        note = f"IESO removed {removed}"
        if not rules.loads_held(held, m.kind, self.loaded):
            solid, kept = self._keep_bridges(solid, alpha, base)
            held = parts(m, solid).held_voxels()
            note = (
                f"IESO removed {removed - kept}; refused {kept} removals that would disconnect a "
                "load from the supports (kept)"
            )
            log.warning(
                "step %d: %d voxel removals would disconnect a load from the supports; they are "
                "kept",
                self.step,
                kept,
            )
        islands = solid & ~held & (m.kind == DESIGN)
        if islands.any():
            solid = solid & ~islands
            note += f"; removed {int(islands.sum())} voxels no support holds"
        return solid, note

    def _keep_bridges(
        self, proposed: np.ndarray, alpha: np.ndarray, base: np.ndarray
    ) -> tuple[np.ndarray, int]:
        """Redo a removal orbit by orbit (lowest sensitivity first), keeping each orbit whose
        removal would cut a load off.  The longest harmless prefix is found by bisection
        (removing more can only cut more), so a step costs O(bridges x log n) checks."""
        m = self.model
        todo, _ = rules.orbits_in_order(alpha, base & ~proposed, self.orbits, descending=False)
        current = base.copy()
        kept = 0

        def ok(k: int) -> bool:
            trial = current & ~np.isin(self.orbits, todo[:k])
            return rules.loads_held(parts(m, trial).held_voxels(), m.kind, self.loaded)

        while len(todo):
            lo, hi = 0, len(todo)  # the largest k with ok(k); ok(0) holds: current is connected
            while lo < hi:
                mid = (lo + hi + 1) // 2
                if ok(mid):
                    lo = mid
                else:
                    hi = mid - 1
            current &= ~np.isin(self.orbits, todo[:lo])
            if lo == len(todo):
                break
            kept += int(np.count_nonzero(self.orbits == todo[lo]))  # a bridge: keep it
            todo = todo[lo + 1 :]
        return current, kept

    # -- the end ----------------------------------------------------------------------------
    def finish(self, certify: bool | None = None) -> None:
        """best.npz, best.stl, the pictures, the certificate of the best design (a judged run,
        ``[optimizer] certify``) and report.md."""
        rows = rf.read_history(self.run / "history.csv")
        pictures.history_png(
            self.run / "history.png", rows, self.best["step"] if self.best else None
        )
        self.certificate = None
        if self.best is not None:
            step = self.best["step"]
            d = io.load_design(self.run / "designs" / f"step_{step:04d}.npz", self.model)
            best = self.model.with_solid(d.solid)
            io.save_design(self.run / "best.npz", best, **d.meta)
            io.write_stl(self.run / "best.stl", best)
            pictures.design_png(
                self.run / "best.png",
                best.solid,
                None,
                f"best: step {step}, C = {self.best['compliance']:.5g} J",
            )
            if (self.judging and self.opt.certify) if certify is None else certify:
                self.certificate = self._certify(best, step)
        write_report(self, rows)

    def _certify(self, best: VoxelModel, step: int):  # noqa: ANN202
        """The best design's certificate: reused from ``certificate.json`` when it is this
        design's (a resumed finished run), else computed; a failure is logged and reported,
        never lost with the report."""
        from .certify import Certificate, certify

        name = f"best design (step {step})"
        saved = self.run / "certificate.json"
        try:
            old = Certificate.load(saved) if saved.exists() else None
        except (OSError, ValueError, TypeError, KeyError) as exc:
            log.warning("%s is unreadable (%s); certifying again", saved, exc)
            old = None
        if old is not None and old.design == name and old.load_factor == self.load_factor:
            return old
        hb = self.backend if isinstance(self.backend, HMPSBackend) else None
        try:
            return certify(best, self.load_factor, name=name, out=self.run, hmps=hb)
        except (ValueError, RuntimeError, ArithmeticError, np.linalg.LinAlgError) as exc:
            log.error("the certificate of the best design failed: %s", exc)
            self.certificate_error = str(exc)
            return None


def run_in_folder(
    config: Config,
    folder: Path,
    initial_solid: np.ndarray | None = None,
    command: list[str] | None = None,
    force: bool = True,
    resume: bool = False,
    stop_when: Callable[[CAIESO], str] | None = None,
    start_line: str = "",
) -> CAIESO:
    """Run CA-IESO to the end in a fresh run folder with the backend ``config`` asks for.

    ``force`` clears a non-empty folder (studies and benchmarks rerun into the same place).
    ``resume``: a folder holding a checkpoint of the same resolved configuration (and, for a
    two-stage run, the same initial design) continues from it instead (a finished run is
    only reloaded); anything else is rerun as without it.  ``stop_when``: see
    :meth:`CAIESO.run_to_end`.  Without ``initial_solid`` the run starts where the
    configuration's ``[optimizer] initial`` says (:func:`start_solid`); ``start_line`` names a
    given ``initial_solid`` in the report.

    The folder's lock (:func:`optimize.runfolder.locked`) is held throughout, as by
    ``hmps-topopt run`` / ``resume``: a second process on the same folder gets
    :class:`~optimize.runfolder.RunFolderError` instead of writing over the first one's
    checkpoints (measured without it, 2026-12-17: a study resumed a run that a prefill script
    was still running, and both appended steps 91-99 to one history).

    Raises
    ------
    RunFolderError
        Another process holds the folder.
    """
    from .registry import backend_from_config

    folder = Path(folder)
    line = start_line
    if initial_solid is None:
        initial_solid, line = start_solid(config)
    with rf.locked(folder):
        if resume and same_run(config, folder, initial_solid):
            opt = CAIESO(
                config,
                backend_from_config(config),
                folder,
                initial_solid=initial_solid,
                start_line=line,
            )
            opt.restore()
            opt.run_to_end(stop_when)
            return opt
        rf.prepare(folder, force)
        opt = CAIESO(
            config,
            backend_from_config(config),
            folder,
            initial_solid=initial_solid,
            start_line=line,
        )
        opt.start(command or ["optimize.driver.run_in_folder"])
        opt.run_to_end(stop_when)
        return opt


def start_solid(
    config: Config, model: VoxelModel | None = None, label: str = ""
) -> tuple[np.ndarray | None, str]:
    """The configuration's start (``[optimizer] initial``) read and checked, and its line for the
    report; ``(None, "")`` for the full domain (``label``: see
    :meth:`voxel.config.Config.read_start`).

    Raises
    ------
    ConfigError
        A start that cannot be read or does not fit the model (:func:`voxel.initial.check_start`).
    """
    model = config.build_model() if model is None else model
    start = config.read_start(model, label)
    if start is None:
        return None, ""
    return start.solid, start.line(model)


def same_run(config: Config, folder: Path, initial_solid: np.ndarray | None) -> bool:
    """The folder holds a checkpoint of this configuration and initial design."""
    try:
        if not (folder / rf.CHECKPOINT).exists() or _settings(
            folder / "config.resolved.toml"
        ) != _settings(dumps(config)):
            return False
        saved = folder / "initial_solid.npy"
        if initial_solid is None:
            return not saved.exists()
        return saved.exists() and np.array_equal(
            untrusted.read_npy(saved, "run's start", untrusted.Member("b", ndim=3)),
            np.asarray(initial_solid, dtype=bool),
        )
    except (OSError, untrusted.FileRefused):
        return False


def _settings(text: str | Path) -> list[str]:
    """A resolved configuration's lines without its comments: what defines the run, not where
    it was read from (``# resolved from SOURCE``; a study that resumed a run started by another
    script under another source name wiped it, 2026-12-16)."""
    if isinstance(text, Path):
        text = untrusted.read_text(text, "resolved configuration", MAX_CONFIG_BYTES)
    # ... and a configuration written before [optimizer] second_start existed reads as its
    # default: the runs differ only after the first start ends with no best, which a resume
    # then goes on from (docs/optimize.md)
    # (and [optimizer] initial, written since issue 24, reads as its default "full" when absent)
    # (and [optimizer] stop_unreached and time_budget_s, since 2026-12-17, as their defaults)
    return [
        line
        for line in text.splitlines()
        if not line.lstrip().startswith("#") and line.replace(" ", "") not in _NEW_DEFAULTS
    ]


#: Lines of keys added since run folders were first written, at their defaults (:func:`_settings`).
_NEW_DEFAULTS = (
    'second_start="corridor"',
    'initial="full"',
    "stop_unreached=false",
    "time_budget_s=0.0",
)


def _start_of(folder: Path) -> str:
    """The start a run folder records (``initial.npz``'s source), "" for a run from the full
    domain."""
    path = folder / "initial.npz"
    if not path.exists():
        return ""
    try:
        return str(io.load_design(path).meta.get("source", "a given design"))
    except ValueError:
        return "a given design (initial.npz unreadable)"


def write_report(run: CAIESO, rows: list[dict[str, str]]) -> None:
    """report.md: the run, its designs at the target, the best one, the time split."""
    cfg = run.config
    tot = sum(run.times.values()) or 1.0
    lines = [
        f"# CA-IESO run: {run.model.name}",
        "",
        f"- backend `{run.backend.name}` at load factor {cfg.solver.load_factor:g}; V_r = "
        f"{cfg.optimizer.volume_ratio:g} "
        f"({run.n_target} of {run.n_design} design voxels), lambda = "
        f"{cfg.optimizer.removal_rate:g}, lambda_CA = {cfg.optimizer.ca_rate:g}, "
        f"r_b = {cfg.optimizer.filter_radius:g}"
        f"{' with the history average' if cfg.optimizer.history_average else ''}, "
        f"CA-IESO steps = {cfg.optimizer.steps}",
        f"- {run.step} analyses; stopped: {run.stop_reason or 'not finished'}",
        f"- time: analysis {run.times['analysis']:.1f} s ({100 * run.times['analysis'] / tot:.0f} "
        f"%), update {run.times['update']:.1f} s "
        f"({100 * run.times['update'] / tot:.0f} %), output {run.times['output']:.1f} s "
        f"({100 * run.times['output'] / tot:.0f} %)",
        "",
        "![compliance history](history.png)",
        "",
    ]
    start = _start_of(run.run)
    if start:
        lines += [
            f"- start (`[optimizer] initial`, method 2): {start} (`initial.npz`, `initial.png`)",
            "",
        ]
    if run.second_from is not None:
        lines += [
            f"- second start: the search from the first start ended at step {run.second_from} "
            f"({run.first_stop}) with no design at the target "
            "carrying the load; the run went on from the load-to-support corridors (`[optimizer] "
            "second_start`, docs/optimize.md), "
            f"the same {cfg.optimizer.steps}-step budget",
            "",
        ]
    if run.judging:
        n_stable = sum(1 for t in run.targets if t.get("stable"))
        lines += [
            f"- stability: every design was loaded from zero to {cfg.solver.load_factor:g}x and "
            f"judged (update rule `{cfg.optimizer.update_rule}`); "
            f"{n_stable} of {len(run.targets)} designs at the target carry it; the judgement (the "
            f"analyses) took {run.times['analysis']:.1f} s "
            f"({100 * run.times['analysis'] / tot:.0f} % of the run)",
            "",
        ]
    if run.best is not None:
        what = (
            " (the lowest C among the designs at the target that carry the design load)"
            if run.judging
            else ""
        )
        pic = (
            [
                "| start | best design |",
                "|---|---|",
                "| ![start](initial.png) | ![best design](best.png) |",
            ]
            if start
            else ["![best design](best.png)"]
        )
        lines += [
            f"## Best design: step {run.best['step']}, C = {run.best['compliance']:.6g} J{what}",
            "",
            *pic,
            "",
            "Files: `best.npz`, `best.stl`.",
            "",
        ]
        cert = run.certificate
        if cert is not None:
            lines += (
                ["## Certificate of the best design", ""]
                + cert.lines()
                + ["File: `certificate.json`.", ""]
            )
        elif run.certificate_error:
            lines += [
                "## Certificate of the best design",
                "",
                f"**The certificate could not be made**: {run.certificate_error}. "
                f"Try `hmps-topopt certify {run.run}` (with `-v`).",
                "",
            ]
    elif run.judging and run.targets:
        lines += [
            "## No design at the target carries the design load",
            "",
            f"Every design at the target failed before {cfg.solver.load_factor:g}x when loaded "
            "from zero (see the table); "
            "none is called best.  More CA-IESO steps, a lower load or a larger volume may find "
            "one.",
            "",
        ]
    else:
        lines += ["## No converged design at the target yet", ""]
    if run.judging:
        lines += [
            "## Designs at the target",
            "",
            "| step | C [J] | converged | carries the load | fails at | file |",
            "|---|---|---|---|---|---|",
        ]
        for t in run.targets:
            fails = (
                "" if t.get("failure_load_factor") is None else f"{t['failure_load_factor']:.5g}x"
            )
            lines.append(
                f"| {t['step']} | {t['compliance']:.6g} | {t['converged']} | {t.get('stable')} | "
                f"{fails} | `{t['file']}` |"
            )
    else:
        lines += [
            "## Designs at the target",
            "",
            "| step | C [J] | converged | file |",
            "|---|---|---|---|",
        ]
        for t in run.targets:
            lines.append(
                f"| {t['step']} | {t['compliance']:.6g} | {t['converged']} | `{t['file']}` |"
            )
    io.atomic_write_text(run.run / "report.md", "\n".join(lines) + "\n")
