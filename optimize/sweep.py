"""Sweeps: a grid of configurations, one run folder per point, run serially or on Dask.

A sweep file (TOML) names a base configuration and the points::

    base = "clamped_beam_finite.toml"        # a path (relative to the sweep file), or inline:
    # [base.model] problem = "clamped_beam" ... (the tables of a configuration)

    [grid]                                    # every combination of these values ...
    "solver.load_factor" = [1000.0, 1500.0]
    "model.scale" = [0.25, 0.5]

    # ... or an explicit list instead of [grid]:
    # [[point]]
    # "solver.load_factor" = 1000.0
    # "model.scale" = 0.25

Each point is the base with its dotted keys set, validated as a configuration before anything
runs (an unknown key, an empty grid, a value the configuration refuses: one line naming the
point and the key).  Its run folder is ``DIR/points/NAME``, ``NAME`` derived from its values
(:func:`point_name`: the same file gives the same names).  ``DIR/summary.csv`` and
``summary.md`` have a row per point (its values, status, best C, certified margin, volume,
steps, wall time, the error line of a failed point) and are rewritten as points start and
finish, so the state of a sweep can be read from its folder at any moment; ``DIR/sweep_*.png`` plot
best C
against the numeric axes.

Running the same sweep again skips finished points and resumes unfinished ones from their
checkpoints (:func:`optimize.driver.run_in_folder` with ``resume``); a point that fails is
recorded (``DIR/points/NAME/failed.json``) and the others go on.  Points are independent runs:
:func:`run_sweep` runs them in this process one after another, or through a Dask
``distributed`` client (``--workers N``: a ``LocalCluster``; ``--scheduler ADDRESS``: an existing
cluster), whose scheduler hands the point of a worker that died to another worker, which
resumes it from its checkpoint.  docs/sweeps.md.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import itertools
import json
import logging
import math
import os
import re
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from voxel import initial, untrusted
from voxel.config import MAX_CONFIG_BYTES, Config, ConfigError, dumps, from_data

from . import runfolder

log = logging.getLogger(__name__)

#: Tables a dotted key of a sweep may start with (those of a configuration).
TABLES = ("model", "material", "solver", "optimizer")
#: A point's folder name keeps its readable part up to this length (the rest goes into the hash).
NAME_MAX = 80
#: The most points a sweep may have.  Each point is validated (its configuration built) before
#: anything runs, at ~1 ms and a few kB a point, and each is a CA-IESO run of minutes to hours:
#: 1 000 points is weeks of a machine's time.  A grid above it is refused from its list lengths
#: alone, before one combination is made.
MAX_POINTS = 1000
#: Marker of a point whose run raised (its error line, exit status and time).
FAILED = "failed.json"
#: The summary's columns after the axes.
COLUMNS = ("point", "status", "best_C_J", "margin", "volume", "steps", "wall_s", "error")


class SweepError(ConfigError):
    """A sweep file that cannot be run: the message names the file, the point and the key."""


@dataclass(frozen=True)
class Point:
    """One point of a sweep: its dotted values, its validated configuration and folder name."""

    values: dict[str, Any]
    config: Config
    name: str


@dataclass(frozen=True)
class Sweep:
    """A parsed, validated sweep: its points in order, and the axes (dotted keys) they vary."""

    source: str
    axes: tuple[str, ...]
    points: tuple[Point, ...] = field(default_factory=tuple)


def is_sweep(data: dict[str, Any]) -> bool:
    """Whether parsed TOML is a sweep file (it has ``base`` and ``grid`` or ``point``)."""
    return "base" in data and ("grid" in data or "point" in data)


def _set(data: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = data
    for k in keys[:-1]:
        node = node.setdefault(k, {})
        if not isinstance(node, dict):
            raise KeyError(dotted)
    node[keys[-1]] = value


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.12g}"
    if isinstance(v, str):
        return Path(v).stem if ("/" in v or "." in v) else v
    return str(v)


def point_name(values: dict[str, Any]) -> str:
    """A point's folder name: ``key=value`` pairs (the last part of each dotted key), safe for a
    file name, and a hash of the exact values (so two points never share a folder and the same
    values always give the same name)."""
    readable = "_".join(f"{k.split('.')[-1]}={_fmt(v)}" for k, v in values.items())
    readable = re.sub(r"[^A-Za-z0-9=._+-]", "-", readable)[:NAME_MAX]
    digest = hashlib.sha1(json.dumps(values, sort_keys=True).encode()).hexdigest()[:8]
    return f"{readable}-{digest}" if readable else digest


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file: every point's configuration is built before anything runs.

    Raises
    ------
    SweepError
        An unreadable file, no base, an empty grid, an unknown key, a value a configuration
        refuses (naming the point).
    """
    path = Path(path)
    try:
        data = untrusted.read_toml(path, "sweep file", MAX_CONFIG_BYTES)
    except untrusted.FileRefused as exc:
        raise SweepError(str(exc)) from None
    return parse_sweep(data, str(path))


