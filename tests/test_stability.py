"""The path judgement (optimize.stability) and the certificates, against the FEM arc-length."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from voxel import io
from voxel.config import load_text
from voxel.model import mirror_field
from voxel.problems import arch, cantilever

from hmps import HMPSBackend

from fem_reference import TotalLagrangianBackend, imperfect_model, limit_load
from fem_reference.assembly import assemble_free, dofs_of, element_stiffness

from optimize import runfolder as rf
from optimize import tangent
from optimize.driver import design_hash, run_in_folder
from optimize.stability import (
    RAMP,
    TangentModes,
    hidden_snap,
    hmps_snap_factor,
    judge_path,
    min_jacobian,
    min_stretch,
)

from .conftest import cli, kill_and_resume

#: The quarter-size clamped beam, top load: its small-deformation IESO design is an arch
#: that bifurcates (FEM 986x, HMPS 960x).
SMALL = """
[model]
problem = "clamped_beam"
scale = 0.25
load_edge = "top"
[solver]
backend = "hmps"
load_factor = 1.0
[optimizer]
volume_ratio = 0.2
removal_rate = 0.05
filter_radius = 3.0
steps = 0
"""


@pytest.fixture(scope="module")
def small_design(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    """The quarter beam's small-deformation design (IESO, HMPS, 2.7 s) and the FEM bifurcation of
    its perfect path."""
    folder = tmp_path_factory.mktemp("small")
    run = run_in_folder(load_text(SMALL, "small.toml"), folder / "run")
    model = run.model.with_solid(io.load_design(folder / "run" / "best.npz").solid)
    perfect = limit_load(
        model, stop_at_bifurcation=True, keep_states=True, max_steps=120, steps_after_limit=4
    )
    return model, perfect


@pytest.fixture(scope="module")
def arch_limit():  # noqa: ANN201
    """The shallow clamped arch (no bifurcation before its limit) and its FEM limit load (1853x)."""
    m = arch(span=40, rise=6, thickness=2)
    fem = limit_load(m, max_steps=120, steps_after_limit=4)
    assert not fem.bifurcation_before_limit
    return m, fem.limit_load_factor


def test_the_hmps_tangent_is_symmetric_and_close_to_the_fem_stiffness(small_design) -> None:  # noqa: ANN001
    model, _ = small_design
    modes = TangentModes(model, HMPSBackend())
    A = modes._operator(np.zeros(model.node_shape + (3,)))
    rng = np.random.default_rng(7)
    v, w = rng.standard_normal((2, modes.n))
    # the Hessian of an energy is symmetric: the one-sided difference errs by ~1e-7 (h |v| / l0)
    assert float(w @ A.matvec(v)) == pytest.approx(float(v @ A.matvec(w)), rel=1e-5)
    # the tangent at rest is the HMPS linear stiffness: CG on it gives the displacement the
    # explicit relaxation reaches at a load in the linear range (strains ~1e-7), to the
    # relaxation's residual 1e-6 (the displacement error is the residual times the condition, ~1e-4)
    u = modes.linear_response(1.0)
    r = HMPSBackend(tol=1e-6).solve(model, load_factor=1.0)
    assert np.linalg.norm(u - r.u) < 1e-3 * np.linalg.norm(r.u)
    # and softer than the hex8 stiffness of the same voxels, as calibrated (docs/hmps.md: E_art
    # 0.1 E, the cantilever 5 % softer); on this design's response the energy ratio is 0.88
    x = modes.dofs.from_grid(u)
    K0 = (
        assemble_free(
            model, dofs_of(model), element_stiffness(model.material.E, model.material.nu, model.l0)
        )
        / modes.scale
    )
    assert 0.8 < float(x @ A.matvec(x)) / float(x @ (K0 @ x)) < 1.0


def test_hmps_arc_length_finds_the_arch_limit_and_the_quarter_design_bifurcation(
    arch_limit, small_design
) -> None:  # noqa: ANN001
    m, fem_limit = arch_limit
    b = HMPSBackend()
    lp = b.limit_point(m, 900.0, 4000.0)
    ramp = hmps_snap_factor(m, 900.0, 4000.0)
    # the same discrete model by two methods: the ramp bisects to 1 % (its midpoint errs by
    # up to 0.5 %), the arc length reads the peak to 0.1 % (measured 1 812.96x against 1 812.27x)
    assert lp.kind == "limit" and lp.load_factor == pytest.approx(ramp.factor, rel=0.005)
    # HMPS against FEM: -2.2 % measured, the validation's 3 % band (docs/validation)
    assert lp.load_factor == pytest.approx(fem_limit, rel=0.03)
    model, perfect = small_design
    bif = b.limit_point(model, 500.0, 3000.0)
    # the perfect symmetric model passes its bifurcation on the symmetric branch: flagged, at
    # the FEM's within 5 % (measured 960.1x against 986x, the judgement's 959.7x)
    assert bif.kind == "bifurcation" and bif.load_factor == pytest.approx(
        perfect.bifurcation_load_factor, rel=0.05
    )


def test_judgement_finds_the_arch_limit(arch_limit) -> None:  # noqa: ANN001
    m, fem_limit = arch_limit
    tl = judge_path(TotalLagrangianBackend(), m, 1.5 * fem_limit)
    # the same discretisation under load control: the bracket (2 %) holds the arc-length limit
    assert tl.kind == "limit" and tl.bracket[0] <= fem_limit <= tl.bracket[1] * 1.001
    assert tl.failure_factor == pytest.approx(fem_limit, rel=0.02)
    hm = judge_path(HMPSBackend(), m, 1.5 * fem_limit)
    # HMPS against FEM: the validation's arch snap differs by -1.9 % (docs/validation), the
    # judgement (measured -2.2 %) is that difference plus half its 2 % bracket: 3 %
    assert not hm.stable and hm.kind == "limit"
    assert hm.failure_factor == pytest.approx(fem_limit, rel=0.03)
    assert (hm.bracket[1] - hm.bracket[0]) / hm.bracket[0] <= 0.02
    assert hm.margin == pytest.approx(hm.failure_factor / (1.5 * fem_limit))


@pytest.mark.parametrize("newton", [False, True])
def test_judgement_finds_the_bifurcation_of_the_quarter_beam_design(
    small_design, newton: bool
) -> None:  # noqa: ANN001
    model, perfect = small_design
    fem_bif = perfect.bifurcation_load_factor
    # docs/validation: 986x
    assert perfect.bifurcation_before_limit and fem_bif == pytest.approx(986.0, rel=0.01)
    alpha = 1.4 * fem_bif
    tl = judge_path(TotalLagrangianBackend(), model, alpha)
    # a symmetric model under Newton stays on its symmetric branch: the tangent's lowest
    # eigenvalue crosses zero where the arc-length's det K changed sign (interpolated: 1 %)
    assert tl.kind == "bifurcation" and tl.failure_factor == pytest.approx(fem_bif, rel=0.01)
    hm = judge_path(HMPSBackend(), model, alpha, newton=newton)
    # HMPS: the same bifurcation, 2.7 % lower (the softer particle model: the snap study's
    # mode-imperfect HMPS snap is 956x, -3.0 %); 5 % is the HMPS-vs-FEM goal of the validation
    assert hm.kind == "bifurcation" and hm.failure_factor == pytest.approx(fem_bif, rel=0.05)
    # the state it returns (the last stable one) is stable
    assert hm.lowest_eigenvalue is not None and hm.lowest_eigenvalue > 0
    assert hm.response.load_factor < hm.failure_factor
    # at 3x its failure load the ramp point 0.5x is itself past the bifurcation (the snap test
    # alone passes it): the judgement steps back below it and finds the same failure
    far = judge_path(HMPSBackend(), model, 3.0 * fem_bif, newton=newton)
    assert far.kind == "bifurcation" and far.failure_factor == pytest.approx(
        hm.failure_factor, rel=0.02
    )
    assert far.lowest_eigenvalue > 0 and far.response.load_factor < far.failure_factor
    # the mode is antisymmetric about the mid-span plane (a sway), as the FEM buckling mode
    phi = hm.mode_grid
    mirrored = mirror_field(phi, 0, vector=True)
    assert np.linalg.norm(phi + mirrored) < 0.05 * np.linalg.norm(phi - mirrored)


def test_a_stable_design_is_reported_stable(small_design) -> None:  # noqa: ANN001
    model, perfect = small_design
    alpha = 0.8 * perfect.bifurcation_load_factor
    v = judge_path(HMPSBackend(), model, alpha)
    assert v.stable and v.failure_factor is None and v.margin is None and v.kind == "stable"
    # the coarse ramp (no step halved), one eigensolve
    assert v.response.load_factor == alpha and v.solves == len(RAMP) and v.eigensolves == 1
    # the lowest eigenvalue at 0.8 of the bifurcation is the buckling mode's (the reference
    # pencil, tangent.EIG_PENCIL; measured 0.1405, above the E_art floor's ~0.08); with the one
    # at 0.9 (0.0604), extrapolated linearly in the load, it vanishes at the FEM-TL bifurcation of
    # the perfect path within 5 % (measured 0.975 of it: HMPS bifurcates 2-3 % lower, as the
    # certificates below find)
    assert "stable at" in v.summary()
    w = judge_path(HMPSBackend(), model, 0.9 * perfect.bifurcation_load_factor)
    mu8, mu9 = v.lowest_eigenvalue, w.lowest_eigenvalue
    assert w.stable and 0.0 < mu9 < mu8
    assert 0.9 + 0.1 * mu9 / (mu8 - mu9) == pytest.approx(1.0, rel=0.05)


def test_certificate_of_a_failing_and_of_a_carrying_design(small_design, tmp_path: Path) -> None:  # noqa: ANN001
    import json

    from optimize.certify import certify

    model, perfect = small_design
    fem_bif = perfect.bifurcation_load_factor
    bad = certify(model, 1.4 * fem_bif, name="small", out=tmp_path / "bad", max_ratio=1.5)
    # every failure number lies near the bifurcation, 1/1.4 = 0.714 of the load (HMPS 2-3 % lower)
    assert not bad.carries and bad.margin == pytest.approx(1 / 1.4, rel=0.05)
    assert bad.fem_bifurcation_factor == pytest.approx(fem_bif, rel=1e-6)
    assert bad.hmps_snap_factor is not None and bad.hmps_snap_factor == pytest.approx(
        fem_bif, rel=0.05
    )
    data = json.loads((tmp_path / "bad" / "certificate.json").read_text())
    assert (
        data["carries"] is False
        and data["margin"] == pytest.approx(bad.margin)
        and (tmp_path / "bad" / "certificate.png").exists()
    )
    good = certify(
        model, 0.8 * fem_bif, name="small", out=tmp_path / "good", max_ratio=1.5, arc_length=True
    )
    # loaded at 0.8 of its bifurcation the same design carries it with the margin 1/0.8 = 1.25 (HMPS
    # lower)
    assert good.carries and good.margin == pytest.approx(1.25, rel=0.05)
    assert "carries" in good.verdict
    # the arc length flags the perfect model's bifurcation, at the FEM's within 5 %
    assert good.hmps_arc_length == "bifurcation" and good.hmps_arc_length_factor == pytest.approx(
        fem_bif, rel=0.05
    )
    assert "HMPS arc length" in "\n".join(good.lines())


def test_the_fem_mode_imperfection_and_the_hmps_mode_agree(small_design) -> None:  # noqa: ANN001
    model, perfect = small_design
    hm = judge_path(HMPSBackend(), model, 1.4 * perfect.bifurcation_load_factor)
    imp = imperfect_model(model, perfect=perfect)
    fem_mode = imp.model.loads - model.loads  # the FEM buckling mode, as a load
    phi = hm.mode_grid
    # the HMPS tangent's mode at its last stable state and the FEM buckling mode are the same
    # sway: |cos| of the angle between them (over all nodes) near 1 (measured 0.9+)
    c = abs(float((fem_mode * phi).sum())) / (np.linalg.norm(fem_mode) * np.linalg.norm(phi))
    assert c > 0.8, c


#: The quarter beam's finite-deformation stage, as a config file for the CLI.
LARGE = (
    SMALL.replace("load_factor = 1.0", "load_factor = {alpha}")
    .replace("removal_rate = 0.05", "removal_rate = 0.01\nca_rate = 0.01")
    .replace("steps = 0", "steps = {steps}\nstop_on_repeat = false\ncertify = {certify}")
)


@pytest.fixture(scope="module")
def small_failure(small_design) -> float:  # noqa: ANN001
    """The small design's failure load by the HMPS path judgement (960x)."""
    model, perfect = small_design
    return judge_path(HMPSBackend(), model, 1.5 * perfect.bifurcation_load_factor).failure_factor


