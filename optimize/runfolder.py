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
import io as pyio
import json
import logging
import os
import platform
import re
import shutil
import subprocess
import sys
import zipfile
import zlib
from collections.abc import Iterator
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

try:
    import fcntl
except ImportError:  # pragma: no cover - not on Linux / macOS
    fcntl = None  # type: ignore[assignment]

from voxel import io, untrusted
from voxel.model import VoxelModel
from voxel.response import Response

HISTORY_FIELDS = [
    "step",
    "phase",
    "at_target",
    "solid",
    "design_solid",
    "volume_ratio",
    "compliance_J",
    "strain_energy_J",
    "converged",
    "solver_work",
    "analysis_s",
    "update_s",
    "output_s",
    "stable",
    "failure_load_factor",
    "state_load_factor",
    "lowest_eigenvalue",
    "judge_solves",
    "judge_s",
    "note",
]


log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.npz"
#: The checkpoint one generation back, the fallback for a damaged :data:`CHECKPOINT`.
PREVIOUS = "checkpoint.prev.npz"
LOCK = ".lock"
#: Where a damaged checkpoint is set aside when a resume falls back to :data:`PREVIOUS`.
DAMAGED_NAME = "checkpoint.damaged.npz"
#: What reading a damaged or wrong checkpoint raises: :class:`voxel.untrusted.FileRefused` (a
#: ValueError) for what the reader and the schema refuse (a truncated zip, a flipped bit, a
#: member gone, garbage JSON, a state that is not a run state), our checksum's ValueError, and
#: the rest as a last net.
DAMAGED = (OSError, ValueError, KeyError, EOFError, TypeError, zipfile.BadZipFile, zlib.error)


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked (not empty, no checkpoint, in use...)."""


#: What a run writes in its folder (the module text), by name: ``--force`` clears a folder only
#: if it is a run's (it holds one of :data:`RUN_MARKERS`, or only the empty sub-folders a run
#: makes first) and holds nothing else; the sub-folders' files are checked by :data:`RUN_FILES`.
RUN_MARKERS = ("config.resolved.toml", CHECKPOINT, PREVIOUS)
RUN_ENTRIES = frozenset(
    RUN_MARKERS
    + (
        "meta.json",
        "history.csv",
        "history.csv.tmp",
        "designs",
        "fields",
        "snapshots",
        DAMAGED_NAME,
        LOCK,
        "best.npz",
        "best.stl",
        "best.png",
        "history.png",
        "report.md",
        "initial.npz",
        "initial_solid.npy",
        "initial.png",
        "certificate.json",
        "certificate.png",
        "failed.json",
    )
)
RUN_FILES = {
    "designs": re.compile(r"step_\d{4,}\.npz"),
    "fields": re.compile(r"step_\d{4,}\.vtu|series\.pvd"),
    "snapshots": re.compile(r"step_\d{4,}\.png"),
}
#: ... or a sweep's (``hmps-topopt sweep -o``): its summary and its points' run folders.
SWEEP_MARKERS = ("summary.csv", "points")
SWEEP_ENTRIES = re.compile(
    r"points|summary\.csv|summary\.md|sweep_[A-Za-z0-9_.+-]*\.png|\.sweep-token-\d+"
)
#: The temporary files of an atomic write (:func:`voxel.io.atomic_path`), left by a crash.
_TEMPORARY = re.compile(r"\..+\.tmp")


def _foreign(path: Path) -> tuple[str, list[str]]:
    """What kind of folder ``path`` is (``"run"``, ``"sweep"`` or ``""``) and the entries in it that
    such a folder does not hold (all of them for ``""``)."""
    entries = sorted(e.name for e in path.iterdir())
    names = set(entries)
    skeleton = names <= {"designs", "fields", "snapshots", LOCK} and all(
        (path / n).is_dir() and not (path / n).is_symlink() and not any((path / n).iterdir())
        for n in names - {LOCK}
    )
    if skeleton or names & set(RUN_MARKERS):
        foreign = [n for n in entries if n not in RUN_ENTRIES and not _TEMPORARY.fullmatch(n)]
        for sub, pattern in RUN_FILES.items():
            folder = path / sub
            if folder.is_dir() and not folder.is_symlink():
                foreign += [
                    f"{sub}/{e.name}"
                    for e in sorted(folder.iterdir())
                    if not (pattern.fullmatch(e.name) or _TEMPORARY.fullmatch(e.name)) or e.is_dir()
                ]
        return "run", foreign
    if (
        all(m in names for m in SWEEP_MARKERS)
        and (path / "points").is_dir()
        and not (path / "points").is_symlink()
    ):
        foreign = [
            n
            for n in entries
            if not (SWEEP_ENTRIES.fullmatch(n) or _TEMPORARY.fullmatch(n) or n == LOCK)
        ]
        for e in sorted((path / "points").iterdir()):
            if not e.is_dir() or e.is_symlink():
                foreign.append(f"points/{e.name}")
            elif any(e.iterdir()):  # each point's folder is a run folder holding nothing else
                kind, inner = _foreign(e)
                foreign += (
                    [f"points/{e.name}"]
                    if kind != "run"
                    else [f"points/{e.name}/{n}" for n in inner]
                )
        return "sweep", foreign
    return "", [n for n in entries if n != LOCK]


def check_output(path: Path, force: bool) -> list[Path]:
    """What :func:`prepare` would delete in ``path`` (nothing is touched): its entries but the lock.

    Raises
    ------
    RunFolderError
        As :func:`prepare`.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RunFolderError(f"{path}: not a folder; give -o a folder for the run")
    entries = [e for e in path.iterdir() if e.name != LOCK] if path.exists() else []
    if entries:
        if not force:
            raise RunFolderError(
                f"{path}: the run folder is not empty; use --force to overwrite it or resume it "
                f"with 'hmps-topopt resume {path}'"
            )
        kind, foreign = _foreign(path)
        shown = ", ".join(foreign[:5]) + (
            f" and {len(foreign) - 5} more" if len(foreign) > 5 else ""
        )
        if not kind:
            raise RunFolderError(
                f"{path}: not a run folder or a sweep folder (it holds {shown}), so --force does "
                "not empty it; choose another folder for the run"
            )
        if foreign:
            raise RunFolderError(
                f"{path}: a {kind} folder that also holds {shown}, which a {kind} does not write; "
                "--force does not delete them: move them, "
                "or choose another folder for the run"
            )
    return entries


