"""The run folder of a CA-IESO run: what is written, when, and how a run is resumed.

::

    DIR/config.resolved.toml   the configuration actually used
    DIR/meta.json              versions, git revision, machine, start time, command
    DIR/history.csv            one row per analysis (step, phase, volume, C, converged, times)
    DIR/designs/step_NNNN.npz  every design at the target volume, with its C
    DIR/fields/step_NNNN.vtu   solid voxels with energies and displacements; fields/series.pvd
    DIR/snapshots/*.png        pictures of the designs at the target
    DIR/checkpoint.npz         everything needed to continue, written atomically each step,
                               with a SHA-256 of its contents
    DIR/checkpoint.prev.npz    the checkpoint before it (one generation back)
    DIR/.lock                  held (flock) by the process running the folder
    DIR/best.npz, best.stl, best.png, history.png, report.md   at the end

Per step the order is: fields and designs, then the history row, then the checkpoint.  A
run killed at any point resumes from its checkpoint; history rows written after it are
dropped, and files of the interrupted step are simply written again.  A checkpoint that does
not read back (truncated, a flipped bit: the checksum or the zip CRC fails) is passed over for
the one before it, with a warning; if neither reads, resuming says so and stops.

The lock is an advisory ``flock`` on ``DIR/.lock``: the kernel drops it when its process
ends, however it ends, so a crashed run leaves nothing stuck.
"""

from __future__ import annotations

import contextlib
import csv
import datetime
import hashlib
import json
import logging
import os
import platform
import shutil
import subprocess
import sys
import zipfile
import zlib
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Iterator

import numpy as np

try:
    import fcntl
except ImportError:  # pragma: no cover - not on Linux / macOS
    fcntl = None  # type: ignore[assignment]

from voxel import io
from voxel.model import VoxelModel
from voxel.response import Response

HISTORY_FIELDS = [
    "step", "phase", "at_target", "solid", "design_solid", "volume_ratio", "compliance_J", "strain_energy_J",
    "converged", "solver_work", "analysis_s", "update_s", "output_s",
    "stable", "failure_load_factor", "state_load_factor", "lowest_eigenvalue", "judge_solves", "judge_s", "note",
]