def test_judged_run_keeps_evolving_and_resumes_identically(
    small_design, small_failure, tmp_path: Path
) -> None:  # noqa: ANN001
    """CA-IESO at 1.39x the small design's failure load (the paper's 18 000 / 12 910): stable
    designs at the target, no period-2 trap, and a SIGKILL mid-run changes nothing."""
    model, _ = small_design
    io.save_design(tmp_path / "small.npz", model)
    cfg = tmp_path / "large.toml"
    cfg.write_text(LARGE.format(alpha=1.394 * small_failure, steps=30, certify="false"))
    full = cli("run", str(cfg), "--from", "small.npz", "-o", "full", cwd=tmp_path)
    out, err = full.communicate(timeout=600)
    assert full.returncode == 0, err
    rows = rf.read_history(tmp_path / "full" / "history.csv")
    # the start design fails where the judgement at another load put it (both narrowed to 2 %,
    # measured 0.01 % apart)
    assert rows[0]["stable"] == "False" and float(rows[0]["failure_load_factor"]) == pytest.approx(
        small_failure, rel=0.02
    )
    target = [r for r in rows if r["phase"] == "target"]
    stable = [r for r in target if r["stable"] == "True"]
    assert len(stable) >= 2  # measured: stable designs at the target from step 20 (margin 1.02)
    # every stable design reached its design load; every failed one says where it failed, below it
    alpha = 1.394 * small_failure
    # written to 6 digits
    assert all(float(r["state_load_factor"]) == pytest.approx(alpha, rel=1e-5) for r in stable)
    # the required margin 1.02
    assert all(
        float(r["failure_load_factor"]) < 1.02 * alpha for r in rows if r["stable"] == "False"
    )
    # the best is the lowest C among the stable designs at the target, never a failed one
    best = io.load_design(tmp_path / "full" / "best.npz")
    assert best.meta["stable"] is True and best.meta["compliance"] == min(
        float(r["compliance_J"]) for r in stable
    )
    # no period-2 trap: the designs at the target keep changing (the paper's rule alternated two)
    hashes = [
        design_hash(io.load_design(p).solid)
        for p in sorted((tmp_path / "full" / "designs").glob("*.npz"))
    ]
    assert len(set(hashes)) >= 4 and len(set(hashes[-6:])) >= 3, hashes
    assert "carry" in (tmp_path / "full" / "report.md").read_text()
    # kill mid-run (in the trial-and-undo part) and resume: identical history and designs
    resumed = kill_and_resume([str(cfg), "--from", "small.npz"], "killed", 17, tmp_path)
    assert resumed.returncode == 0, resumed.stderr.read()
    hist = tmp_path / "killed" / "history.csv"
    b = rf.read_history(hist)
    assert [
        (r["step"], r["stable"], r["failure_load_factor"], r["design_solid"]) for r in rows
    ] == [(r["step"], r["stable"], r["failure_load_factor"], r["design_solid"]) for r in b]
    for ra, rb in zip(rows, b):
        assert float(rb["compliance_J"]) == pytest.approx(float(ra["compliance_J"]), rel=1e-12)
    assert hashes == [
        design_hash(io.load_design(p).solid)
        for p in sorted((tmp_path / "killed" / "designs").glob("*.npz"))
    ]