def prepare(path: Path, force: bool) -> Path:
    """Create the run folder; refuse a non-empty one unless ``force``, and then clear it only if it
    is a run folder or a sweep folder holding nothing else (the lock spared; the rule is in
    docs/files.md).

    Raises
    ------
    RunFolderError
        Not a folder; a non-empty folder without ``force``; with it, a folder that is neither a
        run's nor a sweep's (naming what is there), or one holding files such a folder does not
        hold.
    """
    path = Path(path)
    for e in check_output(path, force):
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
        rev = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"],
                capture_output=True,
                text=True,
                timeout=5,
                cwd=Path(__file__).parent,
            ).stdout.strip()
            or "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        rev = "unknown"
    return {
        "started": datetime.datetime.now().isoformat(timespec="seconds"),
        "command": command,
        "git_revision": rev,
        "versions": {
            n: ver(n)
            for n in ("hmps-topopt", "numpy", "scipy", "numba", "scikit-fem", "meshio", "pyamg")
        },
        "python": sys.version.split()[0],
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpus": os.cpu_count(),
        },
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
    mesh = untrusted.read_meshio(
        Path(folder) / "fields" / f"step_{step:04d}.vtu", "vtu", "field file of a run"
    )
    hexes = np.concatenate([c.data for c in mesh.cells if c.type == "hexahedron"])
    # cell centres in voxel units
    idx = np.floor(mesh.points[hexes].mean(axis=1) / model.l0 + 1e-9).astype(int)
    solid = np.zeros(model.shape, dtype=bool)
    solid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return solid


def smallest_stable(
    rows: list[dict[str, str]], last_step: int | None = None
) -> dict[str, str] | None:
    """The history row of the smallest design judged stable (fewest design voxels, then the
    earliest step) among steps ``0..last_step`` (all if None), or None if none is stable."""
    stable = [
        r
        for r in rows
        if r.get("stable") == "True" and (last_step is None or int(r["step"]) <= last_step)
    ]
    return min(stable, key=lambda r: (int(r["design_solid"]), int(r["step"])), default=None)


