"""Faults during runs: solver failures, damaged files, signals, full disks, locks, size.

Every test injects the fault into a real run of a small configuration (the clamped beam at
scale 0.15, 28 x 9 x 2 voxels, IESO to 50 % and 6 CA steps: 21 analyses, ~5 s) and checks
what the user sees (one ``error:`` line, the exit status) and what the folder keeps.
"""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from voxel import io
from voxel.model import FIXED_SOLID

from optimize import runfolder
from optimize.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMALL = """[model]
problem = "clamped_beam"
scale = 0.15
[solver]
backend = "hmps"
[optimizer]
volume_ratio = 0.5
removal_rate = 0.05
ca_rate = 0.02
steps = 6
stop_on_repeat = false
stability = "off"
"""
#: HMPS's kinetic damping with a Courant number of 2 (the documented range allows it) blows up
#: at its 8th step: the issue's reproduction of a divergence
DIVERGING = SMALL + '[solver.hmps]\nrelaxation = "kinetic"\ncourant = 2.0\n'


def _config(tmp_path: Path, text: str = SMALL, name: str = "small.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _designs(run: Path) -> dict[str, np.ndarray]:
    return {p.name: io.load_design(p).solid for p in sorted((run / "designs").glob("*.npz"))}


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted run of :data:`SMALL`."""
    tmp = tmp_path_factory.mktemp("reference")
    assert main(["run", str(_config(tmp)), "-o", str(tmp / "run")]) == 0
    return tmp / "run"


#: history.csv columns that are wall times (every other column must be the same to the bit)
TIMES = ("analysis_s", "update_s", "output_s", "judge_s")


def _same_run(a: Path, b: Path) -> None:
    """Two runs made the same designs with the same numbers, to the bit: a resumed
    backend takes over the state the uninterrupted one carried (the multigrid's lambda_max and
    the design it was estimated on, the held K_0^-1), and pyamg's estimate is seeded; before,
    the compliances differed at 7.6e-7 after a resume and 3e-9 between two 3D runs."""
    da, db = _designs(a), _designs(b)
    assert da.keys() == db.keys() and all(np.array_equal(da[k], db[k]) for k in da)
    ra, rb = runfolder.read_history(a / "history.csv"), runfolder.read_history(b / "history.csv")
    assert [r["step"] for r in ra] == [r["step"] for r in rb]
    strip = lambda rows: [
        {k: v for k, v in r.items() if k not in TIMES and not (k == "note" and "s)" in v)}
        for r in rows
    ]  # noqa: E731
    assert strip(ra) == strip(rb)


# -- 1. solver failures ------------------------------------------------------------------------
def test_a_divergence_is_one_error_line_and_the_run_resumes_after_a_change(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    cfg = _config(tmp_path, DIVERGING)
    assert main(["analyze", str(cfg)]) == 5
    line = _one_error_line(capsys.readouterr().err)
    assert "HMPSDivergence" in line and "courant" in line
    run = tmp_path / "run"
    assert main(["run", str(cfg), "-o", str(run)]) == 5
    line = _one_error_line(capsys.readouterr().err)
    assert "step 0" in line and f"hmps-topopt resume {run}" in line
    # the folder keeps a checkpoint (of step 0, written at the start) and says what happened
    rows = runfolder.read_history(run / "history.csv")
    assert rows[-1]["phase"] == "failed" and "HMPSDivergence" in rows[-1]["note"]
    state, _, _ = runfolder.load_checkpoint(run / runfolder.CHECKPOINT)
    assert state["step"] == 0
    # a setting a resume may not change is refused; the one the error named is accepted
    text = (run / "config.resolved.toml").read_text()
    (run / "config.resolved.toml").write_text(
        text.replace("volume_ratio = 0.5", "volume_ratio = 0.4")
    )
    assert main(["resume", str(run)]) == 2
    assert "[optimizer]" in _one_error_line(capsys.readouterr().err)
    (run / "config.resolved.toml").write_text(text.replace("courant = 2.0", "courant = 0.5"))
    assert main(["resume", str(run)]) == 0
    assert (run / "best.npz").exists() and runfolder.read_history(run / "history.csv")[0][
        "phase"
    ] == "ieso"


def test_a_singular_fem_system_is_a_solver_failure(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    # a design that is one floating voxel away from its supports: FEM refuses it by name
    cfg = _config(tmp_path, SMALL.replace('backend = "hmps"', 'backend = "fem-linear"'))
    model_solid = np.zeros((28, 9, 2), bool)
    model_solid[:2] = model_solid[-2:] = True  # the fixed end blocks only: the load pad floats
    from voxel.config import load

    m = load(cfg).build_model()
    design = m.with_solid(model_solid | (m.kind == FIXED_SOLID))
    io.save_design(tmp_path / "floating.npz", design)
    assert main(["analyze", str(cfg), "--design", str(tmp_path / "floating.npz")]) == 5
    assert "FEMError" in _one_error_line(capsys.readouterr().err)


# -- 2. damaged files --------------------------------------------------------------------------
def _damage(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncated":
        path.write_bytes(bytes(data[: min(1000, len(data) // 2)]))  # the issue kept 1000 bytes
    else:  # one bit flipped in the middle of the members
        data[len(data) // 2] ^= 0x10
        path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncated", "bit-flipped"])
def test_a_damaged_checkpoint_falls_back_one_generation(
    tmp_path: Path, reference: Path, how: str, capsys: pytest.CaptureFixture
) -> None:
    run = tmp_path / "run"
    # IESO only: 21 -> 14 analyses
    assert main(["run", str(_config(tmp_path)), "-o", str(run), "--steps", "0"]) == 0
    capsys.readouterr()
    last, _, _ = runfolder.load_checkpoint(run / runfolder.CHECKPOINT)
    prev, _, _ = runfolder._read_checkpoint(run / runfolder.PREVIOUS)
    assert prev["step"] == last["step"] - 1
    _damage(run / runfolder.CHECKPOINT, how)
    state, _, _ = runfolder.load_checkpoint(run / runfolder.CHECKPOINT)
    assert state["step"] == prev["step"] and state["_source"] == runfolder.PREVIOUS
    # both damaged: one line that says so, no traceback
    _damage(run / runfolder.PREVIOUS, how)
    assert main(["resume", str(run)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "damaged" in line and "no good checkpoint" in line


def test_resuming_from_the_previous_checkpoint_ends_like_an_uninterrupted_run(
    tmp_path: Path, reference: Path, capsys: pytest.CaptureFixture
) -> None:
    run = tmp_path / "run"
    assert main(["run", str(_config(tmp_path)), "-o", str(run)]) == 0
    # as if killed while writing the last checkpoint: the current one damaged, the run not finished
    state, response, arrays = runfolder._read_checkpoint(run / runfolder.PREVIOUS)
    assert not state["finished"]
    _damage(run / runfolder.CHECKPOINT, "truncated")
    for f in ("best.npz", "report.md"):
        (run / f).unlink()
    assert main(["resume", str(run)]) == 0
    assert "resuming from checkpoint.prev.npz" in capsys.readouterr().err
    _same_run(run, reference)


def test_damaged_designs_and_configs_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    cfg = _config(tmp_path)
    good = tmp_path / "d.npz"
    from voxel.config import load

    io.save_design(good, load(cfg).build_model())
    for how in ("truncated", "bit-flipped"):
        bad = tmp_path / f"{how}.npz"
        bad.write_bytes(good.read_bytes())
        _damage(bad, how)
        assert main(["analyze", str(cfg), "--design", str(bad)]) == 2
        assert "design" in _one_error_line(capsys.readouterr().err)
    # a history cut in the middle of a row (a kill during the append): the rows before it
    run = tmp_path / "run"
    assert main(["run", str(cfg), "-o", str(run), "--steps", "0"]) == 0
    capsys.readouterr()
    hist = run / "history.csv"
    n = len(runfolder.read_history(hist))
    text = hist.read_bytes()
    hist.write_bytes(text[: len(text) - 40])
    assert len(runfolder.read_history(hist)) == n - 1
    garbage = tmp_path / "garbage.toml"
    garbage.write_bytes(b"\x00\xff\xfe[model]\n\x00")
    assert main(["analyze", str(garbage)]) == 2
    _one_error_line(capsys.readouterr().err)


# -- 3. signals --------------------------------------------------------------------------------
def _start(cfg: Path, run: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "optimize.cli", "run", str(cfg), "-o", str(run)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def _wait_rows(
    run: Path, n: int, proc: subprocess.Popen, timeout: float = 600.0
) -> None:  # minutes: a busy machine (a 68-min suite beside two jobs took > 60 s)
    t0 = time.monotonic()
    while len(runfolder.read_history(run / "history.csv")) < n:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.02)


def test_sigterm_stops_after_the_analysis_and_resume_equals_an_uninterrupted_run(
    tmp_path: Path, reference: Path
) -> None:
    run = tmp_path / "run"
    proc = _start(_config(tmp_path), run)
    _wait_rows(run, 3, proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert (
        "stopped by SIGTERM" in err
        and f"hmps-topopt resume {run}" in err
        and "Traceback" not in err
    )
    state, _, _ = runfolder.load_checkpoint(run / runfolder.CHECKPOINT)
    assert (
        state["_source"] == runfolder.CHECKPOINT
        and not state["finished"]
        and not (run / "best.npz").exists()
    )
    assert main(["resume", str(run)]) == 0
    _same_run(run, reference)


#: A 3D run whose Newton solves take K_0's AMG (what the full block's thin designs take, below
#: hmps.preconditioning.GMG_MIN_FILL_3D), at a load where Newton iterates: the corner block at scale
#: 0.2
#: (18 x 6 x 18 voxels), 3 000x, ~10 s
SMALL_3D = (
    SMALL.replace('problem = "clamped_beam"\nscale = 0.15', 'problem = "corner_block"\nscale = 0.2')
    .replace("volume_ratio = 0.5", "volume_ratio = 0.4")
    .replace("steps = 6", "steps = 3")
    .replace('backend = "hmps"', 'backend = "hmps"\nload_factor = 3000.0')
    + '[solver.hmps]\nprecondition = "amg"\n'
)


def test_a_3d_run_is_the_same_twice_and_after_sigterm_and_resume(tmp_path: Path) -> None:
    # two processes (each its own numpy global random state) and a SIGTERM'ed run
    # resumed in a third give the same history, to the bit
    cfg = _config(tmp_path, SMALL_3D, "small3d.toml")
    whole = tmp_path / "whole"
    proc = _start(cfg, whole)
    assert proc.wait(timeout=300) == 0, proc.communicate()
    cut = tmp_path / "cut"
    proc = _start(cfg, cut)
    _wait_rows(cut, 12, proc, timeout=900)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=600) == 128 + signal.SIGTERM
    res = subprocess.run(
        [sys.executable, "-m", "optimize.cli", "resume", str(cut)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    _same_run(whole, cut)


def test_the_second_signal_raises_at_once_and_the_handlers_are_restored() -> None:
    from types import SimpleNamespace

    from optimize.faults import StopOnSignal

    before = signal.getsignal(signal.SIGTERM)
    target = SimpleNamespace(stop_requested=None)
    with StopOnSignal(target) as sig:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)  # the handler runs between bytecodes
        assert target.stop_requested == "SIGTERM" and sig.signum == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.5)
    assert signal.getsignal(signal.SIGTERM) is before


#: The same run with analyses of ~1 s (kinetic damping to 1e-8 on the 92 x 30 x 2 beam): long
#: enough that a second signal 0.2 s after the first lands inside an analysis
SLOW = (
    SMALL.replace("scale = 0.15", "scale = 0.5")
    + '[solver.hmps]\nrelaxation = "kinetic"\ntol = 1e-8\nmax_steps = 200000\n'
)


def test_a_second_signal_stops_at_once_without_a_damaged_file(tmp_path: Path) -> None:
    run = tmp_path / "run"
    proc = _start(_config(tmp_path, SLOW), run)
    _wait_rows(run, 2, proc)
    time.sleep(0.3)  # into the next analysis (~0.9 s)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.2)  # two signals sent at once may arrive as one
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 128 + signal.SIGINT, err
    assert (
        "stopped at once by SIGINT" in err
        and "Traceback" not in err
        and "hmps-topopt resume" in err
    )
    # reads back, checksum and all
    state, _, _ = runfolder.load_checkpoint(run / runfolder.CHECKPOINT)
    assert state["_source"] == runfolder.CHECKPOINT
    # no half-written file left
    assert not list(run.glob(".*.tmp")) and not list(run.glob("*/.*.tmp"))
    # (resuming is the SIGTERM test's; this run's slow analyses would take a minute)


# -- 4. full disk ------------------------------------------------------------------------------
@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES])
def test_a_failed_write_is_one_error_line_and_leaves_the_files_before_it(
    tmp_path: Path,
    reference: Path,
    code: int,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture,
) -> None:
    run = tmp_path / "run"
    real = np.savez
    calls = {"n": 0}

    def failing_savez(fh, **arrays):  # noqa: ANN001, ANN003, ANN202
        calls["n"] += 1
        if calls["n"] == 6:  # the 6th checkpoint: half of it written, then the disk is full
            fh.write(b"PK\x03\x04 half a file")
            raise OSError(code, os.strerror(code), str(run / runfolder.CHECKPOINT))
        return real(fh, **arrays)

    monkeypatch.setattr(runfolder.np, "savez", failing_savez)
    before = {}

    def snapshot(rec) -> None:  # noqa: ANN001
        before.update({p.name: p.read_bytes() for p in run.glob("checkpoint*.npz")})

    from optimize import driver

    real_advance = driver.CAIESO.advance

    def advance(self):  # noqa: ANN001, ANN202
        snapshot(None)
        return real_advance(self)

    monkeypatch.setattr(driver.CAIESO, "advance", advance)
    assert main(["run", str(_config(tmp_path)), "-o", str(run)]) == 6
    line = _one_error_line(capsys.readouterr().err)
    assert os.strerror(code) in line and f"hmps-topopt resume {run}" in line
    # the checkpoints from before the failed write are untouched, and no temporary file is left
    assert {p.name: p.read_bytes() for p in run.glob("checkpoint*.npz")} == before
    assert not list(run.glob(".*.tmp"))
    monkeypatch.undo()
    assert main(["resume", str(run)]) == 0
    _same_run(run, reference)


# -- 5. one run per folder ---------------------------------------------------------------------
def test_a_folder_in_use_is_refused_and_a_crashed_holder_leaves_no_lock(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    run = tmp_path / "run"
    assert main(["run", str(_config(tmp_path)), "-o", str(run), "--steps", "0"]) == 0
    capsys.readouterr()
    files = sorted(p.name for p in run.iterdir())
    with runfolder.locked(run):
        assert main(["resume", str(run)]) == 2
        assert "in use" in _one_error_line(capsys.readouterr().err)
        # refused before clearing it
        assert main(["run", str(_config(tmp_path)), "-o", str(run), "--force"]) == 2
        assert "in use" in _one_error_line(capsys.readouterr().err)
        assert sorted(p.name for p in run.iterdir()) == files
    # a process that takes the lock and dies without releasing it
    code = (
        f"import os; from optimize import runfolder\nwith runfolder.locked({str(run)!r}):\n    "
        "os.kill(os.getpid(), 9)"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, timeout=600)
    with runfolder.locked(run):
        pass


# -- 6. size guard -----------------------------------------------------------------------------
def test_an_oversized_model_is_refused_with_an_estimate(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    # 1.7e10 voxels
    huge = _config(tmp_path, '[model]\nproblem = "corner_block"\nscale = 40\n', "huge.toml")
    t0 = time.perf_counter()
    assert main(["analyze", str(huge)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "too large" in line and "TiB" in line and "--ignore-size" in line
    assert main(["run", str(huge), "-o", str(tmp_path / "r")]) == 2
    _one_error_line(capsys.readouterr().err)
    assert main(["show", str(huge)]) == 0
    assert "size: hmps on 16 965 120 000 voxels" in capsys.readouterr().out
    assert time.perf_counter() - t0 < 10  # nothing was built
    # a machine with 50 MiB: the demo is refused, and --ignore-size runs it
    from numerics import sizing

    monkeypatch.setattr(sizing, "available_memory", lambda: 50.0 * 2**20)
    assert main(["analyze"]) == 2
    capsys.readouterr()
    assert main(["analyze", "--ignore-size"]) == 0


#: The solid corner block at half scale refined to the paper's voxel (l0 = 2 mm, 34 560 voxels,
#: the same 25 N on a 4 mm pad) at 10 000x: the model the guard's constants were fitted on at
#: scales 0.5, 1 and 2 (benchmarks/size_guard.py), here measured anew.
HALF_BLOCK = """[model]
problem = "corner_block"
scale = 0.5
l0 = 0.002
load_width = 2
[solver]
backend = "{backend}"
load_factor = 10000.0
"""


@pytest.mark.parametrize("backend", ["hmps", "fem-linear", "fem-tl"])
def test_the_estimate_is_within_20_percent_of_a_measured_peak(tmp_path: Path, backend: str) -> None:
    # the peak resident memory of `hmps-topopt analyze` in a child process of its own, read
    # from wait4 (the kernel's VmHWM of that process), against the guard's estimate made before
    # the model is built; the bound on the guard is 20 % either way
    from voxel.config import load_text

    from numerics.sizing import estimate

    text = HALF_BLOCK.format(backend=backend)
    cfg = _config(tmp_path, text, "half.toml")
    out = tmp_path / "peak"
    # the child's own high-water mark (VmHWM), read in the child as it ends: wait4's ru_maxrss
    # would also count the pytest process it was forked from (~0.9 GB late in the suite),
    # which Linux carries into the child's maximum at exec
    code = (
        "import sys\n"
        "from optimize.cli import main\n"
        f"rc = main(['analyze', {str(cfg)!r}])\n"
        "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM:')][0]\n"
        f"open({str(out)!r}, 'w').write(hwm.split()[1])\n"
        "sys.exit(rc)\n"
    )
    # twice: the first run on a fresh install compiles the numba kernels and caches them; the
    # second is a user's every run
    for _ in range(2):
        res = subprocess.run(
            [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600
        )
        assert res.returncode == 0, res.stderr[-2000:]
    peak = float(out.read_text()) * 1024.0  # KiB
    est = estimate(load_text(text, str(cfg)).model_shape(), backend, available=None)
    assert 0.8 < est.memory / peak < 1.2, (est.memory / 2**20, peak / 2**20)


def test_review_findings_last_step_signal_judging_switch_and_damaged_set_aside(
    tmp_path: Path, reference: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from optimize import driver

    # a signal during the step that ends the run: the run still writes its report and exits 0
    real = driver.CAIESO.advance

    def advance(self):  # noqa: ANN001, ANN202
        rec = real(self)
        if self.finished:
            self.stop_requested = "SIGTERM"
        return rec

    monkeypatch.setattr(driver.CAIESO, "advance", advance)
    run = tmp_path / "run"
    assert main(["run", str(_config(tmp_path)), "-o", str(run)]) == 0
    assert (run / "report.md").exists() and (run / "best.npz").exists()
    monkeypatch.undo()
    # steps across 0 under stability = "auto" would switch judging on: refused
    hm = tmp_path / "hm"
    assert (
        main(
            [
                "run",
                str(_config(tmp_path, SMALL.replace('stability = "off"\n', ""), "auto.toml")),
                "-o",
                str(hm),
                "--steps",
                "0",
            ]
        )
        == 0
    )
    capsys.readouterr()
    text = (hm / "config.resolved.toml").read_text()
    (hm / "config.resolved.toml").write_text(text.replace("steps = 0", "steps = 3"))
    assert main(["resume", str(hm)]) == 2
    assert "judged" in _one_error_line(capsys.readouterr().err)
    # a resume from the previous checkpoint sets the damaged one aside: the next save keeps a good
    # previous one
    _damage(run / runfolder.CHECKPOINT, "bit-flipped")
    (run / "best.npz").unlink()
    assert main(["resume", str(run)]) == 0
    assert (run / runfolder.DAMAGED_NAME).exists()
    runfolder._read_checkpoint(run / runfolder.PREVIOUS)  # reads back


# -- 5. clean output and the same exit statuses in hmps-validate ---------------------------------
def _rendered(raw: str) -> list[str]:
    """What a terminal shows of ``raw``: per line, the text after its last carriage return
    (tqdm clears its line with spaces and a return)."""
    return [ln.rsplit("\r", 1)[-1].rstrip() for ln in raw.replace("\r\n", "\n").split("\n")]


def test_an_error_after_a_progress_bar_has_its_own_line(tmp_path: Path) -> None:
    import fcntl
    import pty
    import struct
    import termios

    cfg = _config(tmp_path, DIVERGING)
    # off a terminal (a log): no bar at all, so nothing shares the error's line
    res = subprocess.run(
        [sys.executable, "-m", "optimize.cli", "analyze", str(cfg)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert (
        res.returncode == 5
        and "HMPS:" not in res.stderr
        and res.stderr.splitlines()[-1].startswith("error: the analysis failed")
    )
    # on a terminal: the bar is drawn, then cleared before the error line
    master, slave = pty.openpty()
    # a 120-column terminal (tqdm draws nothing at width 0)
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))
    proc = subprocess.Popen(
        [sys.executable, "-m", "optimize.cli", "analyze", str(cfg)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=slave,
    )
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:  # the child closed its end
            break
        if not data:
            break
        chunks.append(data)
    assert proc.wait(timeout=600) == 5
    os.close(master)
    raw = b"".join(chunks).decode(errors="replace")
    assert "HMPS:" in raw  # the bar was shown
    shown = [ln for ln in _rendered(raw) if ln]
    assert shown[-1].startswith("error: the analysis failed") and not any(
        "HMPS:" in ln and "error:" in ln for ln in shown
    ), shown


def test_hmps_validate_takes_the_exit_statuses_of_hmps_topopt(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from hmps import HMPSDivergence

    from validation import cli as vcli
    from validation import report

    def raising(exc: BaseException):  # noqa: ANN202
        def study(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
            raise exc

        return study

    out = str(tmp_path / "rep")
    for exc, status, text in [
        (
            HMPSDivergence("HMPS diverged at step 3"),
            5,
            "error: the analysis failed (HMPSDivergence: HMPS diverged at step 3); lower "
            "[solver.hmps] courant",
        ),
        (
            OSError(errno.ENOSPC, "No space left on device"),
            6,
            "error: [Errno 28] No space left on device",
        ),
        (runfolder.RunFolderError("run folder in use"), 2, "error: run folder in use"),
    ]:
        monkeypatch.setattr(report, "main_report", raising(exc))
        assert vcli.main(["cantilever", "-o", out]) == status
        assert _one_error_line(capsys.readouterr().err).startswith(text)

    def signalled(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        os.kill(os.getpid(), signal.SIGTERM)  # a real signal, into the study
        time.sleep(10)
        raise AssertionError("the signal did not stop the study")

    monkeypatch.setattr(report, "main_report", signalled)
    old = signal.getsignal(signal.SIGTERM)
    assert vcli.main(["topology", "--scale", "half-3d", "-o", out]) == 128 + signal.SIGTERM
    err = capsys.readouterr().err
    assert (
        "stopped by SIGTERM" in err
        and f"continue with: hmps-validate topology --scale half-3d -o {out} --resume" in err
    )
    assert signal.getsignal(signal.SIGTERM) is old  # handlers restored
