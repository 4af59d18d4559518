"""The paper's cases (validation.cases): the load-pad rule, measured."""

from __future__ import annotations

from pathlib import Path

import pytest

from voxel.config import load_text

from optimize.stability import min_stretch

from validation.cases import (
    CASE1,
    CASE2,
    MIN_STRETCH,
    choose_pad,
    model_text,
    pad_region,
    pad_stretch,
)


def test_the_cases_are_the_papers_ratios() -> None:
    assert CASE1 == pytest.approx(18000 / 12910, rel=1e-15) and CASE2 == pytest.approx(
        30000 / 12910, rel=1e-15
    )
    assert round(CASE1, 3) == 1.394 and round(CASE2, 3) == 2.324


def test_pad_rule_on_the_quarter_beam(tmp_path: Path) -> None:
    """The rule as the study runs it: the quarter beam's small design fails at ~960x (HMPS,
    a bifurcation: tests/test_stability.py), and at Case 2's 2.324x of that the point load's
    voxels keep a smallest stretch of 0.866 (measured): the paper's point load is kept."""
    c = choose_pad("clamped_beam", 0.25, tmp_path / "pad")
    # the judgement's 2 % bracket
    assert c.width == 0 and c.small_failure == pytest.approx(960.0, rel=0.02)
    assert c.load == pytest.approx(CASE2 * c.small_failure, rel=1e-12)
    # the number the rule rests on, measured again independently of the rule's bookkeeping
    model = load_text(model_text("clamped_beam", 0.25, c.width), "<pad>").build_model()
    st, det, conv = pad_stretch(model, c.load)
    # from rest here, along the rule's PAD_RAMP there: the same equilibrium, each to Newton's
    # residual tolerance (measured 1.6e-6 apart)
    assert conv and det > 0 and st >= MIN_STRETCH and st == pytest.approx(c.stretch, rel=1e-5)
    # the choice is kept: a resumed study reuses it without designing again
    again = choose_pad("clamped_beam", 0.25, tmp_path / "pad")
    assert again == c


def test_pad_rule_widens_the_pad_where_the_point_load_crushes(tmp_path: Path) -> None:
    """At 5 000x the quarter beam's point load is near its crush (~6 000x at any scale: the
    voxels and the thickness do not scale): the rule refuses it, each refused width measured
    below the floor, and picks the narrowest pad that holds."""
    c = choose_pad("clamped_beam", 0.25, tmp_path / "pad", load=5000.0, judge=False)
    assert c.width > 0 and c.small_failure is None
    refused, chosen = c.tried[:-1], c.tried[-1]
    assert refused and all(
        not t["converged"] or t["stretch"] < MIN_STRETCH or t["jacobian"] <= 0 for t in refused
    )
    assert chosen["width"] == c.width and chosen["stretch"] >= MIN_STRETCH
    m = load_text(model_text("clamped_beam", 0.25, c.width), "<pad>").build_model()
    region = pad_region(m)
    # around the mid-span pad, away from the supports
    assert region.sum() > 0 and not region[0].any()
    from hmps import HMPSBackend

    r = HMPSBackend().solve(m, load_factor=5000.0)
    assert min_stretch(m, r.u, region) >= MIN_STRETCH


def test_from_full_budget_stops_a_run_that_never_reaches_the_target() -> None:
    """A run from the full domain gets plain IESO's step count to the target plus its CA budget;
    the count is the geometric one, ln(V_r) / ln(1 - lambda) = 58.4 for V_r 0.05 at lambda 0.05
    (the integer ceilings of each step's removal make it 59 at most)."""
    import math
    from types import SimpleNamespace

    from optimize.stops import from_full_budget

    n = 33560
    run = SimpleNamespace(
        reached_target=False,
        n_design=n,
        n_target=math.ceil(0.05 * n),
        opt=SimpleNamespace(removal_rate=0.05, removal_mode="relative"),
        step=0,
    )
    stop = from_full_budget(50)
    k = math.ceil(math.log(0.05) / math.log(0.95))  # 59
    run.step = k + 49
    assert stop(run) == ""
    run.step = k + 50
    assert "not reached" in stop(run) and f"in {k}," in stop(run)
    run.reached_target = True  # once at the target, the run's own budget counts
    assert stop(run) == ""


def test_a_3d_runs_designs_read_back_from_its_vtu_fields(tmp_path: Path) -> None:
    """The 3D figures (Fig. 10) read each step's design from the run's VTU field: the solid
    cells found by their centres must be the step's design file voxel for voxel (the design
    files are written at the target; the field of every step)."""
    import numpy as np

    from voxel import io

    from optimize.driver import run_in_folder

    from validation.paper import _solid_of_step

    text = model_text("corner_block", 0.2, 4) + (
        '[solver]\nbackend = "fem-linear"\nload_factor = 1.0\n[optimizer]\nvolume_ratio = '
        "0.3\nremoval_rate = 0.2\nca_rate = 0.05\nsteps = 2\nstop_on_repeat = false\n"
    )
    run = run_in_folder(load_text(text, "<t>"), tmp_path / "run", None, ["test"])
    at_target = [t["step"] for t in run.targets]
    assert at_target, "the run reaches the target (0.3 at 20 % per step: step 6)"
    for step in at_target:
        design = io.load_design(run.run / "designs" / f"step_{step:04d}.npz").solid
        # force the VTU path
        (run.run / "designs" / f"step_{step:04d}.npz").rename(tmp_path / "moved.npz")
        assert np.array_equal(_solid_of_step(run, step), design)
