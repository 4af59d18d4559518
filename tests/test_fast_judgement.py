"""The fast judgement: the short ramp and the parent's starts give the full judgement's verdicts.

Each shortcut (optimize.stability.SHORT_RAMP, PARENT_START) is checked three ways: on the
designs of judged runs, design by design against the full judgement (the truth it must
reproduce); forced to fall back once; and on designs that fail on their path (a column past
Euler's load, an arch past its limit), which must still fail, where the full judgement says.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from voxel.config import load_text
from voxel.problems import arch

from hmps import HMPSBackend

from optimize import driver, stability
from optimize.stability import ParentPath, judge_path

from .test_stability import COLUMN, LARGE, small_design, small_failure  # noqa: F401  (fixtures)


def scaled(path: ParentPath, factor: float) -> ParentPath:
    """A parent's path moved to ``factor`` x its load, its states scaled with it (the straight
    extrapolation: what a parent judged at the new load would lend, on a straight path)."""
    return dataclasses.replace(
        path,
        design_load=path.design_load * factor,
        states={a * factor: u * factor for a, u in path.states.items()},
        rates={a * factor: v for a, v in path.rates.items()},
    )


def same(fast: stability.PathVerdict, full: stability.PathVerdict) -> bool:
    """The same verdict: both stable, or both failing at the same load to the judgement's 2 %."""
    if fast.stable != full.stable:
        return False
    return (
        fast.stable
        or abs(fast.failure_factor - full.failure_factor)
        <= stability.FAILURE_TOL * full.failure_factor
    )


