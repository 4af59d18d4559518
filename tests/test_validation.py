"""The validation studies at smoke scale: each runs, and its numbers meet their truths."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from validation.cantilever import large_deflection_study, linear_study
from validation.elastica import MATTIASSON, elastica
from validation.initial_shapes import STARTS, folder_of, initial_shapes_study
from validation.paper import paper_study
from validation.snapthrough import hmps_snap_factor, snapthrough_study
from validation.topology import topology_study

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("alpha", sorted(MATTIASSON))
def test_elastica_by_shooting_matches_mattiasson(alpha: float) -> None:
    w, u = MATTIASSON[alpha]
    e = elastica(alpha)
    # the published values have 5 significant digits: half a unit in the last is <= 3.2e-4 relative
    assert e.w == pytest.approx(w, rel=3.2e-4) and e.u == pytest.approx(u, rel=3.2e-4)


def _check(result, fragment: str):  # noqa: ANN001, ANN202
    return next(c for c in result.checks if fragment in c.quantity)


def test_cantilever_studies() -> None:
    lin = linear_study("smoke")
    assert _check(lin, "HMPS tip / Timoshenko").passed
    # the prototype's converged FEM
    assert lin.data["fem_extrapolated_ratio"] == pytest.approx(0.987, abs=0.003)
    # a finding, reported as a failing check: at E_art = 0.1 E, HMPS is 5 % softer than the
    # converged FEM
    assert _check(lin, "converged FEM").rel_diff == pytest.approx(0.052, abs=0.005)
    # ... and a discretisation error: refined to 0.5 and 0.25 mm, HMPS converges at first order
    # (measured 1.00) to within 0.5 % of the converged FEM (measured -0.2 %; 0.5 % is twice the
    # gap between the FEM's own extrapolations from 2-0.5 mm and from 1-0.25 mm, 0.1 %, plus
    # room for Richardson on a first-order sequence); at 0.25 mm it is within the goal's 2 %
    assert _check(lin, "HMPS extrapolated tip / converged FEM").passed
    assert lin.data["hmps_rate"] == pytest.approx(1.0, abs=0.15)
    assert _check(lin, "l0 = 0.25 mm").passed
    large = large_deflection_study("smoke")
    assert not large.failed


def test_topology_study(tmp_path: Path) -> None:
    res = topology_study("smoke", tmp_path)
    # with the study's history average (EXTRA_OPTIMIZER) every check passes on the
    # 18 x 6 x 18 block, where with the paper's settings alone the HMPS design was 10.2 % less
    # stiff by FEM and 10.3 % by HMPS itself (one-voxel members)
    # the one failing check is the form against the method's own resolution: on the smoke block
    # (one-voxel members) the hmps and fem-linear designs (IoU 0.736) are further apart than
    # either backend's design under its smallest change that should not matter (hmps with the
    # 4 x 4 pad, 0.776; measured 2026-12-24; the four: 0.840, 0.776, 0.878, 0.813).  0.02 is two
    # voxels' worth of IoU on ~250-voxel designs: room for round-off to flip a tie, not for a
    # different design
    assert [c.quantity for c in res.failed] == [_check(res, "own-perturbation").quantity], [
        c.record() for c in res.failed
    ]
    own = _check(res, "own-perturbation")
    assert own.ours == pytest.approx(0.736, abs=0.02) and own.reference == pytest.approx(
        0.776, abs=0.02
    )
    assert "hmps pad4" in own.quantity
    paper_row = next(
        c
        for c in res.checks
        if c.quantity == "corner_block (scale 0.2): IoU of the hmps and fem-linear designs"
    )
    # the fixed threshold, kept as information
    assert paper_row.kind == "info" and paper_row.reference == 0.7
    # the designs are deterministic, so 0.01 only leaves room for round-off in the energies:
    # measured 2026-12-17, FEM compliance of the HMPS design -1.9 % of the fem-linear design's,
    # self-consistency 0.977 (the 1 % check passes with room), arbiter 0.994 (the HMPS design
    # the stiffer in the converged physics too, so FEM and HMPS agree with the refined FEM)
    assert _check(res, "corner_block (scale 0.2): FEM compliance").rel_diff == pytest.approx(
        -0.019, abs=0.01
    )
    assert _check(res, "self-consistency").ours == pytest.approx(0.977, abs=0.01)
    assert _check(res, "arbiter (refined FEM").ours == pytest.approx(0.994, abs=0.01)
    # hexahedra at h = l0 are far too stiff on one-voxel members (0.70 of the arbiter's compliance)
    assert _check(res, "fem-linear's own compliance").ours < 0.75
    assert res.data["clamped_beam"]["iou"] >= 0.85  # the quarter beam: measured 0.969
    assert (tmp_path / "topology_clamped_beam.png").exists()


def test_snapthrough_study(tmp_path: Path) -> None:
    res = snapthrough_study("smoke", tmp_path)
    c = _check(res, "arch")
    assert c.passed and res.data["arch"]["fem_bifurcation_before_limit"] is False
    lo, hi = res.data["arch"]["hmps_bracket"]
    assert (hi - lo) / lo <= 0.01  # bisected to 1 %


class _GradualLimit:
    """A stand-in for the HMPS backend: the equilibrium a load-controlled solve lands on.

    The fundamental branch is lambda = 1 - (1 - d)^2 (initial stiffness 2, a limit point at
    d = 1, lambda = 1, reached by gradual softening); past the limit the solve falls onto a
    remote branch d = 1.3 + 8 (lambda - 1).  The 10 % ramp step across the limit (0.985 to
    1.083) moves the displacement 4.94x the extrapolated increment, under JUMP = 5 (the 3D
    corner-block design's case: the branch had softened before the limit), but its secant
    stiffness is 4.5 % of the initial one, under SOFT = 5 %.
    """

    def solve(self, model, load_factor: float, initial=None):  # noqa: ANN001, ANN201
        a = load_factor
        d = 1.0 - math.sqrt(1.0 - a) if a <= 1.0 else 1.3 + 8.0 * (a - 1.0)
        return SimpleNamespace(u=np.array([[0.0, -d, 0.0]]), converged=True)


def test_snap_factor_finds_a_gradually_approached_limit() -> None:
    # one node, unit load: load-point displacement = d
    model = SimpleNamespace(loads=np.array([[0.0, -1.0, 0.0]]))
    r = hmps_snap_factor(model, start=0.1, max_factor=10.0, backend=_GradualLimit())
    # the closed-form limit lambda = 1 is bracketed
    assert r.bracket is not None and r.bracket[0] <= 1.0 <= r.bracket[1]
    # bisected to 1 %
    assert (r.bracket[1] - r.bracket[0]) / r.bracket[0] <= 0.01 and r.factor == pytest.approx(
        1.0, rel=0.01
    )


def test_initial_shapes_study(tmp_path: Path) -> None:
    """Method 2 at smoke scale: each of the four starts is where its run began, the
    pad holds at the paper's largest load, and every certified best design carries its load by
    the certificate's HMPS path (an imperfect model, apart from the run's judgement)."""
    from voxel import io
    from voxel.config import load
    from voxel.shapes import BLOCK_SHAPES

    res = initial_shapes_study("smoke", tmp_path)
    assert _check(res, "pad rule: smallest principal stretch").passed  # measured 0.98 at 2 400x
    (alpha,) = res.data["loads"]["loads"]
    small = res.data["small"]
    # the small-design rule: the largest load is the small design's judged failure, to 3 digits
    assert alpha == pytest.approx(small["failure"], rel=5e-3)
    base = tmp_path / "initial-shapes"
    for start in STARTS:
        run = folder_of(base, start, alpha)
        saved = io.load_design(run / "initial.npz")
        if start != "small":  # the named shape, rebuilt from the run's own configuration
            m = load(run / "config.resolved.toml").build_model()
            assert np.array_equal(saved.solid, BLOCK_SHAPES[start](m)), start
    certified = [
        s_ for s_ in STARTS if res.data[f"{s_}@{alpha:.0f}"].get("margin_hmps") is not None
    ]
    # at least 2 of the 4 starts reach a carrying design in the smoke budget (measured here)
    assert len(certified) >= 2, certified
    for start in certified:
        assert res.data[f"{start}@{alpha:.0f}"]["margin_hmps"] >= 1.0, start
    # the small design fails just below this load (the rule's margin 1.02 asks 2 % more): the run's
    # first judgement (step 0, the small design itself) finds it failing where the study's own
    # failure search put it (measured 0.15 % apart at half scale; the two bisections stop at 1 %)
    from optimize.runfolder import read_history

    first = read_history(folder_of(base, "small", alpha) / "history.csv")[0]
    assert first["stable"] == "False" and float(first["failure_load_factor"]) == pytest.approx(
        small["failure"], rel=0.02
    )
    assert {f"initial_shapes_{alpha:.0f}x_smoke.png", "initial_shapes_starts_smoke.png"} <= set(
        res.figures
    )


def test_paper_study(tmp_path: Path) -> None:
    """The paper's story at quarter scale: the pad rule, Case 1 and Case 2 certified,
    Fig. 7, and the protocol section (a)-(d) on the small design."""
    res = paper_study("smoke", tmp_path)
    # the pad rule: the material under the load stays sound at Case 2's load (measured 0.866)
    pad = _check(res, "pad rule: smallest principal stretch")
    assert pad.kind == "min" and pad.passed and res.data["pad"]["width"] == 0
    # HMPS against FEM on the top-loaded small design: a verdict
    assert _check(res, "top_load: HMPS snap-through / FEM limit").passed
    # the bottom-loaded design is a tension V: neither method finds a snap
    assert (
        res.data["beam_small_bottom"]["hmps_snap"] is None
        and res.data["beam_small_bottom"]["fem_limit"] is None
    )
    # Case 1 (1.394x): a design at the target that carries the load, by HMPS and by the FEM-TL
    # arc-length (measured: margins 1.035 / 1.049 by step 45 of 112; 40 steps here)
    for what in ("certified margin by HMPS", "certified margin by FEM-TL"):
        c = next(c for c in res.checks if "case1" in c.quantity and what in c.quantity)
        assert c.kind == "min" and c.passed, c.record()
    assert res.data["beam_case1"]["stable_at_target"] >= 1
    # Case 2 (2.324x): the first start's 40 steps grow the design until it carries 2.324x (first
    # stable at step 29, 23 % above the target's volume) and do not come down to the target
    # (benchmarks/RESULTS.md, "The second start: 16 of 16 certified"); the second start, from
    # the load-to-support corridors, carries it at the target: certified by HMPS and by FEM-TL
    c2 = res.data["beam_case2"]
    assert c2["second_from"] is not None and c2["best_step"] >= c2["second_from"]
    assert c2["first_smallest_stable_volume"] > c2["target_volume"]
    for what in ("certified margin by HMPS", "certified margin by FEM-TL"):
        c = next(c for c in res.checks if "case2" in c.quantity and what in c.quantity)
        assert c.kind == "min" and c.passed, c.record()
    # Fig. 7: the Case 1 design fails before Case 2's load
    fig7 = _check(res, "Fig. 7")
    assert fig7.kind == "max" and fig7.passed, fig7.record()
    # the protocol section: the HMPS and FEM-TL numbers of each way agree (HMPS is 2-5 % below
    # FEM throughout the validation: the particle model is softer), and the paper's protocol,
    # the load at once from rest, lands on the symmetric branch's limit, not on the bifurcation
    acc = res.data["protocol"]
    sym, judged, paper = (
        acc["b_symmetric"]["load_factor"],
        acc["c_judged"]["failure"],
        acc["a_paper"]["snap"],
    )
    assert sym == pytest.approx(acc["d_fem"]["symmetric_limit"], rel=0.05)  # measured -4.0 %
    assert judged == pytest.approx(acc["d_fem"]["bifurcation"], rel=0.05)  # measured -2.3 %
    assert paper == pytest.approx(sym, rel=0.05) and paper > 1.5 * judged
    assert "(a) paper protocol" in "\n".join(res.text)


def test_hmps_validate_writes_report_and_json(tmp_path: Path) -> None:
    out = tmp_path / "rep"
    p = subprocess.run(
        [sys.executable, "-m", "validation.cli", "cantilever", "-o", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 1  # the HMPS-vs-converged-FEM goal fails (a finding): exit 1
    data = json.loads((out / "results.json").read_text())
    checks = [c for s in data["studies"] for c in s["checks"]]
    report = (out / "report.md").read_text()
    assert (
        "**FAIL**" in report
        and "cantilever_large.png" in report
        and (out / "cantilever_large.png").exists()
    )
    for c in checks:  # every check of the JSON is a row of the report, with the same number
        assert c["quantity"] in report and f"{c['ours']:.6g}" in report
    bad = subprocess.run(
        [sys.executable, "-m", "validation.cli", "nonsense"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert bad.returncode == 2 and bad.stderr.startswith("error: unknown study")


def test_report_round_trip_and_keep_merge(tmp_path: Path) -> None:
    from validation.checks import StudyResult, info, rel
    from validation.report import load_results, merge, write_report

    a = StudyResult(
        "topology",
        [rel("topology", "IoU", 0.9, 1.0, 0.2, "x")],
        ["a.png"],
        {"k": 1.5},
        3.0,
        "full-2d",
        "2026-12-14T00:00:00",
    )
    b = StudyResult(
        "topology",
        [info("topology", "C", 2.0, 1.0, "y")],
        [],
        {},
        4.0,
        "full-3d",
        "2026-12-14T01:00:00",
    )
    write_report([a], "full-2d", tmp_path, 3.0)
    old = load_results(tmp_path / "results.json")
    assert (
        old[0].checks == a.checks
        and old[0].data == a.data
        and (old[0].scale, old[0].date) == (a.scale, a.date)
    )
    # the 3D study is added (another scale), a rerun of the 2D one replaces it in place
    a2 = StudyResult(
        "topology", [rel("topology", "IoU", 0.95, 1.0, 0.2, "x")], [], {}, 5.0, "full-2d", "later"
    )
    merged = merge(old, [b, a2])
    assert [(r.scale, r.date) for r in merged] == [("full-2d", "later"), ("full-3d", b.date)]
    md, _ = write_report(merged, "full", tmp_path, 9.0)
    text = md.read_text()
    assert (
        "## topology (full-2d scale, later, 5 s)" in text and "## topology (full-3d scale" in text
    )
    assert "**1 of 1 checks pass**" in text  # the info row has no verdict


def test_hmps_validate_keep_refuses_a_foreign_results_file(tmp_path: Path) -> None:
    (tmp_path / "results.json").write_text('{"studies": [{"checks": []}]}')
    p = subprocess.run(
        [sys.executable, "-m", "validation.cli", "cantilever", "--keep", "-o", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 2 and "not a results file" in p.stderr and "Traceback" not in p.stderr


def test_hmps_validate_merge_joins_a_report_made_elsewhere(tmp_path: Path) -> None:
    """``--merge SRC -o DIR``: SRC's studies replace DIR's of the same name and scale, the others
    stay, SRC's figures are copied; a source without a report is a one-line error."""
    from validation.checks import StudyResult, at_least, info
    from validation.report import load_results, write_report

    committed, scratch = tmp_path / "docs", tmp_path / "scratch"
    old2d = StudyResult("paper", [info("paper", "C", 1.0, 1.0, "x")], [], {}, 3.0, "full-2d", "d1")
    old3d = StudyResult("paper", [info("paper", "C3", 1.0, 1.0, "x")], [], {}, 3.0, "half-3d", "d1")
    write_report([old2d, old3d], "full-2d", committed, 0.0)
    new3d = StudyResult(
        "paper", [at_least("paper", "margin", 0.9, 1.0, "y")], ["fig.png"], {}, 7.0, "half-3d", "d2"
    )
    write_report([new3d], "half-3d", scratch, 7.0)
    (scratch / "fig.png").write_bytes(b"png")
    p = subprocess.run(
        [sys.executable, "-m", "validation.cli", "--merge", str(scratch), "-o", str(committed)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    # the merged report has a failing check (0.9 < 1): exit 1, as a run
    assert p.returncode == 1, p.stderr
    merged = load_results(committed / "results.json")
    assert [(r.scale, r.date) for r in merged] == [("full-2d", "d1"), ("half-3d", "d2")]
    assert (committed / "fig.png").read_bytes() == b"png"
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "validation.cli",
            "--merge",
            str(tmp_path / "none"),
            "-o",
            str(committed),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert (
        bad.returncode == 2
        and bad.stderr.startswith("error: --merge:")
        and "Traceback" not in bad.stderr
    )
    both = subprocess.run(
        [
            sys.executable,
            "-m",
            "validation.cli",
            "paper",
            "--merge",
            str(scratch),
            "-o",
            str(committed),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert both.returncode == 2 and "runs no study" in both.stderr


@pytest.mark.parametrize("case", ["case1", "case2"])
def test_the_full_block_one_case_scales_run_the_paper_study_alone(
    case: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """``--scale full-3d-case1`` / ``full-3d-case2`` run only the paper study (the other
    studies have no case at that scale), and its block part runs that case only."""
    from validation import paper, report
    from validation.checks import StudyResult, info

    seen: list[tuple[str, str]] = []

    def fake(name: str):  # noqa: ANN202
        def study(scale: str, out: Path, resume: bool) -> StudyResult:
            seen.append((name, scale))
            return StudyResult(name, [info(name, "x", 1.0, 1.0, "y")], [], {}, 1.0)

        return study

    monkeypatch.setattr(
        report,
        "STUDIES",
        {n: (fake(n),) for n in ("cantilever", "topology", "snapthrough", "paper")},
    )
    scale = f"full-3d-{case}"
    out = report.run_studies(["all"], scale, tmp_path)
    assert seen == [("paper", scale)] and [r.scale for r in out] == [scale]
    assert paper.SCALES[scale]["block"] == 1.0 and paper.SCALES[scale]["block_cases"] == (case,)
    assert "block_cases" not in paper.SCALES["full-3d"]  # the full scale keeps both cases