def test_a_run_with_no_stable_design_says_so(small_design, small_failure, tmp_path: Path) -> None:  # noqa: ANN001
    from optimize.cli import EXIT_NO_STABLE_DESIGN, EXIT_NOT_CERTIFIED, main

    model, _ = small_design
    io.save_design(tmp_path / "small.npz", model, load_factor=1.4 * small_failure)
    cfg = tmp_path / "hopeless.toml"
    cfg.write_text(
        LARGE.format(alpha=4.0 * small_failure, steps=2, certify="true").replace(
            "certify = true", 'certify = true\nsecond_start = "none"'
        )
    )
    # at 4x its failure load three analyses cannot make the design stable: exit 3, no best,
    # and the budget of 2 CA-IESO steps holds although the growing design is above the target
    # (no second start: test_the_second_start_carries_what_the_first_could_not has it)
    assert (
        main(["run", str(cfg), "--from", str(tmp_path / "small.npz"), "-o", str(tmp_path / "run")])
        == EXIT_NO_STABLE_DESIGN
    )
    assert not (tmp_path / "run" / "best.npz").exists()
    assert len(rf.read_history(tmp_path / "run" / "history.csv")) == 3
    assert (
        "No design at the target carries the design load"
        in (tmp_path / "run" / "report.md").read_text()
    )
    # certifying the small design at 1.4x its failure load (the load in its file): exit 4
    assert (
        main(["certify", str(tmp_path / "small.npz"), str(cfg), "-o", str(tmp_path / "cert")])
        == EXIT_NOT_CERTIFIED
    )
    import json

    data = json.loads((tmp_path / "cert" / "certificate.json").read_text())
    assert data["load_factor"] == pytest.approx(1.4 * small_failure) and data[
        "margin"
    ] == pytest.approx(1 / 1.4, rel=0.05)
    # a user mistake: one line, exit 2
    assert main(["certify", str(tmp_path / "run")]) == 2


