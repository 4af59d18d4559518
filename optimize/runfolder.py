"""The run folder of a CA-IESO run: what is written, when, and how a run is resumed.

::

    DIR/config.resolved.toml   the configuration actually used
    DIR/meta.json              versions, git revision, machine, start time, command
    DIR/history.csv            one row per analysis (step, phase, volume, C, converged, times)
    DIR/designs/step_NNNN.npz  every design at the target volume, with its C
    DIR/fields/step_NNNN.vtu   solid voxels with energies and displacements; fields/series.pvd
    DIR/snapshots/*.png        pictures of the designs at the target
    DIR/checkpoint.npz         everything needed to continue, written atomically each step
    DIR/best.npz, best.stl, best.png, history.png, report.md   at the end

Per step the order is: fields and designs, then the history row, then the checkpoint.  A
run killed at any point resumes from its checkpoint; history rows written after it are
dropped, and files of the interrupted step are simply written again.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import shutil
import subprocess
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from voxel import io
from voxel.model import VoxelModel
from voxel.response import Response

HISTORY_FIELDS = [
    "step", "phase", "at_target", "solid", "design_solid", "volume_ratio", "compliance_J", "strain_energy_J",
    "converged", "solver_work", "analysis_s", "update_s", "output_s",
    "stable", "failure_load_factor", "state_load_factor", "lowest_eigenvalue", "judge_solves", "judge_s", "note",
]


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked (not empty, no checkpoint...)."""


def prepare(path: Path, force: bool) -> Path:
    """Create the run folder; refuse a non-empty one unless ``force`` (then clear it)."""
    path = Path(path)
    if path.exists() and any(path.iterdir()):
        if not force:
            raise RunFolderError(f"{path}: the run folder is not empty; use --force to overwrite it or resume it with 'hmps-topopt resume {path}'")
        shutil.rmtree(path)
    for sub in ("designs", "fields", "snapshots"):
        (path / sub).mkdir(parents=True, exist_ok=True)
    return path


def meta(command: list[str]) -> dict[str, Any]:
    """Versions, git revision, machine and start time."""
    def ver(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        rev = "unknown"
    import datetime

    return {
        "started": datetime.datetime.now().isoformat(timespec="seconds"),
        "command": command,
        "git_revision": rev,
        "versions": {n: ver(n) for n in ("hmps-topopt", "numpy", "scipy", "numba", "scikit-fem", "meshio", "pyamg")},
        "python": sys.version.split()[0],
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count()},
    }


def append_history(path: Path, row: dict[str, Any]) -> None:
    """Append one row to ``history.csv`` (the header on first use), flushed to disk."""
    new = not path.exists()
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=HISTORY_FIELDS)
        if new:
            w.writeheader()
        w.writerow({k: row.get(k, "") for k in HISTORY_FIELDS})
        fh.flush()
        os.fsync(fh.fileno())


def read_history(path: Path) -> list[dict[str, str]]:
    """The rows of ``history.csv``."""
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def truncate_history(path: Path, n_rows: int) -> None:
    """Keep the header and the first ``n_rows`` rows (rows after the checkpoint are dropped)."""
    rows = read_history(path)[:n_rows]
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=HISTORY_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def save_checkpoint(path: Path, state: dict[str, Any], response: Response | None, arrays: dict[str, np.ndarray]) -> None:
    """Write ``checkpoint.npz`` atomically: JSON state, arrays, and the last response (the warm start)."""
    payload: dict[str, Any] = {f"a_{k}": v for k, v in arrays.items() if v is not None}
    payload["state"] = np.array(json.dumps(state))
    if response is not None:
        payload |= {
            "r_u": response.u,
            "r_e": response.element_energy,
            "r_scalars": np.array([response.compliance, response.strain_energy, response.load_factor, float(response.converged)]),
        }
        if response.active is not None:
            payload["r_active"] = response.active
    with io.atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **payload)


def load_checkpoint(path: Path) -> tuple[dict[str, Any], Response | None, dict[str, np.ndarray]]:
    """Read what :func:`save_checkpoint` wrote."""
    if not path.exists():
        raise RunFolderError(f"{path.parent}: no checkpoint.npz to resume from")
    with np.load(path, allow_pickle=False) as data:
        state = json.loads(str(data["state"]))
        arrays = {k[2:]: np.array(data[k]) for k in data.files if k.startswith("a_")}
        response = None
        if "r_u" in data.files:
            c, u_, lf, conv = data["r_scalars"]
            response = Response(
                u=np.array(data["r_u"]), element_energy=np.array(data["r_e"]), compliance=float(c), strain_energy=float(u_),
                load_factor=float(lf), converged=bool(conv), info={"restored": True},
                active=np.array(data["r_active"]) if "r_active" in data.files else None,
            )
    return state, response, arrays


def save_fields(run: Path, step: int, model: VoxelModel, response: Response, series: io.PVDSeries) -> None:
    """``fields/step_NNNN.vtu`` (solid voxels) and its entry in ``fields/series.pvd``."""
    vtu = run / "fields" / f"step_{step:04d}.vtu"
    io.write_vtu(vtu, model, response, solid_only=True)
    rel = vtu.name
    series.entries = [e for e in series.entries if e[1] != rel]  # a resumed step writes it again
    series.add(step, vtu)
