"""The CA-IESO run in a run folder (docs/formulation.md §4), over any
:class:`voxel.backend.Backend`.

The search itself, its state and one step, is :mod:`optimize.search` (no I/O):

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
run updates by the stability rule (:func:`optimize.rules.stability_update`, docs/optimize.md).

This module is the run around the step (:class:`CAIESO`): the analysis with the backend, the
run folder, the history, the field output, the checkpoint and resume, stop requests, the
certificate of the best design and the report.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from voxel import io, untrusted
from voxel.backend import Backend, DesignRanking, HeldState
from voxel.config import MAX_CONFIG_BYTES, Config, dumps
from voxel.model import VoxelModel
from voxel.response import Response
from voxel.topology import parts

from hmps import HMPSBackend

from . import pictures, rules, search, stops
from . import runfolder as rf
from .faults import RunFailure, solver_failure_types

# the rule's constants and the step's names that lived here before optimize.search: callers
# import them from here too
from .rules import MAX_FAILED_REMOVALS, NEAR_CRITICAL, NEAR_CRITICAL_DECAY  # noqa: F401
from .search import (  # noqa: F401
    MAX_EXTRA_STEPS,
    MAX_IESO_STEPS,
    PATH_PREFIX,
    SearchState,
    Setting,
    StepRecord,
    design_hash,
    solver_work,
)
from .stability import judge_path

log = logging.getLogger(__name__)


def judged_run(config: Config) -> bool:
    """Whether a run judges each design on its loading path (``[optimizer] stability``)."""
    mode = config.optimizer.stability
    if mode == "auto":
        return config.solver.backend in FINITE_DEFORMATION and config.optimizer.steps > 0
    return mode == "on"


#: The backends that solve finite deformation (and have a tangent stiffness).
FINITE_DEFORMATION = ("hmps", "fem-tl")
#: The checkpoint's JSON keys that belong to the run folder rather than to the search's
#: state: the history rows it has (one per step), the VTU series, the settings a resume must
#: find unchanged (:func:`fixed_settings`).
RUN_KEYS = ("history_rows", "pvd", "fixed_config")


#: Checkpoint arrays of the backend's held state (:meth:`hmps.HMPSBackend.held_state`): a resumed
#: run solves as an uninterrupted one, to the bit.
HELD_PREFIX = "backend_"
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


class CAIESO:
    """A CA-IESO run in a run folder: the state (:attr:`state`, a
    :class:`~optimize.search.SearchState`, whose fields are also attributes of the run) and
    the step (:func:`optimize.search.step`), with the run folder around them.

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

    state: SearchState  # and each of its fields as a property (_delegate, below the class)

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
        self.state = SearchState(solid=m.solid.copy())  # checkpointed
        self.certificate = None  # the best design's certificate (finish)
        self.certificate_error = ""
        self.fixed = fixed_settings(config)  # what a resume must find unchanged (checkpointed)
        self.stop_requested: str | None = None  # set by a signal handler: stop after this step
        self.restored_from = ""  # the checkpoint file restore() read

    @property
    def setting(self) -> Setting:
        """What the step reads of the run (the current :attr:`judging` and
        :attr:`stability_rule`: a resume of an old checkpoint may turn them off)."""
        return Setting(
            model=self.model,
            orbits=self.orbits,
            loaded=self.loaded,
            n_design=self.n_design,
            n_target=self.n_target,
            load_factor=self.load_factor,
            opt=self.opt,
            judging=self.judging,
            stability_rule=self.stability_rule,
        )

    # -- the checkpoint -----------------------------------------------------------------------
    def checkpoint(self) -> None:
        """Save everything needed to continue (atomically): the state's fields
        (:func:`optimize.search.checkpoint_parts`), the run folder's :data:`RUN_KEYS` and
        what the backend carries to the next design (:data:`HELD_PREFIX`)."""
        doc, response, arrays = search.checkpoint_parts(self.state)
        run = dict(zip(RUN_KEYS, (self.step, self.series.entries, self.fixed)))
        assert not set(run) & set(doc), "a state field is named as a run folder key"
        held = self.backend.held_state() if isinstance(self.backend, HeldState) else {}
        arrays |= {f"{HELD_PREFIX}{k}": v for k, v in held.items()}
        rf.save_checkpoint(self.run / rf.CHECKPOINT, doc | run, response, arrays)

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
                f"{self.run}: the checkpoint's design grid "
                f"{arrays['solid'].shape} is not the configuration's "
                f"{self.model.shape}"
            )
        self._check_fixed(state.get("fixed_config"))
        if "eta" not in state and self.judging and self.opt.stability == "auto":
            # a checkpoint written before runs were judged: finish it as it was started
            log.warning(
                "%s: the checkpoint predates the stability judgement; the run goes on unjudged",
                self.run,
            )
            self.judging = self.stability_rule = False
        self.state = search.state_from_checkpoint(state, response, arrays)
        self.series.entries = [tuple(e) for e in state["pvd"]]
        held = {k[len(HELD_PREFIX) :]: v for k, v in arrays.items() if k.startswith(HELD_PREFIX)}
        if held and isinstance(self.backend, HeldState):
            self.backend.restore_held_state(self.model, held)
        rf.truncate_history(self.run / "history.csv", int(state["history_rows"]))
        log.info("resumed %s at step %d", self.run, self.step)

    def _check_fixed(self, fixed: dict[str, str] | None) -> None:
        """Refuse a resume whose configuration changed what defines the run (:data:`RESUMABLE`)."""
        if fixed is None:
            return
        changed = [k for k in self.fixed if fixed.get(k) != self.fixed[k]]
        if changed:
            raise rf.RunFolderError(
                f"{self.run}: config.resolved.toml changed {', '.join(changed)} since the run "
                f"started; a resume may change only {RESUMABLE}: put the rest back, or start a "
                "new run"
            )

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
        return search.at_target(solid, self.setting)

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
                asked = stop_when is not None and not self.finished and self.second_from is None
                reason = stop_when(self) if asked else ""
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
        # a fresh search from the corridors: the step count and the designs go on
        self.state = search.restarted(self.state, start)
        self.checkpoint()
        return True

    def analyse(self, m: VoxelModel, state: SearchState | None = None):
        """The analysis of one design (:data:`optimize.search.Analysis`): the equilibrium
        whose energies drive the update (warm-started from ``state``'s, default the run's),
        and the path verdict (None when the run is not judged)."""
        state = self.state if state is None else state
        if not self.judging:
            r = self.backend.solve(m, load_factor=self.load_factor, initial=state.response)
            return self._ranked(m, r), None
        fast = self.opt.judgement == "fast"
        v = judge_path(
            self.backend,
            m,
            self.load_factor,
            start_mode=state.prev_mode,
            margin=self.opt.stability_margin,
            parent=state.prev_path if fast else None,
            predict=fast,
        )
        return self._ranked(m, v.response), v

    def _analysis(self, m: VoxelModel, state: SearchState):
        """:meth:`analyse`, a solver's failure written to the history and raised as a
        :class:`~optimize.faults.RunFailure` (the checkpoint on disk is the one before)."""
        t0 = time.perf_counter()
        try:
            return self.analyse(m, state)
        except solver_failure_types() as exc:
            why = " ".join(str(exc).split())
            rf.append_history(
                self.run / "history.csv",
                {
                    "step": state.step,
                    "phase": "failed",
                    "solid": m.solid_count,
                    "design_solid": m.design_solid_count,
                    "volume_ratio": f"{m.design_solid_count / self.n_design:.6g}",
                    "converged": False,
                    "analysis_s": f"{time.perf_counter() - t0:.3f}",
                    "note": f"analysis FAILED: {type(exc).__name__}: {why}",
                },
            )
            raise RunFailure(state.step, exc, self.run) from exc

    def _ranked(self, m: VoxelModel, r):
        """``r`` with the element values the backend ranks voxels by (its ``design_energies``,
        where it has one: HMPS's removal energies; otherwise the response's own)."""
        if not isinstance(self.backend, DesignRanking):
            return r
        e = self.backend.design_energies(m, r)
        return r if e is r.element_energy else dataclasses.replace(r, element_energy=e)

    def advance(self) -> StepRecord:
        """One step (:func:`optimize.search.step`), then its output: the design at the target,
        the fields, the history row, the times, the checkpoint; then :attr:`on_step`."""
        self.state, res = search.step(self.state, self._analysis, self.setting)
        t = time.perf_counter()
        if res.stored is not None:
            self._store_target(res)
        rf.save_fields(self.run, res.record.step, res.design, res.response, self.series)
        rec = dataclasses.replace(res.record, output_s=time.perf_counter() - t)
        rf.append_history(self.run / "history.csv", rec.row())
        spent = {"analysis": rec.analysis_s, "update": rec.update_s, "output": rec.output_s}
        self.state.times = {k: v + spent.get(k, 0.0) for k, v in self.times.items()}
        self.checkpoint()
        if self.on_step is not None:
            self.on_step(rec)
        return rec

    def _store_target(self, res: search.StepResult) -> None:
        """A design at the target's file and snapshot picture."""
        m, r, v, entry = res.design, res.response, res.verdict, res.stored
        step = entry["step"]
        judged = {} if v is None else {"stable": v.stable, "failure_load_factor": v.failure_factor}
        io.save_design(
            self.run / entry["file"],
            m,
            step=step,
            compliance=r.compliance,
            converged=r.converged,
            load_factor=self.load_factor,
            volume_ratio=m.design_solid_count / self.n_design,
            **judged,
        )
        verdict = ""
        if v is not None:
            verdict = " (stable)" if v.stable else f" (fails at {v.failure_factor:.4g}x)"
        pictures.design_png(
            self.run / "snapshots" / f"step_{step:04d}.png",
            m.solid,
            r.element_energy,
            f"step {step}: C = {r.compliance:.4g} J{verdict}",
        )

    # -- the update, one piece at a time (tests) ----------------------------------------------
    def _update(self, r: Response, at_target: bool, v=None) -> tuple[np.ndarray, str]:
        """:func:`optimize.search.update` of the run's state (changed; the design is not)."""
        self.state, solid, note = search.update(self.state, self.setting, r, at_target, v)
        return solid, note

    def _clean(
        self, solid: np.ndarray, alpha: np.ndarray, removed: int, base: np.ndarray | None = None
    ) -> tuple[np.ndarray, str]:
        """:func:`optimize.search.clean` of a removal from ``base`` (default: the design)."""
        base = self.solid if base is None else base
        return search.clean(self.setting, solid, alpha, removed, base, self.step)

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

    def _certify(self, best: VoxelModel, step: int):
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