#: The history columns that hold numbers (or nothing): a row with text there is damage.
_NUMERIC_FIELDS = (
    "solid",
    "design_solid",
    "volume_ratio",
    "compliance_J",
    "strain_energy_J",
    "analysis_s",
    "update_s",
    "output_s",
    "failure_load_factor",
    "state_load_factor",
    "lowest_eigenvalue",
    "judge_solves",
    "judge_s",
)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_history(path: Path) -> list[dict[str, str]]:
    """The rows of ``history.csv``; a damaged file gives the rows before the damage (logged).

    Raises
    ------
    voxel.untrusted.FileRefused
        Not a regular file, larger than :data:`voxel.untrusted.MAX_TEXT_BYTES`, or a header
        that is not a run's (a column the tool does not write).
    """
    path = Path(path)
    if not path.exists():
        return []
    text = untrusted.read_bytes(path, "run history", untrusted.MAX_TEXT_BYTES).decode(
        "utf-8", errors="replace"
    )
    rows: list[dict[str, str]] = []
    # as the file was written: a quoted note may hold a newline
    reader = csv.DictReader(pyio.StringIO(text, newline=""))
    try:
        header = reader.fieldnames or []
    except csv.Error as exc:
        raise untrusted.FileRefused(
            path, f"not a run history: its header does not parse ({exc})"
        ) from None
    unknown = [f for f in header if f not in HISTORY_FIELDS]
    what = (
        "columns " + ", ".join(map(repr, unknown[:3])) + " are not "
        if unknown
        else "no step column in "
    )
    untrusted.require(
        not unknown and "step" in header, path, f"not a run history: {what}its header"
    )
    try:
        for row in reader:
            if None in row or any(v is None for v in row.values()):  # a cut or garbled line
                raise csv.Error(f"row {len(rows) + 1} is incomplete or has extra fields")
            if not (row["step"].isascii() and row["step"].isdigit()):
                raise csv.Error(
                    f"row {len(rows) + 1} has the step {row['step'][:20]!r}, not a step number"
                )
            bad = next((k for k in _NUMERIC_FIELDS if row.get(k) and not _is_number(row[k])), None)
            if bad is not None:
                raise csv.Error(f"row {len(rows) + 1} has {bad} = {row[bad][:20]!r}, not a number")
            rows.append(row)
    except csv.Error as exc:
        log.warning(
            "%s is damaged after row %d (%s); the rows after it are dropped", path, len(rows), exc
        )
    return rows


def truncate_history(path: Path, n_rows: int) -> None:
    """Keep the header and the rows of steps ``0 .. n_rows - 1`` (rows of the steps after the
    checkpoint are dropped: those steps are done again).

    Raises
    ------
    RunFolderError
        ``n_rows`` negative: no row of a step the checkpoint accounts for is ever dropped.
    """
    if n_rows < 0:
        raise RunFolderError(f"{path}: a checkpoint cannot account for {n_rows} history rows")
    rows = read_history(path)
    if len(rows) < n_rows:
        log.warning(
            "%s holds %d rows where the checkpoint accounts for %d: the rows of steps %d-%d are "
            "missing (kept as they are)",
            path,
            len(rows),
            n_rows,
            len(rows),
            n_rows - 1,
        )
    with io.atomic_path(
        path
    ) as tmp:  # a fresh temporary file (never one a link points to), renamed onto the history
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=HISTORY_FIELDS)
            w.writeheader()
            w.writerows(rows[:n_rows])


