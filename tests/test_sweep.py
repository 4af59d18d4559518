"""Sweeps: the sweep file's checks, serial and Dask runs that agree to the bit, failures
isolated, a finished sweep not rerun, a killed worker's point resumed elsewhere."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from optimize import sweep as sw
from optimize.cli import main

ROOT = Path(__file__).resolve().parents[1]
#: The quarter beam (scale 0.25, 46 x 15 x 2 voxels), small deformation: ~1-2 s a point
BASE = """[model]
problem = "clamped_beam"
scale = 0.25
[solver]
backend = "hmps"
[optimizer]
volume_ratio = 0.5
removal_rate = 0.05
steps = 2
stop_on_repeat = false
stability = "off"
"""
GRID = """base = "base.toml"
[grid]
"optimizer.volume_ratio" = [0.4, 0.5]
"optimizer.removal_rate" = [0.04, 0.06]
"""


def _files(tmp: Path, grid: str = GRID, base: str = BASE) -> Path:
    (tmp / "base.toml").write_text(base)
    (tmp / "sweep.toml").write_text(grid)
    return tmp / "sweep.toml"


def _numbers(rows: list[dict]) -> list[tuple]:
    return [(r["point"], r["status"], r["best_C_J"], r["volume"], r["steps"]) for r in rows]


def test_bad_sweep_files_are_one_line_errors(tmp_path: Path) -> None:
    cases = [
        ('base = "base.toml"\n[grid]\n', r"\[grid\] is empty"),
        (
            'base = "base.toml"\n[grid]\n"optimizer.volume_ratio" = []\n',
            r"must be a non-empty list",
        ),
        (
            'base = "base.toml"\n[grid]\n"optimizer.volum_ratio" = [0.4]\n',
            r"point #1 \(optimizer.volum_ratio = 0.4\): \[optimizer\] unknown key 'volum_ratio'",
        ),
        (
            'base = "base.toml"\n[grid]\n"optimizer.volume_ratio" = [0.4, 1.5]\n',
            r"point #2 \(optimizer.volume_ratio = 1.5\): \[optimizer\] volume_ratio: must be a "
            r"number in \(0, 1\]",
        ),
        (
            'base = "base.toml"\n[grid]\n"model.scale" = [0.25, 0.001]\n',
            r"point #2 \(model.scale = 0.001\): \[model\]",
        ),
        (
            'base = "base.toml"\n[grid]\n"scale" = [0.25]\n',
            r"'scale' is not a dotted key of a configuration table",
        ),
        (
            'base = "nowhere.toml"\n[grid]\n"model.scale" = [0.25]\n',
            r"base: no such configuration file",
        ),
        ('[grid]\n"model.scale" = [0.25]\n', r"missing base"),
        (
            'base = "base.toml"\n[grid]\n"model.scale" = [0.25]\n[[point]]\n"model.scale" = 0.25\n',
            r"exactly one of \[grid\]",
        ),
        ('base = "base.toml"\ngrids = 1\n', r"unknown key 'grids'"),
    ]
    for text, match in cases:
        with pytest.raises(sw.SweepError, match=match):
            sw.load_sweep(_files(tmp_path, text))
    # and through the CLI: one error line, status 2, nothing run
    assert main(["sweep", str(_files(tmp_path, cases[3][0])), "-o", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out" / "points").exists() or not any(
        (tmp_path / "out" / "points").iterdir()
    )


def test_a_missing_start_file_fails_the_sweep_before_anything_runs_and_says_where_it_looked(
    tmp_path: Path,
) -> None:
    # a point's relative optimizer.initial is read from the base configuration's folder, not
    # the sweep file's (docs/sweeps.md): a start file put beside the sweep file is named
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "base.toml").write_text(BASE)
    # beside the sweep file, where a user may think it is read from
    (tmp_path / "start.npz").write_bytes(b"")
    (tmp_path / "sweep.toml").write_text(
        'base = "sub/base.toml"\n[[point]]\n"optimizer.initial" = "start.npz"\n'
    )
    with pytest.raises(
        sw.SweepError,
        match=(
            r"point #1 .*no such file .*sub.start\.npz; a relative path is read from the base "
            r"configuration's folder .*there is a .*start\.npz"
        ),
    ):
        sw.load_sweep(tmp_path / "sweep.toml")
    assert (
        main(["sweep", str(tmp_path / "sweep.toml"), "-o", str(tmp_path / "out")]) == 2
        and not (tmp_path / "out" / "points").exists()
    )
    # now where it is read from: the sweep file loads (the file is read when the point runs)
    (tmp_path / "sub" / "start.npz").write_bytes(b"")
    assert sw.load_sweep(tmp_path / "sweep.toml").points[0].config.optimizer.initial == str(
        (tmp_path / "sub" / "start.npz").resolve()
    )


def test_a_sweep_on_two_dask_workers_equals_the_serial_one_and_is_not_rerun(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    path = _files(tmp_path)
    names = [p.name for p in sw.load_sweep(path).points]
    # stable, distinct
    assert names == [p.name for p in sw.load_sweep(path).points] and len(set(names)) == 4
    assert main(["sweep", str(path), "-o", str(tmp_path / "serial")]) == 0
    assert (
        main(["sweep", str(path), "-o", str(tmp_path / "dask"), "--workers", "2", "--threads", "1"])
        == 0
    )
    serial = sw.write_summary(sw.load_sweep(path), tmp_path / "serial")
    dask = sw.write_summary(sw.load_sweep(path), tmp_path / "dask")
    # C to the bit
    assert _numbers(serial) == _numbers(dask) and all(r["status"] == "done" for r in serial)
    for n in names:
        a = (tmp_path / "serial" / "points" / n / "best.npz").read_bytes()
        assert a == (tmp_path / "dask" / "points" / n / "best.npz").read_bytes() or _same_design(
            tmp_path, n
        )
    # rerunning the finished sweep does no analysis: every history stays as it was
    stamps = {
        n: (tmp_path / "serial" / "points" / n / "history.csv").stat().st_mtime_ns for n in names
    }
    capsys.readouterr()
    assert main(["sweep", str(path), "-o", str(tmp_path / "serial")]) == 0
    assert "4 finished, 0 to run" in capsys.readouterr().out
    assert stamps == {
        n: (tmp_path / "serial" / "points" / n / "history.csv").stat().st_mtime_ns for n in names
    }
    assert (
        "| done |" in (tmp_path / "serial" / "summary.md").read_text()
        and (tmp_path / "serial" / "sweep_volume_ratio_removal_rate.png").exists()
    )


def test_a_point_stopped_during_its_certificate_is_certified_when_the_sweep_runs_again(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    # a sweep stopped after a point's last step and before its certificate and report (at full
    # scale the block's certificate takes 45 min) left a checkpoint that says finished: the
    # point was counted done and never certified (2026-12-18).  Done now means the report is
    # written; running the sweep again reloads the run (no step is redone) and certifies it.
    base = (
        BASE.replace('stability = "off"\n', "")
        .replace("[solver]\n", "[solver]\nload_factor = 1000.0\n")
        .replace("volume_ratio = 0.5", "volume_ratio = 0.9")
    )
    path = _files(tmp_path, 'base = "base.toml"\n[[point]]\n"solver.load_factor" = 1000.0\n', base)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "-o", str(out)]) == 0
    (folder,) = list((out / "points").iterdir())
    cert = json.loads((folder / "certificate.json").read_text())
    history = (folder / "history.csv").read_text()
    (
        folder / "certificate.json"
    ).unlink()  # as the stop left it: the steps finished, no certificate, no report
    (folder / "report.md").unlink()
    sweep = sw.load_sweep(path)
    assert [p.name for p in sw.pending(sweep, out)] == [folder.name] and sw.point_row(
        sweep, sweep.points[0], out
    )["status"] == "pending"
    capsys.readouterr()
    assert main(["sweep", str(path), "-o", str(out)]) == 0
    assert "0 finished, 1 to run" in capsys.readouterr().out
    again = json.loads((folder / "certificate.json").read_text())
    # the same design certified again, the same search
    assert again["margin"] == cert["margin"] and again["design"] == cert["design"]
    assert (folder / "history.csv").read_text() == history and (
        folder / "report.md"
    ).exists()  # no step redone
    row = sw.point_row(sweep, sweep.points[0], out)
    # the summary's margin is the certificate's
    assert (
        row["status"] == "done" and row["margin"] == cert["margin"] and not sw.pending(sweep, out)
    )


def test_a_local_cluster_takes_the_points_in_the_sweep_files_order() -> None:
    # Dask assigns a small group of tasks to its workers at once, round-robin: with the sweep
    # file's points a (long), b, c, d (short) on 2 workers it queued c behind a and ran d first
    # (the full-scale initial-shape sweep, 2026-12-18).  On a local cluster completed() hands out
    # one task per worker thread in the file's order: c starts when b ends, before d and long
    # before a ends.  Times are wall clock in one process tree; the margins are 0.5-2 s.
    def nap(seconds: float) -> tuple[float, float]:
        import time as t

        t0 = t.time()
        t.sleep(seconds)
        return t0, t.time()

    client = sw.local_client(2, 1)
    try:
        assert sw.in_flight(client) == 2
        seen: list[set[str]] = []  # what the summary is told is out, as it changes
        got = {
            k: r
            for k, r, e in sw.completed(
                client, nap, {"a": (3.0,), "b": (0.5,), "c": (0.5,), "d": (0.5,)}, seen.append
            )
        }
    finally:
        sw.disconnect(client)
    assert (
        seen[0] == {"a", "b"}
        and max(map(len, seen)) == 2
        and seen[-1] == set()
        and {"a", "c"} in seen
    )
    # a and b are handed out together, one per worker: which of the two starts first is a race of
    # milliseconds (CI, stop 37: b 'before' a), so the order asserted is {a, b}, then c, then d.
    start = {k: got[k][0] for k in got}
    assert max(start["a"], start["b"]) < start["c"] < start["d"]  # started in the file's order
    # c took b's worker, not a queue behind a
    assert got["c"][0] < got["a"][1] - 1.0 and got["c"][0] >= got["b"][1] - 0.1


def _same_design(tmp: Path, name: str) -> bool:
    from voxel import io

    return bool(
        (
            io.load_design(tmp / "serial" / "points" / name / "best.npz").solid
            == io.load_design(tmp / "dask" / "points" / name / "best.npz").solid
        ).all()
    )


def test_a_failing_point_is_recorded_and_the_others_go_on(tmp_path: Path) -> None:
    # kinetic damping at Courant 2 diverges (tests/test_faults.py): a solver failure at run time
    grid = (
        'base = "base.toml"\n[[point]]\n"solver.hmps.courant" = 2.0\n"solver.hmps.relaxation" = '
        '"kinetic"\n[[point]]\n"optimizer.volume_ratio" = 0.5\n'
    )
    path = _files(tmp_path, grid)
    assert main(["sweep", str(path), "-o", str(tmp_path / "out")]) == 1
    rows = {r["status"]: r for r in sw.write_summary(sw.load_sweep(path), tmp_path / "out")}
    assert set(rows) == {"failed", "done"} and "diverged" in rows["failed"]["error"]


def test_a_killed_worker_has_its_point_resumed_elsewhere(tmp_path: Path) -> None:
    # one point long enough to kill its worker in the middle; the scheduler gives it to the other
    # worker, which resumes it from the checkpoint: the result equals an uninterrupted run, bit for
    # bit
    from distributed import Client, LocalCluster

    base = BASE.replace("steps = 2", "steps = 16")
    path = _files(
        tmp_path, 'base = "base.toml"\n[[point]]\n"optimizer.removal_rate" = 0.03\n', base
    )
    sweep = sw.load_sweep(path)
    assert main(["sweep", str(path), "-o", str(tmp_path / "whole")]) == 0
    cluster = LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        env={"NUMBA_NUM_THREADS": "1"},
    )
    client = Client(cluster)
    try:
        out = tmp_path / "killed"
        point = sweep.points[0]
        fut = client.submit(
            sw.run_point,
            sw.dumps(point.config),
            str(out / "points" / point.name),
            pure=False,
            retries=2,
        )
        hist = out / "points" / point.name / "history.csv"
        t0 = time.monotonic()
        while not (hist.exists() and len(hist.read_text().splitlines()) > 6):
            assert time.monotonic() - t0 < 120 and not fut.done()
            time.sleep(0.05)
        who = client.who_has(fut)[fut.key] or ()
        pids = client.run(os.getpid)
        running = [w for w, st in client.processing().items() if fut.key in st]
        assert running, (who, pids)
        os.kill(pids[running[0]], signal.SIGKILL)
        assert fut.result(timeout=300)["status"] == "done"
    finally:
        client.close()
        cluster.close()
    a = sw.point_row(sweep, sweep.points[0], tmp_path / "whole")
    b = sw.point_row(sweep, sweep.points[0], out)
    assert (a["best_C_J"], a["steps"], a["volume"]) == (b["best_C_J"], b["steps"], b["volume"])
    import csv

    ha = [
        {k: v for k, v in r.items() if not k.endswith("_s")}
        for r in csv.DictReader(open(tmp_path / "whole" / "points" / point.name / "history.csv"))
    ]
    hb = [{k: v for k, v in r.items() if not k.endswith("_s")} for r in csv.DictReader(open(hist))]
    assert ha == hb


def test_hmps_validate_runs_a_studys_plan_on_dask_and_gives_the_serial_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    # the topology study's two runs (here the quarter beam alone: its 3D block
    # is the same code and minutes longer) run ahead on two workers, then the study reads them back
    import json

    from validation import cli as vcli
    from validation import topology

    monkeypatch.setitem(
        topology.CASES, "smoke", [c for c in topology.CASES["smoke"] if c[0] == "clamped_beam"]
    )
    assert len(topology.plan("smoke", tmp_path / "serial")) == 2
    vcli.main(["topology", "-o", str(tmp_path / "serial")])
    capsys.readouterr()
    vcli.main(["topology", "-o", str(tmp_path / "dask"), "--workers", "2", "--threads", "1"])
    out = capsys.readouterr().out
    # the plan ran on the workers
    assert "2 runs on the Dask cluster" in out and out.count(": done") == 2

    def checks(d: Path) -> list:
        return [
            (c["quantity"], c["ours"], c["passed"])
            for s in json.loads((d / "results.json").read_text())["studies"]
            for c in s["checks"]
        ]

    assert checks(tmp_path / "serial") == checks(tmp_path / "dask") and checks(tmp_path / "serial")


def _write_number(path: str, value: float) -> None:
    """A :class:`validation.executor.CallJob`'s function for the tests: writes ``value`` to
    ``path``."""
    Path(path).write_text(repr(value))


def _two_waves(out: Path) -> list:
    """A plan in two waves: ``a`` and ``b`` at once, then ``c`` (from them) once both exist."""
    from validation.executor import CallJob

    jobs = [
        CallJob(_write_number, (str(out / k), v), out / k, label=k)
        for k, v in (("a", 1.0), ("b", 2.0))
        if not (out / k).exists()
    ]
    if not jobs and not (out / "c").exists():
        jobs = [
            CallJob(
                _write_number,
                (str(out / "c"), float((out / "a").read_text()) + float((out / "b").read_text())),
                out / "c",
                label="c",
            )
        ]
    return jobs


def test_an_executor_runs_a_plan_in_waves_serially_and_on_dask(tmp_path: Path) -> None:
    from validation.executor import Executor

    said: list[str] = []
    (tmp_path / "serial").mkdir()
    assert Executor(progress=said.append).run_plan(lambda: _two_waves(tmp_path / "serial")) == 2
    assert (tmp_path / "serial" / "c").read_text() == "3.0" and said == [
        "  wave 1: a, b",
        "  wave 2: c",
    ]
    client = sw.connect(2, 1, None)
    try:
        (tmp_path / "dask").mkdir()
        said.clear()
        assert (
            Executor(client, progress=said.append).run_plan(lambda: _two_waves(tmp_path / "dask"))
            == 2
        )
        assert (tmp_path / "dask" / "c").read_text() == "3.0" and said.count(
            "  2 runs on the Dask cluster"
        ) == 1
    finally:
        sw.disconnect(client)
    # a plan that gives a job again after it ran would never end: refused
    from validation.executor import CallJob

    with pytest.raises(RuntimeError, match="again after it ran"):
        Executor().run_plan(
            lambda: [
                CallJob(_write_number, (str(tmp_path / "x"), 0.0), tmp_path / "never", label="x")
            ]
        )


def test_the_paper_studys_first_wave_is_its_independent_runs(tmp_path: Path) -> None:
    # nothing has run: the pad rule needs its first width's small design before it can say more,
    # and the bottom-loaded design needs nothing; the cases wait for the pad (planning runs nothing)
    from validation import paper
    from validation.executor import RunJob

    jobs = paper.plan("smoke", tmp_path)
    assert all(isinstance(j, RunJob) for j in jobs) and [
        j.folder.relative_to(tmp_path).as_posix() for j in jobs
    ] == ["paper/beam-small-bottom", "paper/pad/small-pad0"]
    assert (
        not (tmp_path / "paper" / "pad" / "small-pad0").exists() and paper.plan("smoke", None) == []
    )


def _report_numbers(d: Path) -> list:
    """A report's checks (quantity, ours, verdict) without the run-time rows (times differ between
    runs)."""
    import json

    return [
        (c["quantity"], c["ours"], c["passed"])
        for s in json.loads((d / "results.json").read_text())["studies"]
        for c in s["checks"]
        if "run time" not in c["quantity"]
    ]


@pytest.mark.slow
def test_the_paper_study_runs_in_waves_on_dask_and_gives_the_serial_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    # the paper study's runs depend on earlier ones (the cases' load on the
    # small design's failure, the small design on the pad rule), so its plan comes in waves:
    # [the bottom design, the first pad width's small design], then [Case 1, Case 2, the
    # protocol section], then nothing.  The smoke scale cut down: 1 CA step a start, one ladder
    # rung (the runs find no design at the target in 1 step: the report's verdicts are the serial
    # one's all the same, which is what is compared).  Slow: 4.6 min on the 2-core VM beside
    # another session's jobs (three passes of the study; measured 2026-12-17: the serial study
    # 123 s, on 2 workers 63 s of which the waves 37 s)
    from validation import cli as vcli
    from validation import paper
    from validation.executor import Executor, finished

    tiny = dict(paper.SCALES["smoke"], steps={"case1": 1, "case2": 1}, ladder=(0.25,))
    monkeypatch.setitem(paper.SCALES, "smoke", tiny)
    # the waves, in this process
    waves = []

    def plan() -> list:
        jobs = paper.plan("smoke", tmp_path / "waves")
        waves.append(sorted(j.label for j in jobs if not hasattr(j, "folder") or not finished(j)))
        return jobs

    assert Executor().run_plan(plan) == 2
    assert (
        [len(w) for w in waves] == [2, 3, 0]
        and "the protocol section (a)-(e)" in waves[1]
        and any("case2" in x for x in waves[1])
    )
    vcli.main(["paper", "-o", str(tmp_path / "serial")])
    capsys.readouterr()
    vcli.main(["paper", "-o", str(tmp_path / "dask"), "--workers", "2", "--threads", "1"])
    out = capsys.readouterr().out
    # every run of the plan went to the workers
    assert "wave 2:" in out and "wave 3:" not in out and out.count(": done") == 5
    assert _report_numbers(tmp_path / "serial") == _report_numbers(
        tmp_path / "dask"
    ) and _report_numbers(tmp_path / "serial")


@pytest.mark.slow
def test_the_initial_shape_study_as_a_sweep_gives_its_runs_to_the_bit(tmp_path: Path) -> None:
    # the initial-shape study's grid (starts x loads) written as a sweep file
    # (benchmarks/initial_shapes_sweep.py: the study's configuration as the base, its by-code
    # ends as [optimizer] stop_unreached / time_budget_s, the small design as a file) runs the
    # study's runs: every point's history equals the study's run of the same start and load.
    # Slow: the smoke study and the sweep, 75 s each on the 2-core VM (2026-12-17, loaded)
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import initial_shapes_sweep as iss

    from validation.initial_shapes import folder_of, initial_shapes_study

    study = initial_shapes_study("smoke", tmp_path / "study")
    points = iss.write_sweep(tmp_path / "ish.toml", "smoke", tmp_path / "study")
    assert len(points) == 4 and {q["start"] for q in points} == {
        "small",
        "shell",
        "legs",
        "frustum",
    }
    assert main(["sweep", str(tmp_path / "ish.toml"), "-o", str(tmp_path / "sweep")]) == 0
    sweep = sw.load_sweep(tmp_path / "ish.toml")
    for p, q in zip(sweep.points, points):
        mine = (tmp_path / "sweep" / "points" / p.name / "history.csv").read_text().splitlines()
        theirs = (
            (
                folder_of(tmp_path / "study" / "initial-shapes", q["start"], q["load"])
                / "history.csv"
            )
            .read_text()
            .splitlines()
        )
        cols = lambda rows: [r.split(",")[:8] for r in rows]  # noqa: E731 (step .. strain energy: not the times)
        assert cols(mine) == cols(theirs), q["start"]
    table = iss.from_sweep(tmp_path / "sweep", tmp_path / "ish.toml", tmp_path / "study")
    # a row per start
    assert "designs differ" not in table and table.count(f"| {points[0]['load']:.0f}x |") == 4
    # --against-report: the same comparison against a report's data (run folders do not outlive
    # a session's machine): the study's own data as the "committed report" gives every run the
    # same, and a C moved by 1e-5 relative (above the 1e-6 it allows) is named
    rec = {"name": "initial-shapes", "scale": "smoke", "date": "now", "data": study.data}
    (tmp_path / "results.json").write_text(json.dumps({"studies": [rec]}, default=str))
    lines = iss.from_sweep(
        tmp_path / "sweep", tmp_path / "ish.toml", report=tmp_path / "results.json"
    ).splitlines()
    runs = [ln for ln in lines if ln.startswith("  - ") and "@" in ln]
    assert len(runs) == 4 and all(": the same steps" in ln for ln in runs), runs
    assert any("small design" in ln and "the same as" in ln for ln in lines)
    key = next(k for k in study.data if "@" in k and study.data[k].get("compliance"))
    study.data[key]["compliance"] *= 1 + 1e-5
    (tmp_path / "results.json").write_text(json.dumps({"studies": [rec]}, default=str))
    lines = iss.from_sweep(
        tmp_path / "sweep", tmp_path / "ish.toml", report=tmp_path / "results.json"
    ).splitlines()
    assert [ln for ln in lines if ln.startswith(f"  - {key}:")][0].count("compliance") == 1


def test_the_example_sweep_file_reads() -> None:
    """``examples/sweep.toml`` (the README's and docs/sweeps.md's sweep) is a valid sweep of four
    demo points; running it (4 x ~15 s) is left to the user."""
    s = sw.load_sweep(Path(__file__).resolve().parents[1] / "examples" / "sweep.toml")
    assert len(s.points) == 4 and s.axes == ("optimizer.volume_ratio", "optimizer.filter_radius")
    assert {p.config.model.problem for p in s.points} == {"clamped_beam"}