def test_hidden_snap_on_closed_form_paths() -> None:
    """The mean-value test of a ramp step, on paths whose every value is known."""
    # a smooth softening path d = -ln(1 - a) (rate 1 / (1 - a), convex): the secant lies
    # between the end rates, whatever the step
    d, s = (lambda a: -np.log1p(-a)), (lambda a: 1.0 / (1.0 - a))
    for a1, a2 in ((0.1, 0.5), (0.5, 0.9), (0.9, 0.99), (0.98, 0.99)):
        assert hidden_snap(a1, d(a1), s(a1), a2, d(a2), s(a2), 0.02) == ""
    # a stiffening path d = sqrt(a) (concave): the same
    for a1, a2 in ((0.1, 0.5), (0.5, 1.0)):
        assert hidden_snap(a1, a1**0.5, 0.5 * a1**-0.5, a2, a2**0.5, 0.5 * a2**-0.5, 0.02) == ""
    # a linear path (rate 1) with a jump of 0.3 at a = 0.9 onto a parallel branch: a wide step
    # across it is halved, a 1 % one is a snap (secant 31 x the rate), one beside it is smooth
    jump = lambda a: a + 0.3 * (a > 0.9)  # noqa: E731
    assert hidden_snap(0.5, jump(0.5), 1.0, 1.0, jump(1.0), 1.0, 0.02) == "refine"  # secant 1.6
    assert hidden_snap(0.895, jump(0.895), 1.0, 0.904, jump(0.904), 1.0, 0.02) == "limit"
    assert hidden_snap(0.91, jump(0.91), 1.0, 0.918, jump(0.918), 1.0, 0.02) == ""
    # a continuous hump whose rate peaks at 2 between the ends of a 1 % step: under SNAP, smooth
    assert hidden_snap(1.0, 0.0, 1.0, 1.01, 0.018, 1.0, 0.02) == ""
    # an unknown end rate (the tangent's CG failed): suspect, halved, a failure once narrow
    assert hidden_snap(0.5, 0.5, 1.0, 1.0, 1.0, float("nan"), 0.02) == "refine"
    assert hidden_snap(0.99, 0.99, 1.0, 1.0, 1.0, float("nan"), 0.02) == "limit"


