"""The Python face of the workbench: what ``hmps-topopt run`` / ``certify`` do, as calls.

A problem is a :class:`voxel.box.Box` (or a built-in's ``[model]`` table), a configuration is
:func:`voxel.config.from_tables` of it (the tables a TOML file would hold), and then:

* :func:`analyse`: one static analysis with a named backend (``"hmps"``, ``"fem-linear"``,
  ``"fem-tl"``), the configuration's settings;
* :func:`run`: CA-IESO into a run folder (the same folder ``hmps-topopt run`` writes:
  ``history.csv``, ``best.npz``, ``report.md``, checkpoints; ``resume=True`` continues one);
* :func:`certify`: the best design of a run checked at its load factor by both methods
  (``certificate.json`` / ``.png`` in the run folder);
* :func:`history_figure`: the run's history as a matplotlib figure.

Nothing here holds state between calls; every object is a value (``examples/api.py`` uses each).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from voxel import io
from voxel.config import Config, ConfigError, load
from voxel.model import VoxelModel

from . import runfolder
from .registry import backend_from_config


@dataclass(frozen=True)
class RunResult:
    """What a run folder holds, read back.

    Attributes
    ----------
    folder : Path
        The run folder.
    config : Config
        Its resolved configuration (``config.resolved.toml``).
    finished : bool
        Whether the run ended (else it can be resumed).
    stop_reason : str
        Why it ended ("" while unfinished).
    best_step : int or None
        The step of the best design (None: no design at the target was eligible).
    best_compliance : float or None
        Its compliance [J].
    history : list of dict
        ``history.csv``'s rows (strings, as written).
    """

    folder: Path
    config: Config
    finished: bool
    stop_reason: str
    best_step: int | None
    best_compliance: float | None
    history: list[dict[str, str]]

    @classmethod
    def read(cls, folder: str | Path) -> RunResult:
        """Read a run folder (finished or not).

        Raises
        ------
        optimize.runfolder.RunFolderError
            ``folder`` is not a run folder.
        """
        folder = Path(folder)
        if not (folder / "config.resolved.toml").exists():
            raise runfolder.RunFolderError(f"{folder}: not a run folder (no config.resolved.toml)")
        state, _, _ = runfolder.load_checkpoint(folder / runfolder.CHECKPOINT)
        best = state.get("best")
        return cls(
            folder=folder,
            config=load(folder / "config.resolved.toml"),
            finished=bool(state.get("finished")),
            stop_reason=str(state.get("stop_reason", "")),
            best_step=None if best is None else int(best["step"]),
            best_compliance=None if best is None else float(best["compliance"]),
            history=runfolder.read_history(folder / "history.csv"),
        )

    def best_design(self) -> VoxelModel:
        """The model with the best design's solid (``best.npz``).

        Raises
        ------
        FileNotFoundError
            The run has no best design.
        """
        model = self.config.build_model()
        path = self.folder / "best.npz"
        if not path.exists():
            raise FileNotFoundError(
                f"{self.folder}: no best.npz "
                f"({self.stop_reason or 'the run has not reached the target'})"
            )
        return model.with_solid(io.load_design(path, model).solid)


def _with(
    config: Config, backend: str | None, load_factor: float | None, steps: int | None
) -> Config:
    from .registry import BACKENDS

    if backend is not None and backend not in BACKENDS:
        raise ConfigError(
            f"backend must be one of {', '.join(map(repr, BACKENDS))}, got {backend!r}"
        )
    solver = (
        config.solver if backend is None else dataclasses.replace(config.solver, backend=backend)
    )
    if load_factor is not None:
        if not (isinstance(load_factor, (int, float)) and load_factor > 0):
            raise ConfigError(f"load_factor must be a number > 0, got {load_factor!r}")
        solver = dataclasses.replace(solver, load_factor=float(load_factor))
    optimizer = config.optimizer
    if steps is not None:
        if not (isinstance(steps, int) and steps >= 0):
            raise ConfigError(f"steps must be an integer >= 0, got {steps!r}")
        optimizer = dataclasses.replace(optimizer, steps=steps)
    return dataclasses.replace(config, solver=solver, optimizer=optimizer)


def analyse(
    config: Config,
    backend: str | None = None,
    model: VoxelModel | None = None,
    load_factor: float | None = None,
) -> Any:
    """One static analysis of ``model`` (default: the configuration's) with ``backend``
    (default: the configuration's), at ``load_factor`` (default: the configuration's).

    Returns
    -------
    voxel.response.Response
        ``compliance`` [J], ``u`` (nx+1, ny+1, nz+1, 3) [m], ``element_energy`` (nx, ny, nz) [J],
        ``converged`` and the solver's counters.

    Raises
    ------
    ConfigError
        An unknown backend or a bad load factor (naming it).
    """
    cfg = _with(config, backend, load_factor, None)
    m = cfg.build_model() if model is None else model
    return backend_from_config(cfg).solve(m, cfg.solver.load_factor)


def run(
    config: Config,
    folder: str | Path,
    backend: str | None = None,
    load_factor: float | None = None,
    steps: int | None = None,
    resume: bool = False,
) -> RunResult:
    """CA-IESO into ``folder``, to the end (what ``hmps-topopt run`` does, without printing).

    Parameters
    ----------
    config : Config
    folder : path
        The run folder (cleared first, unless ``resume`` finds a checkpoint of the same run
        there, which is then continued; a finished run is only read back).
    backend, load_factor, steps : optional
        Override the configuration's ``[solver] backend``, ``load_factor`` and ``[optimizer]
        steps``.

    Returns
    -------
    RunResult

    Raises
    ------
    ConfigError
        A bad override or a start that does not fit the model.
    optimize.runfolder.RunFolderError
        Another process holds the folder.
    """
    from .driver import run_in_folder

    cfg = _with(config, backend, load_factor, steps)
    run_in_folder(cfg, Path(folder), command=["optimize.api.run"], resume=resume)
    return RunResult.read(folder)


def certify(result: RunResult, load_factor: float | None = None, arc_length: bool = False) -> Any:
    """Certify the best design of a run at ``load_factor`` (default: the run's), with the run's
    HMPS settings; writes ``certificate.json`` and ``certificate.png`` into the run folder.

    Returns
    -------
    optimize.certify.Certificate
        ``carries``, the margins (``margin_hmps``, ``margin_fem``, ``margin``), the failure
        factors of each method, ``verdict``.

    Raises
    ------
    FileNotFoundError
        The run has no best design.
    """
    from .certify import certify as _certify

    cfg = _with(result.config, None, load_factor, None)
    design = result.best_design()
    return _certify(
        design,
        cfg.solver.load_factor,
        name=f"best design (step {result.best_step})",
        out=result.folder,
        hmps=backend_from_config(cfg, "hmps"),
        arc_length=arc_length,
    )


def history_figure(result: RunResult) -> Any:
    """The run's compliance and volume against the step, the best design starred (a matplotlib
    ``Figure``; the caller saves or closes it)."""
    from .pictures import history_figure as _figure

    return _figure(result.history, result.best_step)


def design_iou(a: VoxelModel, b: VoxelModel) -> float:
    """Intersection over union of two designs' solid voxels (the same box)."""
    sa, sb = np.asarray(a.solid, dtype=bool), np.asarray(b.solid, dtype=bool)
    if sa.shape != sb.shape:
        raise ValueError(f"designs of different boxes: {sa.shape} and {sb.shape}")
    union = np.count_nonzero(sa | sb)
    return float(np.count_nonzero(sa & sb) / union) if union else 1.0


__all__ = ["RunResult", "analyse", "certify", "design_iou", "history_figure", "run"]
