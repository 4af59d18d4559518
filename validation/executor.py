"""The independent CA-IESO runs of a study, run ahead of it: serially, or on a Dask client.

A study whose runs do not depend on one another gives them as a *plan*
(:data:`validation.report.PLANS`: ``plan(scale, out) -> [RunJob]``, the very runs it would
make, into the very folders).  ``hmps-validate --workers N`` / ``--scheduler ADDRESS`` hands the
plan to an :class:`Executor` first (one task per run, as a sweep's points: docs/sweeps.md), then
runs the study with ``resume``, which finds every run finished and only reads it back: the same
report as a serial run, to the bit (a resumed or reloaded run is the uninterrupted one, issue 26).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from voxel.config import Config


@dataclass(frozen=True)
class RunJob:
    """One run of a study: what :func:`optimize.driver.run_in_folder` is given (always with ``resume``)."""

    config: Config
    folder: Path
    command: tuple[str, ...] = ("hmps-validate",)
    initial: np.ndarray | None = None
    stop_when: Callable[[Any], str] | None = None
    start_line: str = ""
    label: str = field(default="", compare=False)


def run_job(job: RunJob) -> str:
    """Run (or resume, or read back) ``job``; returns its folder.  What a Dask worker is given."""
    from optimize.driver import run_in_folder

    run_in_folder(job.config, Path(job.folder), job.initial, list(job.command), resume=True, stop_when=job.stop_when, start_line=job.start_line)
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

    def run(self, jobs: list[RunJob]) -> None:
        """Run every job of ``jobs`` (a plan) to its end."""
        if not jobs:
            return
        if self.client is None:
            for j in jobs:
                run_job(j)
            return
        from optimize.sweep import completed

        self.say(f"  {len(jobs)} runs on the Dask cluster")
        labels = {f"run-{j.folder}": j.label or Path(j.folder).name for j in jobs}
        first: BaseException | None = None
        for key, _, exc in completed(self.client, run_job, {f"run-{j.folder}": (j,) for j in jobs}):
            self.say(f"  run {labels[key]}: " + ("done" if exc is None else f"failed ({type(exc).__name__}: {exc})"))
            first = first or exc  # reported after the others end
        if first is not None:
            raise first