def parse_sweep(data: dict[str, Any], source: str) -> Sweep:
    """:func:`load_sweep` of parsed TOML (``source`` names it, and relative paths are read from its
    folder)."""
    unknown = [k for k in data if k not in ("base", "grid", "point")]
    if unknown:
        raise SweepError(
            f"{source}: unknown key {unknown[0]!r}; a sweep file has base, [grid] or [[point]]"
        )
    if "base" not in data:
        raise SweepError(f'{source}: missing base = "CONFIG.toml" (or [base.model] ... tables)')
    if ("grid" in data) == ("point" in data):
        raise SweepError(
            f"{source}: give exactly one of [grid] (every combination) or [[point]] (a list)"
        )
    folder = Path(source).parent
    base = data["base"]
    if isinstance(base, str):
        base_path = Path(base) if Path(base).is_absolute() else folder / base
        if not base_path.exists():
            raise SweepError(f"{source}: base: no such configuration file {base_path}")
        try:
            base_data = untrusted.read_toml(base_path, "configuration file", MAX_CONFIG_BYTES)
        except untrusted.FileRefused as exc:
            raise SweepError(f"{source}: base: {exc}") from None
        base_source = str(base_path)
    elif isinstance(base, dict):
        base_data, base_source = base, source
    else:
        raise SweepError(
            f"{source}: base must be a configuration file name or tables, got {base!r}"
        )
    if "grid" in data:
        grid = data["grid"]
        if not isinstance(grid, dict) or not grid:
            raise SweepError(f'{source}: [grid] is empty: give at least one "table.key" = [values]')
        for k, v in grid.items():
            if not isinstance(v, list) or not v:
                raise SweepError(
                    f"{source}: [grid] {k!r} must be a non-empty list of values, got {v!r}"
                )
        axes = tuple(grid)
        count = math.prod(len(grid[a]) for a in axes)
        if count > MAX_POINTS:
            sizes = " x ".join(str(len(grid[a])) for a in axes)
            raise SweepError(
                f"{source}: [grid] makes {count} points ({sizes}), more than the {MAX_POINTS} a "
                "sweep may have; split it into several sweep files"
            )
        combos = [dict(zip(axes, vals)) for vals in itertools.product(*(grid[a] for a in axes))]
    else:
        pts = data["point"]
        if not isinstance(pts, list) or not pts or not all(isinstance(p, dict) and p for p in pts):
            raise SweepError(f'{source}: [[point]] must be a list of tables of "table.key" = value')
        if len(pts) > MAX_POINTS:
            raise SweepError(
                f"{source}: {len(pts)} [[point]] tables, more than the {MAX_POINTS} a sweep may "
                "have; split it into several sweep files"
            )
        axes = tuple(dict.fromkeys(k for p in pts for k in p))
        combos = [dict(p) for p in pts]
    for a in axes:
        if a.split(".")[0] not in TABLES or "." not in a:
            raise SweepError(
                f"{source}: {a!r} is not a dotted key of a configuration table "
                f"({', '.join(t + '.KEY' for t in TABLES)})"
            )
    points, names = [], set()
    for i, values in enumerate(combos, 1):
        d = copy.deepcopy(base_data)
        label = ", ".join(f"{k} = {v!r}" for k, v in values.items())
        try:
            for k, v in values.items():
                _set(d, k, v)
        except KeyError as exc:
            raise SweepError(
                f"{source}: point #{i} ({label}): {exc.args[0]!r} is not a key of a table"
            ) from None
        try:
            cfg = from_data(d, base_source)
            # a model that cannot be built at all (e.g. a scale too small) fails here, before
            # anything runs
            cfg.model_shape()
        except ConfigError as exc:
            raise SweepError(
                f"{source}: point #{i} ({label}): {str(exc).removeprefix(base_source + ': ')}"
            ) from None
        _check_start_file(source, i, label, cfg.optimizer.initial, values, base_source)
        name = point_name(values)
        if name in names:
            raise SweepError(f"{source}: point #{i} ({label}) repeats an earlier point")
        names.add(name)
        points.append(Point(values, cfg, name))
    return Sweep(source, axes, tuple(points))