def test_judgement_finds_the_point_load_collapse_where_fem_does() -> None:
    """The full beam's 1.6x design of the previous judgement (history step 55 of the full-scale
    run at 6 863x, docs/optimize.md), which that judgement called stable and whose certificate
    failed: the FEM-TL arc-length has a limit at 6 181.4x, where the hex8 voxels under the
    point load collapse.  HMPS particles pass through that collapse (they invert and stiffen
    again; the path then snaps at 6 725x, 1.0 mm onto a stable branch, which a coarse ramp
    steps over); the judgement must find the failure where FEM does."""
    cfg = load_text(
        '[model]\nproblem = "clamped_beam"\nscale = 1.0\nload_edge = "top"\n', "full.toml"
    )
    model = cfg.build_model()
    model = model.with_solid(
        io.load_design(Path(__file__).parent / "data" / "full_beam_1.6x_step55.npz", model).solid
    )
    alpha = 6862.936972259757  # 1.6 x the small design's HMPS bifurcation (4 289.3x)
    fem_limit = 6181.384137139423  # certificate.json of that run: FEM-TL arc-length limit
    v = judge_path(HMPSBackend(), model, alpha, margin=1.02)
    assert not v.stable and v.kind == "inversion"
    # measured 6 181.5x: the same collapse; 2 % is the judgement's failure tolerance
    assert v.failure_factor == pytest.approx(fem_limit, rel=0.02)
    assert v.bracket[0] <= fem_limit * 1.02 and fem_limit <= v.bracket[1] * 1.02
    # the state returned (the last one before it) is admissible
    assert min_jacobian(model, v.response.u) > 0.0


