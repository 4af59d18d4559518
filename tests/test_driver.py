"""The CA-IESO driver: runs, determinism, kill-and-resume, backends, guard rails."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from voxel import DESIGN, io
from voxel.config import load_text
from voxel.topology import parts

from optimize import backend_from_config, rules, stops
from optimize import runfolder as rf
from optimize.driver import CAIESO, run_in_folder, same_run

from .conftest import cli, kill_and_resume

#: The demo beam with CA-IESO steps after the target, so runs go through every phase.
CFG = """
[model]
problem = "clamped_beam"
scale = 0.25

[solver]
backend = "{backend}"
load_factor = {alpha}

[optimizer]
volume_ratio = 0.3
removal_rate = 0.08
ca_rate = 0.04
filter_radius = 3.0
steps = {steps}
"""


def config(backend: str = "fem-linear", alpha: float = 1.0, steps: int = 4):  # noqa: ANN201
    return load_text(CFG.format(backend=backend, alpha=alpha, steps=steps), "test.toml")


def run_in_process(tmp: Path, cfg, initial=None) -> CAIESO:  # noqa: ANN001
    return run_in_folder(cfg, tmp, initial, ["test"], force=False)


def designs(run: Path) -> dict[str, np.ndarray]:
    return {p.name: io.load_design(p).solid for p in sorted((run / "designs").glob("*.npz"))}


def test_a_run_goes_through_every_phase_and_writes_its_folder(tmp_path: Path) -> None:
    opt = run_in_process(tmp_path / "run", config())
    rows = rf.read_history(tmp_path / "run" / "history.csv")
    phases = [r["phase"] for r in rows]
    assert phases[0] == "ieso" and "target" in phases and "ca-ieso" in phases
    first = phases.index("target")
    # after the target: CA addition, then IESO back to the target, steps = 4 analyses later
    assert phases[first + 1] == "ca-ieso" and phases[-1] == "target"
    assert int(rows[-1]["step"]) - int(rows[first]["step"]) >= 4
    tgt = [r for r in rows if r["phase"] == "target"]
    n_target = opt.n_target
    assert all(int(r["design_solid"]) - n_target in (0, 1) for r in tgt)  # x-mirror orbits of 2
    assert opt.best["compliance"] == min(
        float(r["compliance_J"]) for r in tgt if r["converged"] == "True"
    )
    run = tmp_path / "run"
    for name in (
        "config.resolved.toml",
        "meta.json",
        "checkpoint.npz",
        "best.npz",
        "best.stl",
        "best.png",
        "history.png",
        "report.md",
        "fields/series.pvd",
    ):
        assert (run / name).exists(), name
    assert len(io.read_pvd(run / "fields" / "series.pvd")) == len(rows)
    assert len(designs(run)) == len(tgt)
    assert load_text((run / "config.resolved.toml").read_text()).optimizer.steps == 4


def test_two_runs_are_identical(tmp_path: Path) -> None:
    a = run_in_process(tmp_path / "a", config())
    b = run_in_process(tmp_path / "b", config())
    ra, rb = (rf.read_history(p / "history.csv") for p in (a.run, b.run))
    assert [r["compliance_J"] for r in ra] == [r["compliance_J"] for r in rb]
    da, db = designs(a.run), designs(b.run)
    assert da.keys() == db.keys() and all(np.array_equal(da[k], db[k]) for k in da)


@pytest.mark.parametrize("backend, kill_after", [("fem-linear", 3), ("fem-linear", 9), ("hmps", 7)])
def test_kill_and_resume_equals_an_uninterrupted_run(
    tmp_path: Path, backend: str, kill_after: int
) -> None:
    cfg = tmp_path / "beam.toml"
    cfg.write_text(CFG.format(backend=backend, alpha=1.0, steps=4))
    full = cli("run", str(cfg), "-o", "full", cwd=tmp_path)
    assert full.wait(timeout=300) == 0, full.stderr.read()
    # SIGKILL once k steps are in the history
    resumed = kill_and_resume([str(cfg)], "killed", kill_after, tmp_path)
    assert resumed.returncode == 0, resumed.stderr.read()
    a = rf.read_history(tmp_path / "full" / "history.csv")
    b = rf.read_history(tmp_path / "killed" / "history.csv")
    assert [r["step"] for r in a] == [r["step"] for r in b]
    for ra, rb in zip(a, b):
        assert float(rb["compliance_J"]) == pytest.approx(float(ra["compliance_J"]), rel=1e-12)
        assert ra["design_solid"] == rb["design_solid"] and ra["phase"] == rb["phase"]
    da, db = designs(tmp_path / "full"), designs(tmp_path / "killed")
    # bit-identical designs
    assert da.keys() == db.keys() and all(np.array_equal(da[k], db[k]) for k in da)
    assert len(io.read_pvd(tmp_path / "killed" / "fields" / "series.pvd")) == len(a)


def test_hmps_and_fem_find_the_same_coarse_beam(tmp_path: Path) -> None:
    runs = {}
    for backend in ("fem-linear", "hmps"):
        cfg = config(backend, steps=0)
        cfg = dataclasses.replace(
            cfg, optimizer=dataclasses.replace(cfg.optimizer, volume_ratio=0.2, removal_rate=0.05)
        )
        runs[backend] = run_in_process(tmp_path / backend, cfg)
    best = {k: io.load_design(v.run / "best.npz").solid for k, v in runs.items()}
    a, b = best["fem-linear"], best["hmps"]
    iou = (a & b).sum() / (a | b).sum()
    # the paper's Fig. 3 claim, "almost the same form", at quarter scale: IoU >= 0.7
    assert iou >= 0.7, iou


def test_a_removal_that_cuts_the_load_off_is_refused(tmp_path: Path) -> None:
    opt = CAIESO(config(), backend_from_config(config()), rf.prepare(tmp_path / "r", False))
    m = opt.model
    proposed = m.solid.copy()
    nx = m.shape[0]
    proposed[8:10, :, :] = False  # two cuts through the whole depth: the middle floats
    proposed[nx - 10 : nx - 8, :, :] = False
    alpha = np.ones(m.shape)
    alpha[8:10, 3, :] = alpha[nx - 10 : nx - 8, 3, :] = 2.0  # these go back first
    solid, note = opt._clean(proposed, alpha, int(m.solid.sum() - proposed.sum()))
    assert "refused" in note and "disconnect a load" in note
    assert rules.loads_held(parts(m, solid).held_voxels(), m.kind, opt.loaded)
    restored = solid & ~proposed
    # only bridges come back: removing orbits in ascending sensitivity, the first orbit that
    # would cut the load path through each cut is kept; here that is 1 orbit (2 voxels) per
    # cut row... the two cuts are mirror images, so one orbit bridges both
    assert restored.any() and int(restored.sum()) <= 8
    assert (alpha[restored] == 2.0).all()  # the low-valued voxels, removed first, stay removed


def test_a_step_whose_lowest_voxels_are_all_bridges_removes_the_next_lowest(tmp_path: Path) -> None:
    # the box cantilever (22 x 4 x 4, tip face loaded, 60 %) with the history average and
    # lambda 0.02 (r_b 3, the paper's): from 22 % above the target on, the two lowest-ranked voxels
    # of each step are
    # load bridges; the run used to stop there, "no design change is possible", at 0.612 of the
    # design volume (measured 2026-12-24, fem-linear and hmps alike).  It must reach the target:
    # the target count, 183 of 304, within one symmetry orbit (2 voxels, z symmetry)
    text = (
        Path(__file__).resolve().parent.parent / "examples" / "box" / "cantilever.toml"
    ).read_text()
    cfg = load_text(
        text.replace(
            "[optimizer]",
            '[solver]\nbackend = "fem-linear"\n[optimizer]\npreset = "paper"\nhistory_average = '
            "true\nremoval_rate = 0.02\n"
            'stability = "off"\ncertify = false',
        ),
        "cantilever.toml",
    )
    opt = run_in_folder(cfg, tmp_path / "r", None, ["test"])
    assert opt.stop_reason == "IESO reached the target", opt.stop_reason
    design = opt.model.kind == DESIGN
    assert opt.n_target <= int((opt.solid & design).sum()) <= opt.n_target + 2
    assert "the next-lowest removed" in (tmp_path / "r" / "history.csv").read_text()


def test_non_converged_analyses_are_flagged_and_never_best(tmp_path: Path) -> None:
    cfg = config("hmps", steps=0)
    cfg = dataclasses.replace(
        cfg,
        solver=dataclasses.replace(
            cfg.solver, hmps=dataclasses.replace(cfg.solver.hmps, max_steps=5)
        ),
    )
    opt = run_in_process(tmp_path / "nc", cfg)
    rows = rf.read_history(tmp_path / "nc" / "history.csv")
    assert all(r["converged"] == "False" for r in rows) and "did not converge" in rows[0]["note"]
    assert opt.best is None and "No converged design" in (tmp_path / "nc" / "report.md").read_text()
    assert all(np.isfinite(float(r["compliance_J"])) for r in rows)


def test_two_stage_run_from_a_saved_design(tmp_path: Path) -> None:
    first = run_in_process(tmp_path / "small", config(steps=0))
    start = io.load_design(first.run / "best.npz").solid
    second = run_in_process(tmp_path / "large", config(alpha=2000.0, steps=2), initial=start)
    rows = rf.read_history(second.run / "history.csv")
    assert rows[0]["phase"] == "target" and int(rows[0]["design_solid"]) == int(
        start.sum() - (second.model.kind != 0)[start].sum()
    )
    assert rows[1]["phase"] == "ca-ieso" and "CA added" in rows[0]["note"]


def test_cli_refuses_a_non_empty_run_folder(tmp_path: Path) -> None:
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    p = cli("run", "-o", "busy", cwd=tmp_path)
    _, err = p.communicate(timeout=600)
    assert (
        p.returncode == 2 and "not empty; use --force" in err and len(err.strip().splitlines()) == 1
    )
    p = cli("resume", "nowhere", cwd=tmp_path)
    _, err = p.communicate(timeout=600)
    assert p.returncode == 2 and "error:" in err


def test_stop_when_ends_a_run_with_its_reason(tmp_path: Path) -> None:
    run = run_in_folder(
        config(steps=50),
        tmp_path / "r",
        None,
        ["test"],
        stop_when=lambda opt: "enough" if opt.step >= 3 else "",
    )
    assert run.finished and run.stop_reason == "enough" and run.step == 3
    assert (
        len((tmp_path / "r" / "history.csv").read_text().splitlines()) == 1 + 3
        and (tmp_path / "r" / "report.md").exists()
    )
    # the checkpoint says finished
    again = run_in_folder(config(steps=50), tmp_path / "r", None, ["test"], resume=True)
    assert again.step == 3 and again.stop_reason == "enough"


def test_config_time_budget_ends_a_run_as_the_studies_budget_did(tmp_path: Path) -> None:
    # [optimizer] time_budget_s: a budget smaller than one step ends the run after its first
    # step, with the reason the initial-shape study's budget gives (optimize.stops.within)
    cfg = load_text(
        CFG.format(backend="fem-linear", alpha=1.0, steps=50) + "time_budget_s = 1e-6\n",
        "test.toml",
    )
    run = run_in_folder(cfg, tmp_path / "r", None, ["test"])
    assert run.finished and run.step == 1 and stops.budget_stopped(run)
    # resumed, the finished run is only reloaded (as with stop_when)
    again = run_in_folder(cfg, tmp_path / "r", None, ["test"], resume=True)
    assert again.step == 1 and stops.budget_stopped(again) and again.times == run.times
    # without the budget the same configuration goes on past it (the budget was the end)
    free = run_in_folder(config(steps=50), tmp_path / "free", None, ["test"])
    assert free.step > 1 and not stops.budget_stopped(free)
    # an old folder's resolved config (written before the keys existed) is the same run as one
    # with the keys at their defaults
    plain = config(steps=2)
    old = run_in_folder(plain, tmp_path / "old", None, ["test"])
    text = (old.run / "config.resolved.toml").read_text()
    (old.run / "config.resolved.toml").write_text(
        "\n".join(
            l for l in text.splitlines() if not l.startswith(("stop_unreached", "time_budget_s"))
        )
        + "\n"
    )
    assert same_run(plain, old.run, None)


def test_config_stop_unreached_is_the_paper_studys_deadline() -> None:
    from types import SimpleNamespace

    n = 33560
    opt = load_text(
        CFG.format(backend="fem-linear", alpha=1.0, steps=50) + "stop_unreached = true\n", "t.toml"
    ).optimizer
    # the block's paper settings
    opt = dataclasses.replace(opt, volume_ratio=0.05, removal_rate=0.05)
    stop = stops.from_config(opt)
    run = SimpleNamespace(
        reached_target=False,
        n_design=n,
        n_target=math.ceil(0.05 * n),
        opt=opt,
        step=0,
        times={"analysis": 0.0},
    )
    k = math.ceil(math.log(0.05) / math.log(0.95))  # plain IESO at lambda 0.05 to 5 %: 59 steps
    run.step = k + 49
    assert stop(run) == ""
    run.step = k + 50
    assert stop(run) == stops.from_full_budget(50)(run) and "not reached" in stop(run)
    # neither key: no rule
    assert stops.from_config(dataclasses.replace(opt, stop_unreached=False)) is None


def test_resume_reuses_only_the_same_run(tmp_path: Path) -> None:
    first = run_in_process(tmp_path / "small", config(steps=0))
    start = io.load_design(first.run / "best.npz").solid
    large = run_in_process(tmp_path / "large", config(alpha=2000.0, steps=2), initial=start)
    history = (large.run / "history.csv").read_text()
    # the same configuration and initial design: reloaded from the checkpoint, nothing recomputed
    again = run_in_folder(
        config(alpha=2000.0, steps=2), tmp_path / "large", start, ["test"], resume=True
    )
    assert again.best == large.best and (large.run / "history.csv").read_text() == history
    assert again.times == large.times  # no analysis ran
    # the same configuration read from another source (another file name, a study's text): the
    # same run, reloaded (the provenance comment of config.resolved.toml is not a setting)
    renamed = load_text(CFG.format(backend="fem-linear", alpha=2000.0, steps=2), "<a study>")
    same = run_in_folder(renamed, tmp_path / "large", start, ["test"], resume=True)
    assert same.times == large.times and (large.run / "history.csv").read_text() == history
    # another initial design, or another configuration: a fresh run
    other = run_in_folder(
        config(alpha=2000.0, steps=2), tmp_path / "large", None, ["test"], resume=True
    )
    assert other.times["analysis"] > 0 and not (tmp_path / "large" / "initial_solid.npy").exists()
    changed = run_in_folder(
        config(alpha=1000.0, steps=2), tmp_path / "large", None, ["test"], resume=True
    )
    assert changed.config.solver.load_factor == 1000.0 and changed.best is not None


def test_run_in_folder_refuses_a_folder_another_process_runs(tmp_path: Path) -> None:
    """A study or script running a folder holds its lock: a second process trying the same
    folder gets a RunFolderError (nothing written), and gets the folder once the first is done."""
    import subprocess
    import sys
    import textwrap

    from optimize.runfolder import RunFolderError

    root = Path(__file__).resolve().parents[1]

    folder = tmp_path / "r"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(f"""
        import sys, time
        from optimize.runfolder import locked
        with locked({str(folder)!r}):
            print("held", flush=True)
            time.sleep(60)
        """),
        ],
        cwd=root,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunFolderError, match="in use"):
            run_in_folder(config(steps=1), folder, None, ["test"], resume=True)
        assert not (folder / "history.csv").exists()
    finally:
        holder.kill()
        holder.wait(timeout=300)
    run = run_in_folder(config(steps=1), folder, None, ["test"], resume=True)
    assert run.finished and (folder / "history.csv").exists()