def _check_start_file(
    source: str, i: int, label: str, start: str, values: dict[str, Any], base_source: str
) -> None:
    """A point's start file that does not exist fails the sweep before anything runs, saying
    where it was looked for: a relative ``optimizer.initial`` is read from the *base*
    configuration's folder (as in the base file itself), which a user may take for the sweep
    file's; a file of that name beside the sweep file is named as the likely intent."""
    if not initial.is_file(start):
        return
    if Path(start).exists():
        # a device, a FIFO or a folder under a start's name is refused now, not in a worker hours
        # later
        try:
            untrusted.regular_file(start, "start file", untrusted.MAX_BINARY_BYTES)
        except untrusted.FileRefused as exc:
            raise SweepError(
                f"{source}: point #{i} ({label}): [optimizer] initial: {exc}"
            ) from None
        return
    given = values.get("optimizer.initial")
    hint = ""
    if isinstance(given, str) and not Path(given).is_absolute() and base_source != source:
        beside = Path(source).parent / given
        hint = (
            "; a relative path is read from the base configuration's folder "
            f"{Path(base_source).parent}"
            + (
                f" (there is a {beside}: give it relative to that folder, or absolute)"
                if beside.exists()
                else ""
            )
        )
    raise SweepError(
        f"{source}: point #{i} ({label}): [optimizer] initial: no such file {start}{hint}"
    )