def _delegate(name: str) -> property:
    """The run's attribute ``name``: its state's field."""

    def get(self: CAIESO) -> Any:
        return getattr(self.state, name)

    def put(self: CAIESO, value: Any) -> None:
        setattr(self.state, name, value)

    return property(get, put, doc=f"The state's :attr:`~optimize.search.SearchState.{name}`.")


for _field in dataclasses.fields(SearchState):
    setattr(CAIESO, _field.name, _delegate(_field.name))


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
    checkpoints (without it a study once resumed a run that a prefill script was still running,
    and both appended steps 91-99 to one history).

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
    it was read from (``# resolved from SOURCE``: a study that resumes a run started by another
    script under another source name must not wipe it)."""
    if isinstance(text, Path):
        text = untrusted.read_text(text, "resolved configuration", MAX_CONFIG_BYTES)
    # ... and a configuration written before [optimizer] second_start existed reads as its
    # default: the runs differ only after the first start ends with no best, which a resume
    # then goes on from (docs/optimize.md)
    # (and [optimizer] initial reads as its default "full" when absent, stop_unreached and
    # time_budget_s as theirs: keys that older run folders do not write)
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


def _report_header(run: CAIESO, tot: float) -> list[str]:
    """report.md's title and its run lines: the settings, the analyses, the time split.

    ``tot`` is the run's total time in seconds (1 where none was counted).
    """
    cfg = run.config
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
    return lines


def _report_notes(run: CAIESO, start: str, tot: float) -> list[str]:
    """report.md's notes on the run's start, its second start and its stability judgement."""
    cfg = run.config
    lines: list[str] = []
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
    return lines


def _report_best(run: CAIESO, start: str) -> list[str]:
    """report.md's best design (its picture, files and certificate), or why there is none."""
    cfg = run.config
    lines: list[str] = []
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
    return lines


def _report_targets(run: CAIESO) -> list[str]:
    """report.md's table of the designs at the target (with the judgement's, if judged)."""
    lines: list[str] = []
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
    return lines


def write_report(run: CAIESO, rows: list[dict[str, str]]) -> None:
    """report.md: the run, its designs at the target, the best one, the time split."""
    tot = sum(run.times.values()) or 1.0
    lines = _report_header(run, tot)
    start = _start_of(run.run)
    lines += _report_notes(run, start, tot)
    lines += _report_best(run, start)
    lines += _report_targets(run)
    io.atomic_write_text(run.run / "report.md", "\n".join(lines) + "\n")