@pytest.mark.parametrize("ratio", [1.394, 2.324])
def test_the_fast_judgement_gives_the_full_verdict_on_every_design_of_a_quarter_beam_run(
    small_design,
    small_failure,
    ratio: float,
    tmp_path: Path,  # noqa: ANN001, F811
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Case 1 (1.394x the small design's failure) and Case 2 (2.324x): each design of the run,
    judged fast (what drives the run) and in full beside it."""
    model, _ = small_design
    cfg = load_text(
        LARGE.format(alpha=ratio * small_failure, steps=10, certify="false"), "large.toml"
    )
    judge = stability.judge_path
    pairs = []

    straight: list[bool] = []

    def both(backend, m, alpha, start_mode=None, margin=1.0, parent=None, predict=False):  # noqa: ANN001, ANN202
        assert predict  # the run's judgement is the fast one (the default)
        fast = judge(
            backend, m, alpha, start_mode=start_mode, margin=margin, parent=parent, predict=predict
        )
        full = judge(backend, m, alpha, start_mode=start_mode, margin=margin)
        pairs.append((fast, full, parent is not None))
        straight.append(parent is not None and parent.straight)
        return fast

    monkeypatch.setattr(driver, "judge_path", both)
    driver.run_in_folder(cfg, tmp_path / "run", initial_solid=model.solid)
    print(
        f"{len(pairs)} designs, {sum(f.stable for f, _, _ in pairs)} stable; short ramps "
        f"{sum(f.cost['short'] for f, _, _ in pairs):.0f}, "
        f"fallbacks {sum(f.fallbacks for f, _, _ in pairs)}; judging fast "
        f"{sum(f.seconds for f, _, _ in pairs):.1f} s, full "
        f"{sum(g.seconds for _, g, _ in pairs):.1f} s"
    )
    assert len(pairs) >= 11
    diff = [(k, f.summary(), g.summary()) for k, (f, g, _) in enumerate(pairs) if not same(f, g)]
    assert not diff, diff
    # the short ramp is taken only after a straight parent; the quarter beam's designs near
    # their failure are not straight (measured: 2-30 % against STRAIGHT's 1 %), so here the
    # fast judgement must be the full one (the box below takes the short ramp)
    assert all(
        lent and parent_straight
        for (f, _, lent), parent_straight in zip(pairs, straight)
        if f.cost["short"]
    )
    for f, g, _ in pairs:
        if f.stable:
            # the same equilibrium at the design load: the solves' tolerance (1e-5 relative
            # residual) fixes the compliance to ~1e-5
            assert f.response.compliance == pytest.approx(g.response.compliance, rel=1e-4)
            # ... and the same lowest eigenvalue to LOBPCG's 1e-3 residual (~1e-5 absolute,
            # stability.EIG_TOL)
            assert f.lowest_eigenvalue == pytest.approx(g.lowest_eigenvalue, abs=1e-4)


#: Issue 39's far-from-failure case (benchmarks/box_cantilever.toml): a 3D box cantilever,
#: 24 x 8 x 8 voxels, 1 N on its tip face at load factor 1, judged (hmps, steps > 0).
BOX = """
[model]
problem = "box"
shape = [24, 8, 8]
l0 = 1e-3
symmetry = ["z"]
[[model.support]]
face = "-x"
fix = "xyz"
[[model.load]]
face = "+x"
force = [0.0, -1.0, 0.0]
spread = "even"
[solver]
backend = "hmps"
load_factor = 1.0
[optimizer]
volume_ratio = 0.3
removal_rate = 0.1
ca_rate = 0.01
steps = 4
stop_on_repeat = false
certify = false
"""


def test_the_short_ramp_judges_a_run_far_from_failure_as_the_full_ramp_does(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every design of the box cantilever's run at 1x, judged fast and in full: the same verdict,
    compliance and eigenvalue; and the short ramp judged all but the first (its paths are
    straight to ~1e-4, measured)."""
    judge = stability.judge_path
    pairs = []

    def both(backend, m, alpha, start_mode=None, margin=1.0, parent=None, predict=False):  # noqa: ANN001, ANN202
        assert predict  # the run's judgement is the fast one (the default)
        fast = judge(
            backend, m, alpha, start_mode=start_mode, margin=margin, parent=parent, predict=predict
        )
        pairs.append((fast, judge(backend, m, alpha, start_mode=start_mode, margin=margin)))
        return fast

    monkeypatch.setattr(driver, "judge_path", both)
    driver.run_in_folder(load_text(BOX, "box.toml"), tmp_path / "run")
    assert len(pairs) >= 12
    for k, (f, g) in enumerate(pairs):
        assert f.stable and g.stable, k
        # both solves to 1e-5 relative residual
        assert f.response.compliance == pytest.approx(g.response.compliance, rel=1e-4)
        # LOBPCG to EIG_TOL: ~1e-5
        assert f.lowest_eigenvalue == pytest.approx(g.lowest_eigenvalue, abs=1e-4)
    assert pairs[0][0].cost["short"] == 0.0 and all(
        f.cost["short"] == 1.0 and f.solves == 1 for f, _ in pairs[1:]
    )


def test_the_short_ramp_falls_back_when_the_path_is_not_straight(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A parent that says 'straight' for a design whose path is not (the arch at 0.8 of its
    limit softens by far more than 1 %): the short ramp is tried, its straightness test fails
    once, and the full ramp gives the full judgement's verdict."""
    m = arch(span=40, rise=6, thickness=2)
    hb = HMPSBackend()
    # the HMPS arch limit is 1 812x (tests/test_stability)
    full = judge_path(hb, m, 1450.0, margin=1.02)
    assert full.stable and full.path is not None
    # the arch's path is curved: a straight one would not test the fallback
    assert full.cost["straightness"] > stability.STRAIGHT
    parent = dataclasses.replace(full.path, straight=True)
    fast = judge_path(hb, m, 1450.0, margin=1.02, parent=parent, predict=True)
    # the short ramp's solve at the design load was spent
    assert fast.fallbacks == 1 and fast.cost["short"] == 0.0 and fast.solves == full.solves + 1
    assert same(fast, full) and fast.response.compliance == pytest.approx(
        full.response.compliance, rel=1e-4
    )


def test_a_parent_state_that_fails_a_test_is_solved_again_from_the_point_below(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The parent's starts on a curved path (the arch; PARENT_START, off by default, on here):
    kept where every test passes with room to spare; forced to fail (BRANCH = 0: no trapezoid
    is that exact), the point is solved again from the one below, once, and the rest of the
    ramp is the full judgement's."""
    monkeypatch.setattr(stability, "PARENT_START", True)
    m = arch(span=40, rise=6, thickness=2)
    hb = HMPSBackend()
    full = judge_path(hb, m, 1450.0, margin=1.02)
    fast = judge_path(hb, m, 1450.0, margin=1.02, parent=full.path, predict=True)
    # every ramp point and the margin from the parent
    assert fast.parent_points == len(stability.RAMP) + 1 and fast.fallbacks == 0
    assert same(fast, full) and fast.response.compliance == pytest.approx(
        full.response.compliance, rel=1e-4
    )
    monkeypatch.setattr(stability, "BRANCH", 0.0)
    forced = judge_path(hb, m, 1450.0, margin=1.02, parent=full.path, predict=True)
    assert forced.fallbacks == 1 and forced.parent_points == 0
    assert forced.solves == full.solves + 1 and same(forced, full)
    assert forced.response.compliance == pytest.approx(full.response.compliance, rel=1e-4)


def test_a_parent_of_another_load_lends_nothing() -> None:
    m = arch(span=40, rise=6, thickness=2)
    hb = HMPSBackend()
    v = judge_path(hb, m, 1000.0)
    w = judge_path(hb, m, 1100.0, parent=v.path)
    assert w.parent_points == 0 and w.fallbacks == 0 and w.cost["short"] == 0.0


def test_the_column_past_euler_and_the_arch_past_its_limit_still_fail_with_every_shortcut_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Designs that fail on their path, each given the most tempting parent: the straight path
    of the same design judged stable at a lower load, moved to the design load.  The short ramp
    (and, for the arch, the parent's starts of the full ramp too) must still find the failure,
    where the full judgement finds it."""
    monkeypatch.setattr(stability, "PARENT_START", True)
    column = load_text(
        COLUMN, "<column>"
    ).build_model()  # Euler ~32 090 N, judged 30 647x (tests/test_stability)
    hb = HMPSBackend()
    low = judge_path(hb, column, 15000.0, margin=1.02)
    # a column's prebuckling path is straight
    assert low.stable and low.path is not None and low.path.straight
    for alpha in (40000.0, 90000.0):
        full = judge_path(hb, column, alpha, margin=1.02)
        fast = judge_path(
            hb, column, alpha, margin=1.02, parent=scaled(low.path, alpha / 15000.0), predict=True
        )
        assert not full.stable and full.kind == "bifurcation"
        assert fast.fallbacks == 1 and not fast.stable and same(fast, full), (
            fast.summary(),
            full.summary(),
        )
    a = arch(span=40, rise=6, thickness=2)  # HMPS limit 1 812x
    low = judge_path(hb, a, 900.0, margin=1.02)
    assert low.stable and low.path is not None
    full = judge_path(hb, a, 2000.0, margin=1.02)
    for parent in (
        scaled(low.path, 2000.0 / 900.0),
        dataclasses.replace(scaled(low.path, 2000.0 / 900.0), straight=True),
    ):
        fast = judge_path(hb, a, 2000.0, margin=1.02, parent=parent, predict=True)
        assert not full.stable and full.kind == "limit"
        assert not fast.stable and same(fast, full), (fast.summary(), full.summary())
        # the HMPS limit (tests/test_stability), to its 2 % bracket
        assert fast.failure_factor == pytest.approx(1812.5, rel=0.03)


def test_a_fast_judged_run_stopped_and_resumed_is_the_uninterrupted_run(tmp_path: Path) -> None:
    """The parent's path is in the checkpoint: a box run stopped after step 5 (its next design
    judged by the short ramp from that path) and resumed has the uninterrupted run's history,
    to the bit of its printed compliances."""
    from optimize import runfolder as rf

    cfg = load_text(BOX, "box.toml")
    whole = driver.run_in_folder(cfg, tmp_path / "whole")

    def stop_after_5(run: driver.CAIESO) -> str:
        if run.step == 6:
            run.stop_requested = "test"
        return ""

    driver.run_in_folder(cfg, tmp_path / "cut", stop_when=stop_after_5)
    assert len(rf.read_history(tmp_path / "cut" / "history.csv")) == 6
    driver.run_in_folder(cfg, tmp_path / "cut", resume=True)
    a, b = (
        rf.read_history(tmp_path / "whole" / "history.csv"),
        rf.read_history(tmp_path / "cut" / "history.csv"),
    )
    assert len(a) == len(b) == whole.step
    assert [(r["design_solid"], r["compliance_J"], r["stable"], r["judge_solves"]) for r in a] == [
        (r["design_solid"], r["compliance_J"], r["stable"], r["judge_solves"]) for r in b
    ]
    # the first step after the resume took the short ramp, from the checkpoint's path
    assert b[6]["judge_solves"] == "1"


def test_the_tangent_predictor_option_moves_only_the_start_on_the_arch(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The full ramp's solves started from the tangent predictor (the fast judgement's) against
    from the state below (the full judgement's), on the arch's curved path below its limit and
    past it: the same verdict and equilibrium, and Newton's first step saved at each rung above
    the first (the predictor is that step: Newton's first step from the state below is the load
    increment times ``K_t^-1 q``; measured at 1 450x: 11 against 14 Newton iterations in 4 solves).
    Off (PREDICTOR = False, the default: it changes verdicts near failure, see its docstring),
    the solves are the full ones."""
    m = arch(span=40, rise=6, thickness=2)
    hb = HMPSBackend()
    monkeypatch.setattr(stability, "PREDICTOR", True)
    full = {}
    for alpha in (1450.0, 2000.0):  # 0.8x and 1.1x the HMPS limit (1 812x, tests/test_stability)
        full[alpha] = g = judge_path(hb, m, alpha, margin=1.02)
        fast = judge_path(hb, m, alpha, margin=1.02, predict=True)
        print(
            f"{alpha:g}x: Newton iterations {fast.cost['newton']:.0f} from the predictor, "
            f"{g.cost['newton']:.0f} from the state below; {fast.solves} solves"
        )
        assert same(fast, g), (fast.summary(), g.summary())
        if g.stable:
            assert fast.solves == g.solves  # the same rungs
            # both solves to 1e-5 relative residual
            assert fast.response.compliance == pytest.approx(g.response.compliance, rel=1e-4)
            assert fast.cost["newton"] <= g.cost["newton"] - (fast.solves - 1)
    monkeypatch.setattr(stability, "PREDICTOR", False)
    off = judge_path(hb, m, 1450.0, margin=1.02, predict=True)
    assert off.solves == full[1450.0].solves and off.cost["newton"] == full[1450.0].cost["newton"]


def test_the_snap_ramp_with_the_predictor_finds_the_same_snap(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The certificate's HMPS ramp (hmps_snap_factor) from the tangent predictor: the arch's
    limit in the same bracket, one Newton iteration saved at every ramp step after the first
    (measured 73 against 87 iterations for its 15 solves)."""
    m = arch(span=40, rise=6, thickness=2)
    out = {}
    for on in (False, True):
        monkeypatch.setattr(stability, "PREDICTOR", on)
        hb = HMPSBackend(tol=1e-5, max_steps=200_000)
        its: list[int] = []
        solve = hb.solve

        def counted(*a, _solve=solve, _its=its, **k):  # noqa: ANN002, ANN003, ANN202
            r = _solve(*a, **k)
            _its.append(r.info.get("newton_iterations", 0))
            return r

        monkeypatch.setattr(hb, "solve", counted)
        out[on] = (stability.hmps_snap_factor(m, 900.0, 4000.0, backend=hb), its)
    (off, n_off), (on, n_on) = out[False], out[True]
    # the same ramp and bisection
    assert on.bracket == pytest.approx(off.bracket, rel=1e-9) and on.solves == off.solves
    # the HMPS limit (tests/test_stability), to its 1 % bracket
    assert on.factor == pytest.approx(1812.5, rel=0.01)
    # about one a solve (the probe and the first rung have no predictor)
    assert sum(n_on) <= sum(n_off) - (len(n_on) - 3)