def test_min_jacobian_of_known_fields() -> None:
    """``det F`` of the voxels' trilinear maps, against fields whose F is known."""
    m = cantilever(nx=3, ny=2, nz=2)
    X = m.node_coordinates()
    assert min_jacobian(m, np.zeros(m.node_shape + (3,))) == pytest.approx(1.0, abs=1e-14)
    # a homogeneous F: u = (F - I) X, det F exactly
    F = np.array([[0.9, 0.2, 0.0], [0.0, 0.7, 0.1], [0.05, 0.0, 1.1]])
    u = X @ (F - np.eye(3)).T
    assert min_jacobian(m, u) == pytest.approx(np.linalg.det(F), rel=1e-12)
    # a uniaxial compression to stretch 0.4 in one voxel column, and then through zero
    for s, sign in ((0.4, 1), (-0.2, -1)):
        u = np.zeros(m.node_shape + (3,))
        u[2, ..., 0] = (
            s - 1.0
        ) * m.l0  # node plane 2 moved: voxel column 1 at stretch s, column 2 at 2 - s
        assert np.sign(min_jacobian(m, u)) == sign and min_jacobian(m, u) == pytest.approx(
            s, rel=1e-12
        )


def test_min_stretch_of_known_fields() -> None:
    """The smallest principal stretch, against homogeneous fields whose stretches are known."""
    m = cantilever(nx=3, ny=2, nz=2)
    X = m.node_coordinates()
    assert min_stretch(m, np.zeros(m.node_shape + (3,))) == pytest.approx(1.0, abs=1e-14)
    # F = R U with U = diag(1.1, 0.75, 0.9) and a rotation R: the stretches are U's, whatever R
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    u = X @ (R @ np.diag([1.1, 0.75, 0.9]) - np.eye(3)).T
    assert min_stretch(m, u) == pytest.approx(0.75, rel=1e-12)
    # a compressed column (stretch 0.4 in voxel column 1), looked at elsewhere or there
    u = np.zeros(m.node_shape + (3,))
    u[2, ..., 0] = -0.6 * m.l0
    far = np.zeros(m.shape, dtype=bool)
    far[0] = True
    assert min_stretch(m, u) == pytest.approx(0.4, rel=1e-12) and min_stretch(
        m, u, far
    ) == pytest.approx(1.0, abs=1e-12)
    assert min_jacobian(m, u, far) == pytest.approx(1.0, abs=1e-12)


def test_the_amg_and_multigrid_preconditioners_give_the_lu_answers_in_3d() -> None:
    """A 3D model's eigenvalue and rate solves run on an AMG or multigrid V-cycle (SuperLU's 3D
    fill does not scale): the preconditioner changes the iterations, never the answer."""
    from voxel.problems import corner_block

    # 18 x 6 x 18 voxels, 7 000+ free DOFs, solid: the multigrid by default
    model = corner_block(scale=0.2)
    hb = HMPSBackend()
    r = hb.solve(model, load_factor=5000.0)
    lu = TangentModes(model, hb, precondition="lu")
    mu_lu, rate_lu, lin_lu = lu.lowest(r.u)[0][0], lu.rate(r.u), lu.linear_response(100.0)
    k0_lu = lu.lowest(r.u, pencil="K0")[0][0]
    cases = (
        (TangentModes(model, hb), "tangent"),
        (TangentModes(model, hb, precondition="gmg"), "gmg"),
        (TangentModes(model, hb, precondition="amg"), "amg"),
    )
    for tm, kind in cases:
        assert tm.precondition == kind and lu.precondition == "lu"
        # LOBPCG stops at a relative residual of EIG_TOL = 1e-3, which fixes a pencil's eigenvalue
        # to ~EIG_TOL^2 relative (Rayleigh quotient); 1e-4 leaves room for the iteration paths
        assert tm.lowest(r.u, pencil="K0")[0][0] == pytest.approx(k0_lu, rel=1e-4), kind
        # the judgement's value, the K_0 quotient of the reference pencil's mode, is fixed to
        # first order in the mode's error only, ~EIG_TOL / gap (measured 2.2e-3 apart): 1e-2
        mu = tm.lowest(r.u)[0][0]
        assert mu > 0 and mu == pytest.approx(mu_lu, rel=1e-2), kind
        # CG to RATE_TOL = 1e-3 on either: the rate is q . K_t^-1 q, whose error is the square
        # of the energy-norm error (measured 1.5e-6 at most on the full block), so 1e-4
        assert tm.rate(r.u) == pytest.approx(rate_lu, rel=1e-4), kind
        # the linear response, CG to LINEAR_TOL = 1e-3 on either: its field to ~1e-3 of its peak
        # (the load point, a quadratic functional again, far better; the field starts Newton)
        assert np.allclose(
            tm.linear_response(100.0), lin_lu, rtol=0.0, atol=3e-3 * float(np.abs(lin_lu).max())
        ), kind
    with pytest.raises(ValueError, match="precondition"):
        TangentModes(model, hb, precondition="ilu")