def _digest(payload: dict[str, np.ndarray]) -> str:
    """SHA-256 over the members' names, dtypes, shapes and bytes (sorted by name)."""
    h = hashlib.sha256()
    for k in sorted(payload):
        a = np.ascontiguousarray(payload[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_checkpoint(
    path: Path, state: dict[str, Any], response: Response | None, arrays: dict[str, np.ndarray]
) -> None:
    """Write ``checkpoint.npz`` atomically: JSON state, arrays, the last response (the warm
    start) and their SHA-256; the checkpoint it replaces becomes :data:`PREVIOUS`."""
    path = Path(path)
    payload: dict[str, Any] = {f"a_{k}": v for k, v in arrays.items() if v is not None}
    payload["state"] = np.array(json.dumps(state))
    if response is not None:
        payload |= {
            "r_u": response.u,
            "r_e": response.element_energy,
            "r_scalars": np.array(
                [
                    response.compliance,
                    response.strain_energy,
                    response.load_factor,
                    float(response.converged),
                ]
            ),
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


#: What a checkpoint's members must be before any is read (:func:`voxel.untrusted.read_npz`):
#: the JSON state, the design, its checksum; every other member a plain numeric or text array,
#: whose shapes :func:`check_state` then checks against the design's grid.
_MEMBERS = {"state": untrusted.Member("U", ndim=0), "a_solid": untrusted.Member("biuf", ndim=3)}
_OPTIONAL = {"sha256": untrusted.Member("U", ndim=0)}
_OTHER = untrusted.Member("biufU", finite=False)
#: The file names a checkpoint's state may hold: the designs at the target and the VTU series,
#: relative to the run folder (a state naming ``../x`` is refused: nothing outside is read).
_DESIGN_FILE = re.compile(r"designs/step_\d{4,}\.npz")
_FIELD_FILE = re.compile(r"step_\d{4,}\.vtu")


_is_int, _is_num = untrusted.is_int, untrusted.is_number


def _is_float(v: Any) -> bool:  # noqa: ANN401  (a design's compliance: NaN where its analysis failed)
    return untrusted.is_number(v, finite=False)


def _need(path: Path, ok: bool, what: str) -> None:
    """Refuse the checkpoint at ``path`` unless ``ok``, naming ``what`` is at fault."""
    untrusted.require(ok, path, f"its state is not a run state: {what}")


def _check_state_counters(state: Any, path: Path) -> None:  # noqa: ANN401
    """Refuse a state that is not an object with the fields every run state has.

    Checks each field's type, then the step counts and the history rows against the step.
    """

    def need(ok: bool, what: str) -> None:
        _need(path, ok, what)

    need(isinstance(state, dict), f"a {type(state).__name__}, not an object")
    for key, test, kind in (
        ("step", _is_int, "an integer"),
        ("reached_target", lambda v: isinstance(v, bool), "true or false"),
        ("steps_after_target", _is_int, "an integer"),
        ("finished", lambda v: isinstance(v, bool), "true or false"),
        ("stop_reason", lambda v: isinstance(v, str), "a string"),
        ("history_rows", _is_int, "an integer"),
        ("targets", lambda v: isinstance(v, list), "a list"),
        ("pvd", lambda v: isinstance(v, list), "a list"),
        ("times", lambda v: isinstance(v, dict), "an object"),
    ):
        need(key in state, f"no {key!r}")
        need(test(state[key]), f"{key!r} must be {kind}, got {state[key]!r:.60}")
    step = state["step"]
    need(
        step >= 0 and state["steps_after_target"] >= 0,
        f"step {step}, steps after the target {state['steps_after_target']}",
    )
    # the driver writes one history row per step before its checkpoint: any other count would
    # make a resume keep rows of steps it will redo, or drop rows of steps it will not
    need(
        state["history_rows"] == step,
        f"history_rows {state['history_rows']} is not its step {step}",
    )


def _check_state_records(state: dict[str, Any], path: Path) -> None:
    """Refuse a state whose designs at the target, best, field series or times are malformed."""

    def need(ok: bool, what: str) -> None:
        _need(path, ok, what)

    step = state["step"]
    for t in state["targets"]:
        need(
            isinstance(t, dict)
            and _is_int(t.get("step"))
            and 0 <= t["step"] < step
            and isinstance(t.get("hash"), str)
            and _is_float(t.get("compliance"))
            and isinstance(t.get("converged"), bool)
            and isinstance(t.get("file"), str)
            and _DESIGN_FILE.fullmatch(t["file"]) is not None
            and (t.get("stable") is None or isinstance(t["stable"], bool))
            and (t.get("failure_load_factor") is None or _is_float(t["failure_load_factor"])),
            f"a design at the target {t!r:.80}",
        )
    need("best" in state, "no 'best'")
    best = state["best"]
    need(
        best is None
        or (
            isinstance(best, dict) and _is_int(best.get("step")) and _is_num(best.get("compliance"))
        ),
        f"best {best!r:.80}",
    )
    for e in state["pvd"]:
        need(
            isinstance(e, (list, tuple))
            and len(e) == 2
            and _is_num(e[0])
            and isinstance(e[1], str)
            and _FIELD_FILE.fullmatch(e[1]) is not None,
            f"a field series entry {e!r:.80}",
        )
    need(
        all(isinstance(k, str) and _is_num(v) for k, v in state["times"].items())
        and all(k in state["times"] for k in ("analysis", "update", "output")),
        f"times {state['times']!r:.80}",
    )


def _check_state_optional(state: dict[str, Any], path: Path) -> None:
    """Refuse a state whose optional fields (those of later versions), where present, are wrong."""
    step = state["step"]
    for key, test, kind in (
        ("eta", _is_num, "a number"),
        ("failed_removals", lambda v: _is_int(v) and v >= 0, "a count"),
        ("trial", lambda v: isinstance(v, bool), "true or false"),
        ("first_stop", lambda v: isinstance(v, str), "a string"),
        ("mu_floor", lambda v: v is None or _is_num(v), "a number"),
        ("min_stable", lambda v: v is None or (_is_int(v) and v >= 0), "a count"),
        ("second_from", lambda v: v is None or (_is_int(v) and 0 <= v <= step), "a step"),
        ("fixed_config", lambda v: v is None or isinstance(v, dict), "an object"),
    ):
        if key in state:
            _need(path, test(state[key]), f"{key!r} must be {kind}, got {state[key]!r:.60}")


def _check_array_shapes(arrays: dict[str, np.ndarray], path: Path) -> tuple[int, ...]:
    """Refuse arrays not of the design's grid (cells or nodes), masks not masks, fields not floats.

    Returns
    -------
    tuple of int
        The node grid, ``(nx + 1, ny + 1, nz + 1)`` of the design's ``(nx, ny, nz)`` cells.
    """
    grid = arrays["solid"].shape
    nodes = tuple(n + 1 for n in grid)
    shapes = {
        "solid": grid,
        "protected": grid,
        "tabu": grid,
        "stable_solid": grid,
        "tried_adds": grid,
        "prev_filtered": grid,
        "stable_alpha": grid,
        "prev_mode": nodes + (3,),
        "path_linear": nodes + (3,),
        "path_active": nodes,
        "backend_mg_lmax_source": grid,
        "backend_pc_solid": grid,
    }
    for key, shape in shapes.items():
        if key in arrays:
            _need(
                path,
                arrays[key].shape == shape,
                f"its {key!r} has shape {arrays[key].shape}, the design's grid needs {shape}",
            )
            if key in (
                "solid",
                "protected",
                "tabu",
                "stable_solid",
                "tried_adds",
                "path_active",
                "backend_mg_lmax_source",
                "backend_pc_solid",
            ):
                untrusted.mask(arrays[key], path, key)
            else:
                _need(
                    path,
                    arrays[key].dtype.kind == "f",
                    f"its {key!r} is {arrays[key].dtype}, not floats",
                )
    return nodes


def _check_parent_path(arrays: dict[str, np.ndarray], nodes: tuple[int, ...], path: Path) -> None:
    """Refuse a parent path that is not whole: its loads and ``k`` node fields of ``nodes``."""

    def need(ok: bool, what: str) -> None:
        _need(path, ok, what)

    path_keys = [k for k in arrays if k.startswith("path_")]
    if path_keys:  # the parent path: all of it or none (stability.ParentPath.arrays)
        for key in ("path_loads", "path_states", "path_rates", "path_linear", "path_active"):
            need(key in arrays, f"its parent path has no {key!r}")
        need(
            arrays["path_loads"].ndim == 1
            and arrays["path_loads"].dtype.kind == "f"
            and len(arrays["path_loads"]) >= 1,
            "its 'path_loads'",
        )
        k = len(arrays["path_loads"]) - 1
        for key in ("path_states", "path_rates"):
            need(
                arrays[key].shape == (k,) + nodes + (3,) and arrays[key].dtype.kind == "f",
                f"its {key!r} is not {k} node fields of the design's grid",
            )


def _check_held_backend(arrays: dict[str, np.ndarray], path: Path) -> None:
    """Refuse a held preconditioner or multigrid estimate that comes without its other part."""
    if "backend_pc_solid" in arrays or "backend_pc_kind" in arrays:
        _need(
            path,
            "backend_pc_solid" in arrays
            and arrays.get("backend_pc_kind", np.zeros(0)).dtype.kind == "U",
            "its held preconditioner's design",
        )
    if "backend_mg_lmax" in arrays or "backend_mg_lmax_source" in arrays:
        _need(
            path,
            "backend_mg_lmax_source" in arrays
            and arrays.get("backend_mg_lmax", np.zeros(0)).shape == (1,),
            "its held multigrid estimate",
        )


def check_state(state: Any, arrays: dict[str, np.ndarray], path: Path) -> None:  # noqa: ANN401, C901
    """Refuse a checkpoint whose state or arrays are not what :func:`save_checkpoint` writes.

    The checksum catches damage; this catches a well-formed but wrong state (fields missing or
    of the wrong type, an impossible step or history count, file names outside the run folder,
    arrays of another grid).

    Raises
    ------
    voxel.untrusted.FileRefused
        Naming the first field at fault (a ``ValueError``: a resume falls back to the previous
        generation, as for damage).
    """
    _check_state_counters(state, path)
    _check_state_records(state, path)
    _check_state_optional(state, path)
    nodes = _check_array_shapes(arrays, path)
    _check_parent_path(arrays, nodes, path)
    _check_held_backend(arrays, path)


def _read_checkpoint(path: Path) -> tuple[dict[str, Any], Response | None, dict[str, np.ndarray]]:
    members = untrusted.read_npz(path, "checkpoint", _MEMBERS, optional=_OPTIONAL, other=_OTHER)
    stored = members.pop("sha256", None)
    if stored is not None and str(stored) != _digest(members):
        raise ValueError("its checksum does not match its contents")
    # json.dumps writes a NaN compliance as NaN
    state = untrusted.loads_json(str(members["state"]), path, "checkpoint's state", allow_nan=True)
    arrays = {k[2:]: v for k, v in members.items() if k.startswith("a_")}
    # the design's and the other masks' values too: the driver takes them as bool
    check_state(state, arrays, path)
    response = None
    if "r_u" in members:
        nodes = tuple(n + 1 for n in arrays["solid"].shape)
        untrusted.require(
            "r_e" in members
            and members["r_u"].shape == nodes + (3,)
            and members["r_e"].shape == arrays["solid"].shape,
            path,
            "its state is not a run state: the last response is not of the design's grid",
        )
        untrusted.require(
            members.get("r_scalars", np.zeros(0)).shape == (4,),
            path,
            "its state is not a run state: the last response's scalars",
        )
        untrusted.require(
            bool(np.isfinite(members["r_u"]).all()),
            path,
            "its state is not a run state: the last response's displacements are not finite",
        )
        c, u_, lf, conv = members["r_scalars"]
        active = members.get("r_active")
        if active is not None:
            untrusted.require(
                active.shape == nodes,
                path,
                "its state is not a run state: the last response's active nodes",
            )
            active = untrusted.mask(active, path, "r_active")
        response = Response(
            u=members["r_u"],
            element_energy=members["r_e"],
            compliance=float(c),
            strain_energy=float(u_),
            load_factor=float(lf),
            converged=bool(conv),
            info={"restored": True},
            active=active,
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
        except (
            DAMAGED
        ) as exc:  # said once: in the warning of a fallback, or in the error if none reads
            problems.append(
                f"{p.name} is damaged ({type(exc).__name__}: {str(exc).removeprefix(f'{p}: ')})"
            )
            continue
        if p is prev:
            log.warning(
                "%s: %s; resuming from %s (step %s)",
                path.parent,
                problems[0],
                PREVIOUS,
                state["step"],
            )
        state["_source"] = p.name
        return state, response, arrays
    raise RunFolderError(
        f"{path.parent}: {'; '.join(problems)}: no good checkpoint is left, so the run cannot be "
        f"resumed; start it again (hmps-topopt run CONFIG -o {path.parent} --force)"
    )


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
    links = sorted(n for n in RUN_ENTRIES if (run / n).is_symlink())
    if links:  # a run writes into these: through a link it would write outside its folder
        raise RunFolderError(
            f"{run}: {', '.join(links)} {'is a link' if len(links) == 1 else 'are links'}; a run "
            "folder's own files and folders "
            "may not be links (a run would write through them, outside its folder)"
        )
    try:
        fd = os.open(run / LOCK, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError as exc:
        raise RunFolderError(f"{run}: cannot open its lock file {LOCK} ({exc.strerror})") from None
    fh = os.fdopen(fd, "r+")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        who = fh.read().strip() or "another process"
        fh.close()
        raise RunFolderError(
            f"{run}: the run folder is in use ({who}); wait for that run to end or stop it (a "
            "crashed run leaves no lock)"
        ) from None
    try:
        fh.seek(0)
        fh.truncate()
        fh.write(
            f"pid {os.getpid()}, since {datetime.datetime.now().isoformat(timespec='seconds')}\n"
        )
        fh.flush()
        yield
    finally:
        fh.close()  # releases the flock


def save_fields(
    run: Path, step: int, model: VoxelModel, response: Response, series: io.PVDSeries
) -> None:
    """``fields/step_NNNN.vtu`` (solid voxels) and its entry in ``fields/series.pvd``."""
    vtu = run / "fields" / f"step_{step:04d}.vtu"
    io.write_vtu(vtu, model, response, solid_only=True)
    rel = vtu.name
    series.entries = [e for e in series.entries if e[1] != rel]  # a resumed step writes it again
    series.add(step, vtu)
