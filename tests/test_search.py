"""The search's state and step (optimize.search): its checkpoint, generated from its fields,
reads the checkpoints of runs written before the state was one object, and a step writes
nothing."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from voxel.config import load
from voxel.response import Response

from optimize import runfolder as rf
from optimize import search
from optimize.driver import CAIESO, RUN_KEYS, run_in_folder
from optimize.search import SearchState
from optimize.stability import ParentPath

#: Run folders stopped mid-run by the code before optimize.search existed (checkpoint,
#: configuration, history, the design at the target the best is read from): a plain 2D beam
#: (fem-linear, after the target), a judged one (fem-tl, the fast judgement: its parent path)
#: and a judged one at a load its designs fail under (tabu voxels, failed trials, eta > 0).
#: Written by commit ecd07f7 from the configurations beside them, stopped by a stop request
#: (``stop_requested``) after steps 16, 16 and 14; the rest of each folder (fields, pictures,
#: the previous checkpoint, meta.json) is not read by a resume and was left out (130 kB in all).
BASE_RUNS = Path(__file__).parent / "data" / "base_checkpoints"
#: Where the judged failing run is cut short (its second start from the corridors begins at
#: step 30, measured; the steps after the checkpoint's 14, failed trials, tabu voxels and
#: exchanges, are what the test needs; ~40 s on one core, hence slow).
FAILING_LAST = 20
TIMING = ("analysis_s", "update_s", "output_s", "judge_s")


def _history(folder: Path) -> list[dict[str, str]]:
    """The history rows without their timings."""
    rows = rf.read_history(folder / "history.csv")
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


#: History columns compared as numbers: the old rows were written by another process, and a
#: solve's last bits may differ between processes (once, 1 ulp of a fem-tl compliance, under a
#: load of 11 on 2 cores); 1e-12 is 1e4 ulp and far below what a wrong resume changes (a step
#: changes the compliance by more than 1e-3).  Every other column (designs, phases, verdicts,
#: notes) must be equal.
NUMERIC = (
    "compliance_J",
    "strain_energy_J",
    "failure_load_factor",
    "state_load_factor",
    "lowest_eigenvalue",
)


def _same_history(a: list[dict[str, str]], b: list[dict[str, str]]) -> None:
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        assert {k: v for k, v in ra.items() if k not in NUMERIC} == {
            k: v for k, v in rb.items() if k not in NUMERIC
        }
        for k in NUMERIC:
            if ra.get(k) or rb.get(k):
                assert float(ra[k]) == pytest.approx(float(rb[k]), rel=1e-12, abs=0.0), (
                    ra["step"],
                    k,
                )


def _same_targets(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for ta, tb in zip(a, b):
        assert {k: v for k, v in ta.items() if k != "compliance"} == {
            k: v for k, v in tb.items() if k != "compliance"
        }
        assert ta["compliance"] == pytest.approx(tb["compliance"], rel=1e-12, abs=0.0)


@pytest.mark.parametrize(
    "name", ["plain_2d", "judged_2d", pytest.param("failing_2d", marks=pytest.mark.slow)]
)
def test_a_checkpoint_of_the_old_code_resumes_as_the_uninterrupted_run(
    name: str, tmp_path: Path
) -> None:
    saved = BASE_RUNS / name
    cfg = load(saved / "config.resolved.toml")
    last = FAILING_LAST if name == "failing_2d" else None

    def stop(run: CAIESO) -> str:
        return "enough" if last is not None and run.step >= last else ""

    whole = run_in_folder(cfg, tmp_path / "whole", stop_when=stop)
    shutil.copytree(saved, tmp_path / "resumed")
    resumed = run_in_folder(cfg, tmp_path / "resumed", resume=True, stop_when=stop)
    assert resumed.restored_from == rf.CHECKPOINT  # resumed, not run again from the start
    _same_history(_history(tmp_path / "resumed"), _history(tmp_path / "whole"))
    ends = (resumed.step, resumed.best, resumed.stop_reason)
    assert ends == (whole.step, whole.best, whole.stop_reason)
    # the targets' compliances to the history's 1e-12 (a target's C is its step's); the rest,
    # design hashes included, exactly
    _same_targets(resumed.targets, whole.targets)
    assert resumed.eta == whole.eta


@pytest.mark.parametrize("name", ["plain_2d", "judged_2d", "failing_2d"])
def test_the_generated_checkpoint_has_the_old_code_s_keys(name: str) -> None:
    state, response, arrays = rf.load_checkpoint(BASE_RUNS / name / rf.CHECKPOINT)
    restored = search.state_from_checkpoint(state, response, arrays)
    doc, response2, arrays2 = search.checkpoint_parts(restored)
    json_fields = {f.name for f in dataclasses.fields(SearchState) if f.metadata["store"] == "json"}
    assert set(state) - {"_source"} == json_fields | set(RUN_KEYS)
    assert {k for k, v in arrays2.items() if v is not None} == set(arrays)
    for k, v in arrays.items():
        assert np.array_equal(arrays2[k], v) and arrays2[k].dtype.kind == v.dtype.kind, k
    assert json.dumps(doc, sort_keys=True) == json.dumps({k: state[k] for k in doc}, sort_keys=True)
    assert response2 is response


def _every_field_set(grid: tuple[int, int, int]) -> SearchState:
    """A state with every field away from its default."""
    rng = np.random.default_rng(3)
    nodes = tuple(n + 1 for n in grid)
    mask = lambda: rng.random(grid) < 0.5  # noqa: E731
    path = ParentPath(
        2.0,
        {1.0: rng.random(nodes + (3,))},
        {1.0: rng.random(nodes + (3,))},
        rng.random(nodes + (3,)),
        rng.random(nodes) < 0.5,
        True,
    )
    response = Response(
        u=rng.random(nodes + (3,)),
        element_energy=rng.random(grid),
        compliance=1.5,
        strain_energy=0.75,
        load_factor=2.0,
        converged=True,
        info={},
        active=None,
    )
    values = {
        "solid": mask(),
        "step": 7,
        "targets": [
            {
                "step": 3,
                "hash": "ab",
                "compliance": 1.0,
                "converged": True,
                "file": "designs/step_0003.npz",
                "stable": True,
            }
        ],
        "best": {"step": 3, "compliance": 1.0},
        "times": {"analysis": 1.0, "update": 2.0, "output": 3.0},
        "second_from": 5,
        "first_stop": "why",
        "reached_target": True,
        "steps_after_target": 2,
        "prev_filtered": rng.random(grid),
        "response": response,
        "finished": True,
        "stop_reason": "done",
        "eta": 0.5,
        "protected": mask(),
        "prev_mode": rng.random(nodes + (3,)),
        "prev_path": path,
        "mu_floor": 0.09,
        "tabu": mask(),
        "stable_solid": mask(),
        "stable_alpha": rng.random(grid),
        "failed_removals": 2,
        "trial": True,
        "tried_adds": mask(),
        "min_stable": 11,
        "exhausted": "x",
    }
    # a new field: set it here
    assert set(values) == {f.name for f in dataclasses.fields(SearchState)}
    return SearchState(**values)


def test_every_field_goes_through_the_checkpoint_file(tmp_path: Path) -> None:
    state = _every_field_set((3, 2, 2))
    doc, response, arrays = search.checkpoint_parts(state)
    run = {"history_rows": state.step, "pvd": [], "fixed_config": None}
    rf.save_checkpoint(tmp_path / rf.CHECKPOINT, doc | run, response, arrays)
    back = search.state_from_checkpoint(*rf.load_checkpoint(tmp_path / rf.CHECKPOINT))
    for f in dataclasses.fields(SearchState):
        a, b = getattr(state, f.name), getattr(back, f.name)
        if f.metadata["store"] == "none":
            assert b == f.default, f.name  # lives within one step
        elif isinstance(a, np.ndarray):
            assert np.array_equal(a, b) and a.dtype == b.dtype, f.name
        elif isinstance(a, ParentPath):
            pairs = zip(a.arrays().values(), b.arrays().values())
            assert all(np.array_equal(x, y) for x, y in pairs), f.name
        elif isinstance(a, Response):
            assert np.array_equal(a.u, b.u) and np.array_equal(a.element_energy, b.element_energy)
            assert (a.compliance, a.strain_energy) == (b.compliance, b.strain_energy)
        else:
            assert a == b and type(a) is type(b), f.name


def test_the_second_start_keeps_the_run_fields_only() -> None:
    state = _every_field_set((3, 2, 2))
    start = np.ones((3, 2, 2), dtype=bool)
    fresh = search.restarted(state, start)
    for f in dataclasses.fields(SearchState):
        if f.name == "solid":
            assert fresh.solid is start
        elif f.metadata["run"]:
            assert getattr(fresh, f.name) is getattr(state, f.name), f.name
        else:
            default = f.default_factory() if f.default is dataclasses.MISSING else f.default
            assert getattr(fresh, f.name) == default, f.name


def test_a_step_writes_nothing_and_leaves_its_state_alone(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    shutil.copytree(BASE_RUNS / "judged_2d", folder)
    cfg = load(folder / "config.resolved.toml")
    from optimize import backend_from_config

    opt = CAIESO(cfg, backend_from_config(cfg), folder)
    opt.restore()
    before = dataclasses.replace(
        opt.state, targets=list(opt.state.targets), times=dict(opt.state.times)
    )
    files = sorted((p.relative_to(folder), p.stat().st_mtime_ns) for p in folder.rglob("*"))
    after, res = search.step(opt.state, opt.analyse, opt.setting)
    assert sorted((p.relative_to(folder), p.stat().st_mtime_ns) for p in folder.rglob("*")) == files
    for f in dataclasses.fields(SearchState):
        a, b = getattr(before, f.name), getattr(opt.state, f.name)
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a is b or a == b, f.name
    assert after.step == before.step + 1 and res.record.step == before.step
    assert not np.array_equal(after.solid, before.solid)