# -- running one point ---------------------------------------------------------------------------
def run_point(config_text: str, folder: str) -> dict[str, Any]:
    """Run (or resume, or only read back) one point in ``folder``; never raises for the run's own
    failures, which it records in ``folder/failed.json`` and returns.  Picklable arguments and
    result: what a Dask worker is given."""
    from voxel.config import load_text

    from .driver import run_in_folder
    from .faults import exit_status

    folder_p = Path(folder)
    folder_p.mkdir(parents=True, exist_ok=True)
    (folder_p / FAILED).unlink(missing_ok=True)
    t0 = time.perf_counter()
    try:
        cfg = load_text(config_text, str(folder_p / "point.toml"))
        run_in_folder(cfg, folder_p, command=["hmps-topopt", "sweep"], resume=True)
        return {"status": "done", "seconds": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001  (a point's failure is recorded; the sweep goes on)
        known = exit_status(exc)
        status, text = (
            known
            if known is not None
            else (1, f"{type(exc).__name__}: {' '.join(str(exc).split())}")
        )
        record = {
            "status": "failed",
            "exit_status": status,
            "error": text,
            "seconds": time.perf_counter() - t0,
        }
        (folder_p / FAILED).write_text(json.dumps(record))
        log.warning("%s failed: %s", folder_p.name, text)
        return record


# -- the summary ------------------------------------------------------------------------------
def point_row(
    sweep: Sweep, p: Point, out: Path, running: frozenset[str] = frozenset()
) -> dict[str, Any]:
    """A point's row of the summary, read from its folder: status done / failed / running (its
    name in ``running``: what the sweep has handed out and not got back) / pending.  The folder's
    lock is not probed: a probe would hold it for a moment, and a worker starting the point then
    would find its folder in use."""
    folder = out / "points" / p.name
    row: dict[str, Any] = {a: p.values.get(a, "") for a in sweep.axes} | {c: "" for c in COLUMNS}
    row["point"] = p.name
    if (folder / FAILED).exists():
        try:
            rec = untrusted.json_object(folder / FAILED, "point's failure record", 2**20)
            error = rec.get("error", "")
            error = error if isinstance(error, str) else json.dumps(error)[:200]
        except (
            untrusted.FileRefused
        ) as exc:  # the point failed all the same: say so, and why its record is no use
            error = f"unreadable failure record: {exc}"
        row |= {"status": "failed", "error": error}
        return row
    if not (folder / runfolder.CHECKPOINT).exists():
        row["status"] = "running" if p.name in running else "pending"
        return row
    try:
        state, _, _ = runfolder.load_checkpoint(folder / runfolder.CHECKPOINT)
    except (OSError, ValueError, KeyError) as exc:
        row |= {"status": "failed", "error": f"unreadable checkpoint: {exc}"}
        return row
    try:
        hist = runfolder.read_history(folder / "history.csv")
    except untrusted.FileRefused as exc:
        row |= {"status": "failed", "error": f"unreadable history: {exc}"}
        return row
    row["steps"] = len(hist)
    row["wall_s"] = round(
        sum(float(state.get("times", {}).get(k, 0.0)) for k in ("analysis", "update", "output")), 1
    )
    row["status"] = (
        "done" if _finished(folder, state) else ("running" if p.name in running else "pending")
    )
    best = state.get("best")
    if best is not None:
        row["best_C_J"] = float(best["compliance"])
        at = [r for r in hist if int(r["step"]) == int(best["step"])]
        if at:
            row["volume"] = float(at[0]["volume_ratio"])
    elif state.get("finished"):
        row["error"] = str(state.get("stop_reason", ""))
    cert = folder / "certificate.json"
    if cert.exists():
        from .certify import (
            Certificate,  # here: the summary of a sweep without certificates needs no solver
        )

        try:
            row["margin"] = float(Certificate.load(cert).margin)
        except (
            OSError,
            ValueError,
            TypeError,
        ):  # unreadable, not JSON, or not a certificate's fields
            pass
    return row


def write_summary(
    sweep: Sweep, out: Path, running: frozenset[str] = frozenset()
) -> list[dict[str, Any]]:
    """Write ``summary.csv``, ``summary.md`` and the plots from the points' folders (``running``:
    the points being run now); the rows."""
    rows = [point_row(sweep, p, out, running) for p in sweep.points]
    cols = list(sweep.axes) + list(COLUMNS)
    from voxel import io

    with io.atomic_path(out / "summary.csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            w.writerows(rows)
    counts = {
        s: sum(r["status"] == s for r in rows) for s in ("done", "failed", "running", "pending")
    }
    lines = [
        f"# Sweep {sweep.source}",
        "",
        ", ".join(f"{n} {s}" for s, n in counts.items()),
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for r in rows:
        lines.append("| " + " | ".join(_cell(r[c]) for c in cols) + " |")
    plots = _plots(sweep, rows, out)
    lines += [""] + [f"![{p.name}]({p.name})" for p in plots]
    with io.atomic_path(out / "summary.md") as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
    return rows


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v).replace("|", "/")


def _numeric(sweep: Sweep) -> list[str]:
    return [
        a
        for a in sweep.axes
        if all(
            isinstance(p.values.get(a), (int, float)) and not isinstance(p.values.get(a), bool)
            for p in sweep.points
        )
        and len({p.values.get(a) for p in sweep.points}) > 1
    ]


def _plots(sweep: Sweep, rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """Best C against each numeric axis (one line per value of the others), and for each pair of
    numeric axes their plane coloured by best C; none until a point is done."""
    done = [r for r in rows if isinstance(r["best_C_J"], float)]
    axes = _numeric(sweep)
    if not done or not axes:
        return []
    from .pictures import plt, save_png

    paths = []
    for a in axes:
        fig, ax = plt.subplots(figsize=(6, 4))
        others = [b for b in sweep.axes if b != a]
        groups: dict[tuple, list] = {}
        for r in done:
            groups.setdefault(tuple(r[b] for b in others), []).append(r)
        for key, rs in groups.items():
            rs.sort(key=lambda r: r[a])
            ax.plot(
                [r[a] for r in rs],
                [r["best_C_J"] for r in rs],
                "o-",
                label=", ".join(f"{b.split('.')[-1]} {_cell(v)}" for b, v in zip(others, key))
                or None,
            )
        ax.set_xlabel(a)
        ax.set_ylabel("best C [J]")
        ax.set_yscale("log")
        if others:
            ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(save_png(fig, out / f"sweep_{a.split('.')[-1]}.png"))
    for a, b in itertools.combinations(axes, 2):
        fig, ax = plt.subplots(figsize=(6, 4.5))
        sc = ax.scatter(
            [r[a] for r in done],
            [r[b] for r in done],
            c=np.log10([r["best_C_J"] for r in done]),
            s=60,
            cmap="viridis",
        )
        failed = [r for r in rows if r["status"] == "failed"]
        if failed:
            ax.scatter(
                [r[a] for r in failed],
                [r[b] for r in failed],
                marker="x",
                color="red",
                label="failed",
            )
            ax.legend(fontsize=7)
        fig.colorbar(sc, label="log10 best C [J]")
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        fig.tight_layout()
        paths.append(save_png(fig, out / f"sweep_{a.split('.')[-1]}_{b.split('.')[-1]}.png"))
    return paths


def _finished(folder: Path, state: dict[str, Any]) -> bool:
    """A point is done when its run's last steps are in the checkpoint *and* its report is
    written: the report comes after the best design's certificate (at full scale the block's
    took 45 min after the steps), and a sweep stopped in between has a checkpoint that says
    finished and no certificate; running the sweep again resumes such a point, which reloads
    the run and certifies it (a checkpoint alone would count it done, never certified:
    benchmarks/RESULTS.md, "The full-scale initial-shape study")."""
    return bool(state.get("finished")) and (folder / "report.md").exists()


# -- running a sweep --------------------------------------------------------------------------
def check_folder(sweep: Sweep, out: Path) -> None:
    """Refuse a sweep folder whose ``points`` folder, or a point's folder in it, is a link (or not
    a folder): a run would write through it, outside the folder named.

    Raises
    ------
    SweepError
        Naming the first such entry.
    """
    points = Path(out) / "points"
    if points.is_symlink() or (points.exists() and not points.is_dir()):
        raise SweepError(
            f"{points}: a link or a file, not the sweep's own folder of points; remove it, or "
            "choose another sweep folder"
        )
    for p in sweep.points:
        f = points / p.name
        if f.is_symlink() or (f.exists() and not f.is_dir()):
            raise SweepError(
                f"{f}: a link or a file, not the point's own run folder; remove it, or choose "
                "another sweep folder"
            )


def pending(sweep: Sweep, out: Path) -> list[Point]:
    """The points a run of the sweep still has to run or resume (not finished, or failed)."""
    todo = []
    for p in sweep.points:
        folder = out / "points" / p.name
        try:
            state, _, _ = runfolder.load_checkpoint(folder / runfolder.CHECKPOINT)
            finished = _finished(folder, state) and not (folder / FAILED).exists()
        except (OSError, ValueError, KeyError, runfolder.RunFolderError):
            finished = False
        if not finished:
            todo.append(p)
    return todo


def run_sweep(
    sweep: Sweep, out: Path, client: Any = None, progress: Callable[[str], None] | None = None
) -> list[dict[str, Any]]:
    """Run the unfinished points of ``sweep`` into ``out`` (serially, or on ``client``: a Dask
    ``distributed.Client``); the summary is rewritten after each point.  Returns its rows."""
    out = Path(out)
    check_folder(sweep, out)
    (out / "points").mkdir(parents=True, exist_ok=True)
    say = progress or (lambda s: None)
    todo = pending(sweep, out)
    say(
        f"sweep {sweep.source}: {len(sweep.points)} points, {len(sweep.points) - len(todo)} "
        f"finished, {len(todo)} to run"
    )
    write_summary(sweep, out)
    jobs = {f"point-{p.name}": (p, dumps(p.config), str(out / "points" / p.name)) for p in todo}

    def done(p: Point, res: dict[str, Any]) -> None:
        say(
            f"point {p.name}: {res['status']}"
            + (f" ({res['error']})" if res["status"] == "failed" else "")
            + f", {res['seconds']:.1f} s"
        )

    if client is None:
        for p, text, folder in jobs.values():
            say(f"point {p.name}: running")
            write_summary(sweep, out, frozenset({p.name}))
            done(p, run_point(text, folder))
            write_summary(sweep, out)
    else:
        out_now: frozenset[str] = frozenset()

        def handed(keys: set[str]) -> None:
            # the summary is rewritten whenever the points out change: from the start, and as
            # each point finishes (its folder is written by then: it shows as done)
            nonlocal out_now
            out_now = frozenset(jobs[k][0].name for k in keys)
            write_summary(sweep, out, out_now)

        for key, res, exc in completed(
            client, run_point, {k: (text, folder) for k, (_, text, folder) in jobs.items()}, handed
        ):
            p = jobs[key][0]
            if exc is not None:  # a worker lost beyond its retries: recorded, the others go on
                res = {
                    "status": "failed",
                    "error": f"{type(exc).__name__}: {exc}",
                    "seconds": math.nan,
                }
                (out / "points" / p.name).mkdir(parents=True, exist_ok=True)
                (out / "points" / p.name / FAILED).write_text(json.dumps(res))
                # the failure is recorded after the hand-out's rewrite
                write_summary(sweep, out, out_now)
            done(p, res)
    return write_summary(sweep, out)


def completed(
    client: Any,
    fn: Callable[..., Any],
    calls: dict[str, tuple],
    handed_out: Callable[[set[str]], None] | None = None,
) -> Iterator[tuple[str, Any, BaseException | None]]:
    """``fn(*args)`` for each ``key: args`` of ``calls`` as one task on ``client`` (retried twice
    if its worker dies); yields ``(key, result, None)`` or ``(key, None, error)`` as they finish.
    What a sweep's points and a study's plan both run through.

    On a local cluster of :func:`local_client` the tasks are handed out in the order of
    ``calls``, one per worker thread, the next when one finishes: Dask assigns a group of at
    most twice as many tasks as threads to workers at once, round-robin (they are not
    "root-ish"), so a short point could wait behind a long one on a busy worker while another
    worker took a later point (the full-scale initial-shape sweep's frustum queued behind the
    small design's 45-min certificate: benchmarks/RESULTS.md, "The full-scale initial-shape
    study").  On an existing cluster (``--scheduler``)
    every task is submitted at once: its scheduler, and an adaptive cluster's scaling, see them all.
    ``handed_out`` is called with the keys handed out and not yet finished, whenever they change.
    """
    from distributed import as_completed

    limit = in_flight(client)
    queue = list(calls.items())
    submit = lambda key, args: client.submit(fn, *args, key=key, pure=False, retries=2)  # noqa: E731
    first, queue = (queue, []) if limit is None else (queue[:limit], queue[limit:])
    futures = {submit(key, args): key for key, args in first}
    out = set(futures.values())
    tell = handed_out or (lambda keys: None)
    tell(set(out))
    running = as_completed(list(futures))
    for fut in running:
        out.discard(futures[fut])
        if queue:
            key, args = queue.pop(0)
            nxt = submit(key, args)
            futures[nxt] = key
            running.add(nxt)
            out.add(key)
        tell(set(out))
        try:
            yield futures[fut], fut.result(), None
        except Exception as exc:  # noqa: BLE001  (the caller records or raises it)
            yield futures[fut], None, exc


def in_flight(client: Any) -> int | None:
    """How many tasks :func:`completed` keeps handed out at once: the worker threads of a local
    cluster this process started (:func:`local_client`), None (all at once) for any other."""
    from distributed import LocalCluster

    if not isinstance(getattr(client, "cluster", None), LocalCluster):
        return None
    cluster = client.cluster
    # the spec: workers still starting count
    return max(1, sum(client.nthreads().values()), len(getattr(cluster, "worker_spec", {})))


def worker_threads(workers: int, cores: int | None = None) -> int:
    """Numba threads per worker so that workers x threads = cores (at least 1)."""
    cores = cores or os.cpu_count() or 1
    return max(1, cores // max(1, workers))


def local_client(workers: int, threads: int | None = None) -> Any:
    """A Dask ``Client`` on a ``LocalCluster`` of ``workers`` processes of one task each, their
    numba (and BLAS) threads set to ``threads`` (default: cores / workers)."""
    from distributed import Client, LocalCluster

    t = threads or worker_threads(workers)
    env = {
        "NUMBA_NUM_THREADS": str(t),
        "OMP_NUM_THREADS": str(t),
        "OPENBLAS_NUM_THREADS": str(t),
        "MKL_NUM_THREADS": str(t),
    }
    cluster = LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, env=env, dashboard_address=None
    )
    return Client(cluster)


def connect(
    workers: int | None, threads: int | None, scheduler: str | None, quiet: bool = True
) -> Any:
    """A Dask client: a :func:`local_client` of ``workers``, or one of the cluster at ``scheduler``.

    Raises
    ------
    ConfigError
        Both ``workers`` and ``scheduler``, ``workers`` < 1, or Dask not installed.
    """
    if workers is not None and scheduler is not None:
        raise ConfigError(
            "give --workers N (a local cluster) or --scheduler ADDRESS (an existing one), not both"
        )
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise ConfigError(
            "--workers / --scheduler need Dask: pip install 'hmps-topopt[dask]' (dask, distributed)"
        ) from None
    if quiet:  # distributed logs every worker's start and stop at INFO
        logging.getLogger("distributed").setLevel(logging.WARNING)
    if scheduler is not None:
        from distributed import Client

        return Client(scheduler, timeout=30)
    return local_client(int(workers or 1), threads)


def disconnect(client: Any) -> None:
    """Close a client of :func:`connect` (and its local cluster, if it started one)."""
    cluster = getattr(client, "cluster", None)
    client.close()
    if cluster is not None:
        cluster.close()


def check_shared_folder(client: Any, out: Path) -> None:
    """Each worker must see ``out`` (a shared file system): a token written here is read there.

    Raises
    ------
    SweepError
        Naming the workers that cannot see it.
    """
    token = out / f".sweep-token-{os.getpid()}"
    secret = hashlib.sha1(f"{time.time()} {os.getpid()}".encode()).hexdigest()
    # a new file: never one a link points to
    fd = os.open(token, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    with os.fdopen(fd, "w") as fh:
        fh.write(secret)
    try:
        seen = client.run(_read_token, str(token))
    finally:
        token.unlink(missing_ok=True)
    blind = [w for w, v in seen.items() if v != secret]
    if blind:
        raise SweepError(
            f"{out}: the workers {', '.join(blind)} cannot see this folder; the run folders must "
            "be on a file system every worker shares"
        )


def _read_token(path: str) -> str:
    try:
        return Path(path).read_text()
    except OSError:
        return ""


__all__ = [
    "Point",
    "Sweep",
    "SweepError",
    "check_folder",
    "check_shared_folder",
    "completed",
    "connect",
    "disconnect",
    "is_sweep",
    "load_sweep",
    "local_client",
    "parse_sweep",
    "pending",
    "point_name",
    "run_point",
    "run_sweep",
    "worker_threads",
    "write_summary",
]
