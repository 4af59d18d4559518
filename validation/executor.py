"""The independent CA-IESO runs of a study, run ahead of it: serially, or on a Dask client.

A study gives its runs as a *plan* (:data:`validation.report.PLANS`: ``plan(scale, out) ->
[job]``, the very runs it would make, into the very folders).  ``hmps-validate --workers N`` /
``--scheduler ADDRESS`` hands the plan to an :class:`Executor` first (one task per run, as a
sweep's points: docs/sweeps.md), then runs the study with ``resume``, which finds every run
finished and only reads it back: the same report as a serial run, to the bit (a resumed or
reloaded run is the uninterrupted one).

**Waves.**  A plan is called again after its jobs have run (:meth:`Executor.run_plan`), and
gives the jobs that can go *now*, given what is finished in the folders: a study whose later
runs depend on earlier ones (the paper study: the cases' load is ``ratio x`` the small
design's failure, known once the small design of the chosen pad has run) gives them in waves,
every job of a wave at once, and the executor runs waves until a plan gives no unfinished job.
A plan of independent runs (topology, initial-shapes) is one wave: called again it gives the
same runs, all finished now.  Two kinds of job:

* :class:`RunJob`: a CA-IESO run (:func:`optimize.driver.run_in_folder`); finished when its
  folder holds a finished checkpoint of the same configuration and start (:func:`finished`);
* :class:`CallJob`: another long computation of the study that keeps its result in a file the
  study reads back with ``resume`` (the paper study's protocol section); the plan gives it only
  while that file does not hold it.

A plan that needs the result of a run not finished yet to say what comes next (the pad rule,
whose small designs are runs) raises :class:`PendingRun` with that run inside a helper, and
gives it in the wave (:func:`validation.cases.small_design` with ``ahead``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from voxel.config import Config


@dataclass(frozen=True)
class RunJob:
    """One run of a study: what :func:`optimize.driver.run_in_folder` is given (always with
    ``resume``)."""

    config: Config
    folder: Path
    command: tuple[str, ...] = ("hmps-validate",)
    initial: np.ndarray | None = None
    stop_when: Callable[[Any], str] | None = None
    start_line: str = ""
    label: str = field(default="", compare=False)

    @property
    def key(self) -> str:
        """The job's task key (its folder: two jobs of a plan never share one)."""
        return f"run-{self.folder}"


@dataclass(frozen=True)
class CallJob:
    """A computation of a study that is not a CA-IESO run: ``fn(*args)``, which writes its result
    to ``path`` (the study reads it back from there with ``resume``).  ``fn`` is a module-level
    function and ``args`` are picklable (a Dask worker is given them)."""

    fn: Callable[..., Any]
    args: tuple
    path: Path
    label: str = field(default="", compare=False)

    @property
    def key(self) -> str:
        """The job's task key (its result file)."""
        return f"call-{self.path}"


class PendingRun(Exception):
    """Raised inside a plan where what it must decide next needs a run that is not finished:
    ``job``, to run in this wave (the plan is called again after it)."""

    def __init__(self, job: RunJob) -> None:
        super().__init__(f"{job.folder}: not finished yet")
        self.job = job


def finished(job: RunJob) -> bool:
    """Whether ``job``'s folder holds a finished run of the same configuration and start (what
    :func:`optimize.driver.run_in_folder` with ``resume`` would only reload)."""
    from optimize import runfolder as rf
    from optimize.driver import same_run, start_solid  # the driver's own test of "the same run"

    folder = Path(job.folder)
    try:
        start = job.initial if job.initial is not None else start_solid(job.config)[0]
        if not same_run(job.config, folder, start):
            return False
        state, _, _ = rf.load_checkpoint(folder / rf.CHECKPOINT)
    except (OSError, ValueError, KeyError, rf.RunFolderError):
        return False
    return bool(state.get("finished"))


def run_job(job: RunJob | CallJob) -> str:
    """Run (or resume, or read back) a :class:`RunJob`, or run a :class:`CallJob`; returns its
    folder (or result file).  What a Dask worker is given."""
    if isinstance(job, CallJob):
        job.fn(*job.args)
        return str(job.path)
    from optimize.driver import run_in_folder

    run_in_folder(
        job.config,
        Path(job.folder),
        job.initial,
        list(job.command),
        resume=True,
        stop_when=job.stop_when,
        start_line=job.start_line,
    )
    return str(job.folder)


class Executor:
    """Runs the jobs of a plan: in this process one after another (``client`` None), or as one
    Dask task each on ``client`` (a ``distributed.Client``), waiting for all of them.

    A job that raises raises here, after the others have finished (its folder keeps its last
    checkpoint; the study, run next with ``resume``, meets the same failure and reports it as
    it does serially)."""

    def __init__(self, client: Any = None, progress: Callable[[str], None] | None = None) -> None:
        self.client = client
        self.say = progress or (lambda s: None)

    def run(self, jobs: list[RunJob | CallJob]) -> None:
        """Run every job of ``jobs`` (one wave of a plan) to its end."""
        if not jobs:
            return
        if self.client is None:
            for j in jobs:
                run_job(j)
            return
        from optimize.sweep import completed

        self.say(f"  {len(jobs)} runs on the Dask cluster")
        labels = {j.key: j.label or Path(getattr(j, "folder", None) or j.path).name for j in jobs}
        first: BaseException | None = None
        for key, _, exc in completed(self.client, run_job, {j.key: (j,) for j in jobs}):
            self.say(
                f"  run {labels[key]}: "
                + ("done" if exc is None else f"failed ({type(exc).__name__}: {exc})")
            )
            first = first or exc  # reported after the others end
        if first is not None:
            raise first

    def run_plan(self, plan: Callable[[], list[RunJob | CallJob]]) -> int:
        """Run a plan in waves: ``plan()`` gives the jobs that can go now; those not finished
        (:func:`finished`; a :class:`CallJob` the plan gives only while its result is missing)
        run as one wave, and the plan is asked again, until it gives nothing left to run.
        Returns the number of waves run.

        Raises
        ------
        RuntimeError
            A plan that gives again a job this call has already run (it would never end).
        """
        done: set[str] = set()
        waves = 0
        while True:
            jobs = [j for j in plan() if isinstance(j, CallJob) or not finished(j)]
            if not jobs:
                return waves
            again = [j.key for j in jobs if j.key in done]
            if again:
                raise RuntimeError(
                    f"the plan gives {again[0]} again after it ran: a job that does not finish, "
                    "or a result file its plan does not find"
                )
            waves += 1
            self.say(
                f"  wave {waves}: "
                + ", ".join(
                    j.label or Path(getattr(j, "folder", None) or j.path).name for j in jobs
                )
            )
            self.run(jobs)
            done |= {j.key for j in jobs}
