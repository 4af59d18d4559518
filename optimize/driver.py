"""The CA-IESO loop (FORMULATION.md §4), over any :class:`voxel.backend.Backend`.

One *step* is one analysis followed by one design update:

1. analyse the current design (warm-started from the previous equilibrium);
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
among those at the target (a snapped design shows a large C).
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from voxel import io
from voxel.config import Config, dumps
from voxel.backend import Backend
from voxel.model import DESIGN, VoxelModel
from voxel.response import Response
from voxel.topology import parts

from . import pictures, rules
from . import runfolder as rf

log = logging.getLogger(__name__)

#: A run that has not come back to the target this many steps after its CA-IESO budget stops
#: (with lambda >= lambda_CA one removal step returns to the target; this only guards a loop).
MAX_EXTRA_STEPS = 100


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

    def row(self) -> dict[str, Any]:
        """The history.csv row."""
        return {
            "step": self.step, "phase": self.phase, "at_target": self.at_target, "solid": self.solid,
            "design_solid": self.design_solid, "volume_ratio": f"{self.volume_ratio:.6f}", "compliance_J": f"{self.compliance:.17g}",
            "strain_energy_J": f"{self.strain_energy:.17g}", "converged": self.converged, "solver_work": self.solver_work,
            "analysis_s": f"{self.analysis_s:.3f}", "update_s": f"{self.update_s:.3f}", "output_s": f"{self.output_s:.3f}", "note": self.note,
        }


def design_hash(solid: np.ndarray) -> str:
    """A short fingerprint of a solid mask (repeat detection)."""
    return hashlib.sha1(np.packbits(solid.ravel()).tobytes()).hexdigest()[:16]


def solver_work(r: Response) -> str:
    """A backend's effort in one word: HMPS steps, Newton iterations, or the linear solver."""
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
        Start from this design instead of the full domain (a two-stage run, ``--from``).
    on_step : callable, optional
        ``on_step(record)`` after every step (the CLI prints a line).
    """

    def __init__(self, config: Config, backend: Backend, run_dir: Path, initial_solid: np.ndarray | None = None, on_step: Callable[[StepRecord], None] | None = None) -> None:
        self.config = config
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
        self.series = io.PVDSeries(self.run / "fields" / "series.pvd")
        # the state (checkpointed)
        self.step = 0
        self.solid = m.solid.copy()
        self.reached_target = False
        self.steps_after_target = 0
        self.prev_filtered: np.ndarray | None = None
        self.response: Response | None = None
        self.targets: list[dict[str, Any]] = []
        self.best: dict[str, Any] | None = None
        self.finished = False
        self.stop_reason = ""
        self.times = {"analysis": 0.0, "update": 0.0, "output": 0.0}

    # -- state ------------------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        return {
            "step": self.step, "reached_target": self.reached_target, "steps_after_target": self.steps_after_target,
            "targets": self.targets, "best": self.best, "finished": self.finished, "stop_reason": self.stop_reason,
            "history_rows": self.step, "pvd": self.series.entries, "times": self.times,
        }

    def checkpoint(self) -> None:
        """Save everything needed to continue (atomically)."""
        rf.save_checkpoint(self.run / "checkpoint.npz", self._state(), self.response, {"solid": self.solid, "prev_filtered": self.prev_filtered})

    def restore(self) -> None:
        """Continue from the run folder's checkpoint (history rows after it are dropped)."""
        state, response, arrays = rf.load_checkpoint(self.run / "checkpoint.npz")
        self.step = int(state["step"])
        self.reached_target = bool(state["reached_target"])
        self.steps_after_target = int(state["steps_after_target"])
        self.targets = state["targets"]
        self.best = state["best"]
        self.finished = bool(state["finished"])
        self.stop_reason = state["stop_reason"]
        self.times = state["times"]
        self.series.entries = [tuple(e) for e in state["pvd"]]
        self.solid = arrays["solid"].astype(bool)
        self.prev_filtered = arrays.get("prev_filtered")
        self.response = response
        rf.truncate_history(self.run / "history.csv", int(state["history_rows"]))
        log.info("resumed %s at step %d", self.run, self.step)

    def start(self, command: list[str]) -> None:
        """Write the configuration and metadata of a new run."""
        io.atomic_write_text(self.run / "config.resolved.toml", dumps(self.config))
        info = rf.meta(command) | {"target_design_voxels": self.n_target, "design_voxels": self.n_design, "backend": self.backend.name}
        io.atomic_write_text(self.run / "meta.json", json.dumps(info, indent=1))

    # -- the loop ---------------------------------------------------------------------------
    def at_target(self, solid: np.ndarray) -> bool:
        """No orbit of design voxels can be removed without going below the target."""
        above = int(np.count_nonzero(solid & (self.model.kind == DESIGN))) - self.n_target
        smallest = rules.smallest_removable_orbit(solid, self.model.kind, self.orbits)
        return above < max(smallest, 1)

    def run_to_end(self) -> None:
        """Step until the run stops."""
        while not self.finished:
            self.advance()
        self.finish()

    def advance(self) -> StepRecord:
        """One step: analyse, record, update, checkpoint."""
        m = self.model.with_solid(self.solid)
        t0 = time.perf_counter()
        r = self.backend.solve(m, load_factor=self.load_factor, initial=self.response)
        t_analysis = time.perf_counter() - t0
        at_target = self.at_target(self.solid)
        phase = "target" if at_target else ("ieso" if not self.reached_target else "ca-ieso")
        note = [] if r.converged else ["analysis did not converge"]
        t_output = 0.0
        if at_target:
            t = time.perf_counter()
            self._store_target(m, r, note)
            t_output += time.perf_counter() - t
        t = time.perf_counter()
        if not self.finished:
            before = self.solid
            self.solid, change = self._update(r, at_target)
            note.append(change)
            if np.array_equal(before, self.solid):
                self.finished, self.stop_reason = True, "no design change is possible (every removal would cut a load off)"
            if self.reached_target and self.steps_after_target > self.opt.steps + MAX_EXTRA_STEPS:
                self.finished, self.stop_reason = True, f"no return to the target within {MAX_EXTRA_STEPS} steps"
        t_update = time.perf_counter() - t
        t = time.perf_counter()
        rf.save_fields(self.run, self.step, m, r, self.series)
        t_output += time.perf_counter() - t
        rec = StepRecord(
            step=self.step, phase=phase, at_target=at_target, solid=m.solid_count, design_solid=m.design_solid_count,
            volume_ratio=m.design_solid_count / self.n_design, compliance=r.compliance, strain_energy=r.strain_energy,
            converged=r.converged, solver_work=solver_work(r), analysis_s=t_analysis, update_s=t_update, output_s=t_output,
            note="; ".join(note),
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

    def _store_target(self, m: VoxelModel, r: Response, note: list[str]) -> None:
        h = design_hash(self.solid)
        repeat = any(t["hash"] == h for t in self.targets)
        path = io.save_design(self.run / "designs" / f"step_{self.step:04d}.npz", m, step=self.step, compliance=r.compliance, converged=r.converged, load_factor=self.load_factor, volume_ratio=m.design_solid_count / self.n_design)
        pictures.design_png(self.run / "snapshots" / f"step_{self.step:04d}.png", m.solid, r.element_energy, f"step {self.step}: C = {r.compliance:.4g} J")
        self.targets.append({"step": self.step, "hash": h, "compliance": r.compliance, "converged": r.converged, "file": str(path.relative_to(self.run))})
        if r.converged and (self.best is None or r.compliance < self.best["compliance"]):
            self.best = {"step": self.step, "compliance": r.compliance}
        first = not self.reached_target
        self.reached_target = True
        if repeat and self.opt.stop_on_repeat:
            self.finished, self.stop_reason = True, f"the design of step {self.step} repeats an earlier one"
        elif self.steps_after_target >= self.opt.steps and not (first and self.opt.steps > 0):
            self.finished, self.stop_reason = True, f"{self.opt.steps} CA-IESO steps done" if self.opt.steps else "IESO reached the target"
        if not r.converged:
            note.append("not eligible as best")

    def _update(self, r: Response, at_target: bool) -> tuple[np.ndarray, str]:
        m = self.model
        kind = m.kind
        alpha = rules.sensitivity(r.element_energy, self.opt.filter_radius, m.symmetry)
        if self.opt.history_average and self.prev_filtered is not None:
            alpha = 0.5 * (alpha + self.prev_filtered)
        self.prev_filtered = alpha
        if self.reached_target:
            self.steps_after_target += 1
        if at_target:
            n_add = int(np.ceil(self.opt.ca_rate * self.n_target))
            solid, added = rules.add_highest(alpha, self.solid, kind, n_add, self.orbits)
            return solid, f"CA added {added}"
        n_now = int(np.count_nonzero(self.solid & (kind == DESIGN)))
        n_rm = rules.removal_count(n_now, self.n_target, self.opt.removal_rate, self.opt.removal_mode, self.n_design)
        solid, removed = rules.remove_lowest(alpha, self.solid, kind, n_rm, self.orbits)
        return self._clean(solid, alpha, removed)

    def _clean(self, solid: np.ndarray, alpha: np.ndarray, removed: int) -> tuple[np.ndarray, str]:
        """Remove unheld parts; refuse removals that would cut a load off (keep those voxels)."""
        m = self.model
        held = parts(m, solid).held_voxels()
        note = f"IESO removed {removed}"
        if not rules.loads_held(held, m.kind, self.loaded):
            solid, kept = self._keep_bridges(solid, alpha)
            held = parts(m, solid).held_voxels()
            note = f"IESO removed {removed - kept}; refused {kept} removals that would disconnect a load from the supports (kept)"
            log.warning("step %d: %d voxel removals would disconnect a load from the supports; they are kept", self.step, kept)
        islands = solid & ~held & (m.kind == DESIGN)
        if islands.any():
            solid = solid & ~islands
            note += f"; removed {int(islands.sum())} voxels no support holds"
        return solid, note

    def _keep_bridges(self, proposed: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, int]:
        """Redo a removal orbit by orbit (lowest sensitivity first), keeping each orbit whose
        removal would cut a load off.  The longest harmless prefix is found by bisection
        (removing more can only cut more), so a step costs O(bridges x log n) checks."""
        m = self.model
        todo, _ = rules.orbits_in_order(alpha, self.solid & ~proposed, self.orbits, descending=False)
        current = self.solid.copy()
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
    def finish(self) -> None:
        """best.npz, best.stl, the pictures and report.md."""
        rows = rf.read_history(self.run / "history.csv")
        pictures.history_png(self.run / "history.png", rows, self.best["step"] if self.best else None)
        if self.best is not None:
            step = self.best["step"]
            d = io.load_design(self.run / "designs" / f"step_{step:04d}.npz", self.model)
            best = self.model.with_solid(d.solid)
            io.save_design(self.run / "best.npz", best, **d.meta)
            io.write_stl(self.run / "best.stl", best)
            pictures.design_png(self.run / "best.png", best.solid, None, f"best: step {step}, C = {self.best['compliance']:.5g} J")
        write_report(self, rows)


def run_in_folder(config: Config, folder: Path, initial_solid: np.ndarray | None = None, command: list[str] | None = None, force: bool = True, resume: bool = False) -> CAIESO:
    """Run CA-IESO to the end in a fresh run folder with the backend ``config`` asks for.

    ``force`` clears a non-empty folder (studies and benchmarks rerun into the same place).
    ``resume``: a folder holding a checkpoint of the same resolved configuration (and, for a
    two-stage run, the same initial design) continues from it instead (a finished run is
    only reloaded); anything else is rerun as without it.
    """
    from .registry import backend_from_config

    folder = Path(folder)
    if resume and _same_run(config, folder, initial_solid):
        opt = CAIESO(config, backend_from_config(config), folder, initial_solid=initial_solid)
        opt.restore()
        opt.run_to_end()
        return opt
    rf.prepare(folder, force)
    opt = CAIESO(config, backend_from_config(config), folder, initial_solid=initial_solid)
    opt.start(command or ["optimize.driver.run_in_folder"])
    if initial_solid is not None:
        np.save(folder / "initial_solid.npy", np.asarray(initial_solid, dtype=bool))
    opt.run_to_end()
    return opt


def _same_run(config: Config, folder: Path, initial_solid: np.ndarray | None) -> bool:
    """The folder holds a checkpoint of this configuration and initial design."""
    try:
        if not (folder / "checkpoint.npz").exists() or (folder / "config.resolved.toml").read_text() != dumps(config):
            return False
        saved = folder / "initial_solid.npy"
        if initial_solid is None:
            return not saved.exists()
        return saved.exists() and np.array_equal(np.load(saved), np.asarray(initial_solid, dtype=bool))
    except OSError:
        return False


def write_report(run: CAIESO, rows: list[dict[str, str]]) -> None:
    """report.md: the run, its designs at the target, the best one, the time split."""
    cfg = run.config
    tot = sum(run.times.values()) or 1.0
    lines = [
        f"# CA-IESO run: {run.model.name}",
        "",
        f"- backend `{run.backend.name}` at load factor {cfg.solver.load_factor:g}; V_r = {cfg.optimizer.volume_ratio:g} "
        f"({run.n_target} of {run.n_design} design voxels), lambda = {cfg.optimizer.removal_rate:g}, lambda_CA = {cfg.optimizer.ca_rate:g}, "
        f"r_b = {cfg.optimizer.filter_radius:g}, CA-IESO steps = {cfg.optimizer.steps}",
        f"- {run.step} analyses; stopped: {run.stop_reason or 'not finished'}",
        f"- time: analysis {run.times['analysis']:.1f} s ({100 * run.times['analysis'] / tot:.0f} %), update {run.times['update']:.1f} s "
        f"({100 * run.times['update'] / tot:.0f} %), output {run.times['output']:.1f} s ({100 * run.times['output'] / tot:.0f} %)",
        "",
        "![compliance history](history.png)",
        "",
    ]
    if run.best is not None:
        lines += [f"## Best design: step {run.best['step']}, C = {run.best['compliance']:.6g} J", "", "![best design](best.png)", "", "Files: `best.npz`, `best.stl`.", ""]
    else:
        lines += ["## No converged design at the target yet", ""]
    lines += ["## Designs at the target", "", "| step | C [J] | converged | file |", "|---|---|---|---|"]
    for t in run.targets:
        lines.append(f"| {t['step']} | {t['compliance']:.6g} | {t['converged']} | `{t['file']}` |")
    io.atomic_write_text(run.run / "report.md", "\n".join(lines) + "\n")