COLUMN = """
[model]
problem = "box"
shape = [5, 30, 5]
l0 = 1e-3
name = "column"

[[model.support]]
voxels = [[0, 5], [0, 1], [0, 5]]
fixed_solid = true

[[model.load]]
face = "+y"
force = [0.0, -1.0, 0.0]
spread = "even"
"""


def test_the_tangent_multigrid_gives_the_lu_answers_past_a_bifurcation(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The judgement's solves on a 3D design run on the Newton multigrid bound to each state's
    tangent (TANGENT_MULTIGRID).  On a column compressed past its Euler load, where the tangent
    is indefinite, it gives the LU's eigenvalues and rates, and the judgement's failure load is
    the one with K_0's multigrid, and Euler's."""
    model = load_text(
        COLUMN, "<column>"
    ).build_model()  # 5 x 30 x 5 voxels, 3 240 free DOFs: Newton's multigrid
    hb = HMPSBackend()
    # just below the bifurcation (mu ~0.02) and past it (mu ~ -0.44)
    for alpha in (
        30000.0,
        45000.0,
    ):
        r = hb.solve(model, load_factor=alpha)
        tm, lu = TangentModes(model, hb), TangentModes(model, hb, precondition="lu")
        assert tm.precondition == "tangent"
        mu, mu_lu = tm.lowest(r.u)[0][0], lu.lowest(r.u)[0][0]
        assert (mu > 0) == (mu_lu > 0) == (alpha < 30500.0)
        # as above: LOBPCG to EIG_TOL fixes the eigenvalue to ~1e-6 relative; the rate to ~1e-6
        assert mu == pytest.approx(mu_lu, rel=1e-4, abs=1e-6) and tm.rate(r.u) == pytest.approx(
            lu.rate(r.u), rel=1e-4
        )
    v = judge_path(hb, model, 40000.0)
    monkeypatch.setattr(tangent, "TANGENT_MULTIGRID", False)
    v0 = judge_path(HMPSBackend(), model, 40000.0)
    assert not v.stable and v.kind == "bifurcation" and v0.kind == "bifurcation"
    # both narrowed to FAILURE_TOL and put at the eigenvalue's zero, from the same rungs
    assert v.failure_factor == pytest.approx(v0.failure_factor, rel=1e-4)
    # Euler, clamped-free: pi^2 E I / (4 L^2), a = 5 mm, the free length L = 29 mm above the
    # clamped voxel layer: 32 090 N.  Timoshenko's shear (P / (k G A) = 0.02) lowers it ~2 %; the
    # clamp's effective length is uncertain by about half a voxel (+-3.5 % in L^2): 8 %
    a, L = 5e-3, 29e-3
    euler = math.pi**2 * model.material.E * a**4 / 12.0 / (4.0 * L**2)
    assert v.failure_factor == pytest.approx(euler, rel=0.08)


def test_the_eigenvalue_test_finds_a_structural_mode_below_the_e_art_floor_from_a_floor_start() -> (
    None
):
    """The reference pencil (tangent.EIG_PENCIL): on the column near and past its Euler load the
    lowest tangent eigenvalue is a structural mode below the E_art floor (~0.075); started from a
    floor mode (what the previous design lends far from failure), the eigenvalue test reports that
    structural mode and not the floor, with the sign and value of (K_t, K_0)'s lowest."""
    model = load_text(COLUMN, "<column>").build_model()
    hb = HMPSBackend()
    tm = TangentModes(model, hb)
    floor_vals, floor_modes = tm.lowest(np.zeros(model.node_shape + (3,)), k=3, pencil="K0")
    # the floor: E_art particle modes (measured 0.0746)
    assert floor_vals[0] == pytest.approx(0.075, abs=0.01)
    # below Euler's load (mu ~ 0.020) and just past it (mu ~ -0.041)
    for alpha in (
        30000.0,
        32000.0,
    ):
        r = hb.solve(model, load_factor=alpha)
        # (K_t, K_0) from a random start: this column's cluster does not hold it
        truth = tm.lowest(r.u, None, pencil="K0")[0][0]
        trapped = tm.lowest(r.u, floor_modes[:, 0], pencil="K0")[0][0]
        found = tm.lowest(r.u, floor_modes[:, 0])[0][0]
        print(
            f"{alpha:g}x: (K_t, K_0) from random {truth:.5f}, from the floor mode {trapped:.5f}; "
            f"reference pencil from the floor mode {found:.5f}"
        )
        assert truth < 0.5 * floor_vals[0] and (truth > 0) == (alpha < 30500.0)
        # the reference pencil's mode has the K_0 Rayleigh quotient reported: an upper bound of
        # (K_t, K_0)'s lowest (to LOBPCG's EIG_TOL), measured 0.2-0.3 % above it here; 2 % allows
        # the modes of the two pencils to differ as they do past the bifurcation (1.2 % at 45 000x)
        assert (found > 0) == (truth > 0)
        assert truth - 1e-4 <= found <= truth + 0.02 * abs(truth) + 1e-4


def test_the_second_start_carries_what_the_first_could_not(
    small_design, small_failure, tmp_path: Path
) -> None:  # noqa: ANN001
    """At 2x the small design's failure load the rule's arches do not come down to the target
    (benchmarks/RESULTS.md: 0.213 volume after 224 steps); a run whose first start ends with no
    design at the target carrying the load goes on from the load-to-support corridors, and its
    best design there is certified by HMPS and by the independent FEM-TL arc length."""
    from optimize.cli import main

    model, _ = small_design
    alpha = 2.0 * small_failure
    io.save_design(tmp_path / "small.npz", model)
    cfg = tmp_path / "second.toml"
    cfg.write_text(LARGE.format(alpha=alpha, steps=2, certify="true"))
    assert (
        main(["run", str(cfg), "--from", str(tmp_path / "small.npz"), "-o", str(tmp_path / "run")])
        == 0
    )
    rows = rf.read_history(tmp_path / "run" / "history.csv")
    # the first start: three analyses, all failing (2x is past what two growth steps reach);
    # the second: the corridor design at the target (252 of 1 256 design voxels: 0.2006 <= V_r)
    # and its two CA-IESO steps
    assert [r["stable"] for r in rows[:3]] == ["False"] * 3 and len(rows) == 6
    assert (
        rows[3]["phase"] == "target"
        and rows[3]["stable"] == "True"
        and int(rows[3]["design_solid"]) == 252
    )
    report = (tmp_path / "run" / "report.md").read_text()
    assert "second start" in report and "step 3" in report
    import json

    cert = json.loads((tmp_path / "run" / "certificate.json").read_text())
    # margins >= 1 by both methods (measured: the corridor at 0.2 volume carries 2.324x the small
    # design's failure, 1.16x this load, by HMPS; the certificate's own search is the truth here)
    assert cert["margin_hmps"] >= 1.0 and cert["margin_fem"] >= 1.0, cert


def test_each_eigensolve_of_a_judgement_starts_from_its_most_critical_mode(
    small_design, small_failure, monkeypatch: pytest.MonkeyPatch
) -> None:  # noqa: ANN001
    """A narrowing's eigensolves start from the lowest mode met so far, not the last: started
    from an E_art particle mode of a state below the bifurcation, LOBPCG stays in that cluster
    (measured on the half block's small design: 0.0793 where the lowest is -0.0178, and a
    bifurcation judged 4.5 % high; benchmarks/RESULTS.md, "The half-block small design's
    failure: 1 928x or 1 846x?")."""
    model, _ = small_design
    seen: list[tuple[np.ndarray | None, float, np.ndarray]] = []
    orig = TangentModes.lowest

    def lowest(self, u, start=None, k=1):  # noqa: ANN001, ANN202
        vals, vecs = orig(self, u, start, k)
        seen.append(
            (
                None if start is None else np.array(start, copy=True),
                float(vals[0]),
                vecs[:, 0].copy(),
            )
        )
        return vals, vecs

    monkeypatch.setattr(TangentModes, "lowest", lowest)
    v = judge_path(HMPSBackend(), model, 1.5 * small_failure)
    assert not v.stable and len(seen) >= 3  # the top, the narrowing's ends and trials
    for i in range(1, len(seen)):
        critical = min(seen[:i], key=lambda s: s[1])[2]
        assert seen[i][0] is not None and np.array_equal(np.ravel(seen[i][0]), critical)
    # and the failure is where the judgement at another load put it (both narrowed to 2 %)
    assert v.failure_factor == pytest.approx(small_failure, rel=0.02)