log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.npz"
#: The checkpoint one generation back, the fallback for a damaged :data:`CHECKPOINT`.
PREVIOUS = "checkpoint.prev.npz"
LOCK = ".lock"
#: Where a damaged checkpoint is set aside when a resume falls back to :data:`PREVIOUS`.
DAMAGED_NAME = "checkpoint.damaged.npz"
#: What reading a damaged ``.npz`` raises: a truncated zip (BadZipFile, EOFError), a flipped
#: bit (BadZipFile "Bad CRC-32", zlib.error, or our checksum's ValueError), a member or key
#: gone (KeyError), garbage JSON (ValueError), an unreadable file (OSError).
DAMAGED = (OSError, ValueError, KeyError, EOFError, TypeError, zipfile.BadZipFile, zlib.error)


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked (not empty, no checkpoint, in use...)."""


def prepare(path: Path, force: bool) -> Path:
    """Create the run folder; refuse a non-empty one unless ``force`` (then clear it, sparing the lock)."""
    path = Path(path)
    entries = [e for e in path.iterdir() if e.name != LOCK] if path.exists() else []
    if entries:
        if not force:
            raise RunFolderError(f"{path}: the run folder is not empty; use --force to overwrite it or resume it with 'hmps-topopt resume {path}'")
        for e in entries:
            if e.is_dir() and not e.is_symlink():
                shutil.rmtree(e)
            else:
                e.unlink()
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


def design_of_step(folder: Path, step: int, model: VoxelModel) -> np.ndarray:
    """The design of ``step`` of the run in ``folder``, bool (nx, ny, nz): its design file where it
    has one (designs at the target), else the solid cells of its VTU field (every step has one).

    ``model``: the run's model (its grid and voxel size l0 [m]).
    """
    f = Path(folder) / "designs" / f"step_{step:04d}.npz"
    if f.exists():
        return io.load_design(f).solid
    import meshio

    mesh = meshio.read(Path(folder) / "fields" / f"step_{step:04d}.vtu")
    hexes = np.concatenate([c.data for c in mesh.cells if c.type == "hexahedron"])
    idx = np.floor(mesh.points[hexes].mean(axis=1) / model.l0 + 1e-9).astype(int)  # cell centres in voxel units
    solid = np.zeros(model.shape, dtype=bool)
    solid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return solid


def smallest_stable(rows: list[dict[str, str]], last_step: int | None = None) -> dict[str, str] | None:
    """The history row of the smallest design judged stable (fewest design voxels, then the
    earliest step) among steps ``0..last_step`` (all if None), or None if none is stable."""
    stable = [r for r in rows if r.get("stable") == "True" and (last_step is None or int(r["step"]) <= last_step)]
    return min(stable, key=lambda r: (int(r["design_solid"]), int(r["step"])), default=None)


def read_history(path: Path) -> list[dict[str, str]]:
    """The rows of ``history.csv``; a damaged file gives the rows before the damage (logged)."""
    if not path.exists():
        return []
    rows: list[dict[str, str]] = []
    with open(path, newline="", encoding="utf-8", errors="replace") as fh:
        try:
            for row in csv.DictReader(fh):
                if None in row or any(v is None for v in row.values()):  # a cut or garbled line
                    raise csv.Error(f"row {len(rows) + 1} is incomplete or has extra fields")
                rows.append(row)
        except csv.Error as exc:
            log.warning("%s is damaged after row %d (%s); the rows after it are dropped", path, len(rows), exc)
    return rows


def truncate_history(path: Path, n_rows: int) -> None:
    """Keep the header and the first ``n_rows`` rows (rows after the checkpoint are dropped)."""
    rows = read_history(path)[:n_rows]
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=HISTORY_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def _digest(payload: dict[str, np.ndarray]) -> str:
    """SHA-256 over the members' names, dtypes, shapes and bytes (sorted by name)."""
    h = hashlib.sha256()
    for k in sorted(payload):
        a = np.ascontiguousarray(payload[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_checkpoint(path: Path, state: dict[str, Any], response: Response | None, arrays: dict[str, np.ndarray]) -> None:
    """Write ``checkpoint.npz`` atomically: JSON state, arrays, the last response (the warm
    start) and their SHA-256; the checkpoint it replaces becomes :data:`PREVIOUS`."""
    path = Path(path)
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
    payload["sha256"] = np.array(_digest(payload))
    with io.atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **payload)
            fh.flush()
            os.fsync(fh.fileno())
        if path.exists():  # the new one is complete on disk: keep the current one back
            _keep_previous(path)


def _keep_previous(path: Path) -> None:
    """Make :data:`PREVIOUS` a copy of ``path`` without a moment with no ``path``: a hard link
    renamed into place (a copy where the file system has no hard links)."""
    link = path.with_name(f".{PREVIOUS}.tmp")
    link.unlink(missing_ok=True)
    try:
        os.link(path, link)
    except OSError:
        shutil.copy2(path, link)
    os.replace(link, path.with_name(PREVIOUS))


def _read_checkpoint(path: Path) -> tuple[dict[str, Any], Response | None, dict[str, np.ndarray]]:
    with np.load(path, allow_pickle=False) as data:
        members = {k: np.array(data[k]) for k in data.files}
    stored = members.pop("sha256", None)
    if stored is not None and str(stored) != _digest(members):
        raise ValueError("its checksum does not match its contents")
    state = json.loads(str(members["state"]))
    if not isinstance(state, dict) or "step" not in state:
        raise ValueError("its state is not a run state")
    arrays = {k[2:]: v for k, v in members.items() if k.startswith("a_")}
    if "solid" not in arrays:
        raise KeyError("solid")
    response = None
    if "r_u" in members:
        c, u_, lf, conv = members["r_scalars"]
        response = Response(
            u=members["r_u"], element_energy=members["r_e"], compliance=float(c), strain_energy=float(u_),
            load_factor=float(lf), converged=bool(conv), info={"restored": True}, active=members.get("r_active"),
        )
    return state, response, arrays


def load_checkpoint(path: Path) -> tuple[dict[str, Any], Response | None, dict[str, np.ndarray]]:
    """Read what :func:`save_checkpoint` wrote, falling back to :data:`PREVIOUS` if it is damaged.

    The state returned names the file read in ``state["_source"]``.

    Raises
    ------
    RunFolderError
        No checkpoint, or none that reads back.
    """
    path = Path(path)
    prev = path.with_name(PREVIOUS)
    if not path.exists() and not prev.exists():
        raise RunFolderError(f"{path.parent}: no {CHECKPOINT} to resume from")
    problems = []
    for p in (path, prev):
        if not p.exists():
            problems.append(f"{p.name} is missing")
            continue
        try:
            state, response, arrays = _read_checkpoint(p)
        except DAMAGED as exc:
            problems.append(f"{p.name} is damaged ({type(exc).__name__}: {exc})")
            log.warning("%s: %s", path.parent, problems[-1])
            continue
        if p is prev:
            log.warning("%s: %s; resuming from %s (step %s)", path.parent, problems[0], PREVIOUS, state["step"])
        state["_source"] = p.name
        return state, response, arrays
    raise RunFolderError(f"{path.parent}: {'; '.join(problems)}: no good checkpoint is left, so the run cannot be resumed; start it again (hmps-topopt run CONFIG -o {path.parent} --force)")


@contextlib.contextmanager
def locked(run: Path) -> Iterator[None]:
    """Hold the run folder's lock for the block (created with the folder if needed).

    Raises
    ------
    RunFolderError
        Another process holds it.
    """
    run = Path(run)
    run.mkdir(parents=True, exist_ok=True)
    if fcntl is None:  # pragma: no cover
        log.warning("%s: no flock on this platform; the run folder is not locked", run)
        yield
        return
    fh = open(run / LOCK, "a+")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        who = fh.read().strip() or "another process"
        fh.close()
        raise RunFolderError(f"{run}: the run folder is in use ({who}); wait for that run to end or stop it (a crashed run leaves no lock)") from None
    try:
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}, since {datetime.datetime.now().isoformat(timespec='seconds')}\n")
        fh.flush()
        yield
    finally:
        fh.close()  # releases the flock


def save_fields(run: Path, step: int, model: VoxelModel, response: Response, series: io.PVDSeries) -> None:
    """``fields/step_NNNN.vtu`` (solid voxels) and its entry in ``fields/series.pvd``."""
    vtu = run / "fields" / f"step_{step:04d}.vtu"
    io.write_vtu(vtu, model, response, solid_only=True)
    rel = vtu.name
    series.entries = [e for e in series.entries if e[1] != rel]  # a resumed step writes it again
    series.add(step, vtu)
