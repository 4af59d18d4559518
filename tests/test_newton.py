"""HMPS Newton-Krylov (``relaxation = "newton"``) and the shared small-strain stiffness it is
preconditioned by."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from voxel import STEEL
from voxel.problems import arch, cantilever, clamped_beam

from numerics.precondition import Preconditioner
from numerics.stiffness import dofs_of, hex8_diagonal, hex8_stiffness, stiffness_free

from hmps import HMPSBackend
from hmps.newton import MAX_NEGATIVE, newton_krylov

from fem_reference.assembly import assemble_free, element_stiffness

from optimize.stability import judge_path, load_point

from .conftest import model_from_solid

L0 = 1e-3


def test_the_closed_form_voxel_stiffness_is_scikit_fems() -> None:
    # two independent computations of the same 2 x 2 x 2 Gauss integral: round-off apart
    K = hex8_stiffness(STEEL.E, STEEL.nu, L0)
    ref = element_stiffness(STEEL.E, STEEL.nu, L0)
    assert np.abs(K - ref).max() < 1e-12 * np.abs(ref).max()
    # rigid-body motions are its null space: 6 zero eigenvalues, 18 positive
    w = np.linalg.eigvalsh(K)
    assert np.all(np.abs(w[:6]) < 1e-9 * w[-1]) and w[6] > 1e-3 * w[-1]


def test_the_numpy_assembly_is_the_fem_references(rng: np.random.Generator) -> None:
    solid = rng.random((6, 5, 4)) < 0.7
    solid[:, 0, 0] = True
    m = model_from_solid(solid, L0)
    d = dofs_of(m)
    K = stiffness_free(m, d)
    ref = assemble_free(m, d, element_stiffness(STEEL.E, STEEL.nu, L0))
    assert K.shape == ref.shape and K.nnz == ref.nnz
    assert abs(K - ref).max() < 1e-12 * abs(ref).max()
    # the closed-form diagonal the Jacobi scalings use: the assembled one, to round-off
    assert np.abs(hex8_diagonal(m, d) - ref.diagonal()).max() < 1e-14 * ref.diagonal().max()


@pytest.mark.parametrize("kind", ["lu", "amg"])
def test_the_preconditioner_inverts_the_small_strain_stiffness(kind: str) -> None:
    m = cantilever(12, 6, 6)
    pc = Preconditioner(m, kind)
    x = np.random.default_rng(3).standard_normal(pc.n)
    b = pc.K0 @ x
    err = np.linalg.norm(pc.solve(b) - x) / np.linalg.norm(x)
    # LU: exact to round-off (condition ~1e4); one AMG V-cycle: an approximation that
    # contracts the error (measured 0.3-0.6 on this model), not a solve
    assert err < (1e-8 if kind == "lu" else 0.9), err


def test_newton_reaches_fires_equilibrium_on_the_large_deflection_cantilever() -> None:
    m = cantilever(40, 4, 4)
    L = 40 * L0
    EI = STEEL.E * (4 * L0) ** 4 / 12
    a = EI / L**2  # P L^2 / EI = 1: tip rotation ~ 0.5 rad
    newton = HMPSBackend(relaxation="newton", tol=1e-10).solve(m, load_factor=a)
    fire = HMPSBackend(relaxation="fire", tol=1e-9).solve(m, load_factor=a)
    assert newton.converged and fire.converged
    # the same discrete equilibrium: compliance to 1e-6 (both residuals <= 1e-9, the
    # displacement error is that times the condition number, ~1e4 here)
    assert newton.compliance == pytest.approx(fire.compliance, rel=1e-6)
    assert np.abs(newton.u - fire.u).max() < 1e-5 * np.abs(fire.u).max()
    # a cold solve to a 0.5 rad tip rotation in one load step is Newton's hardest case (the
    # energy line search cuts the first steps): measured 20 Newton iterations and 583 force
    # passes against FIRE's 4 065 steps (0.14); 0.2 leaves room for round-off in the CG counts
    assert (
        newton.info["newton_iterations"] <= 25
        and newton.info["force_evaluations"] < 0.2 * fire.info["steps"]
    )
    assert (
        newton.info["negative_curvature"] == 0
        and not newton.info["unstable"]
        and newton.info["fallback"] == ""
    )


def test_newton_on_the_quarter_beam_equals_fire_and_ignores_the_thread_count() -> None:
    m = clamped_beam(scale=0.25)
    r1 = HMPSBackend(relaxation="newton", tol=1e-9, threads=1).solve(m, load_factor=900.0)
    r2 = HMPSBackend(relaxation="newton", tol=1e-9, threads=2).solve(m, load_factor=900.0)
    np.testing.assert_array_equal(r1.u, r2.u)  # fixed summation orders in the kernels, serial LU
    fire = HMPSBackend(relaxation="fire", tol=1e-9).solve(m, load_factor=900.0)
    assert r1.compliance == pytest.approx(fire.compliance, rel=1e-6)  # as on the cantilever


def test_warm_newton_after_a_design_change_reaches_the_cold_equilibrium() -> None:
    m = clamped_beam(scale=0.25)
    b = HMPSBackend(relaxation="newton")
    base = b.solve(m, load_factor=900.0)
    solid = m.solid.copy()
    solid[10:12, 7:9, :] = False
    solid[m.shape[0] - 12 : m.shape[0] - 10, 7:9, :] = False  # the model is mirror-symmetric in x
    changed = m.with_solid(solid)
    warm = b.solve(changed, load_factor=900.0, initial=base)
    cold = b.solve(changed, load_factor=900.0)
    assert warm.converged and cold.converged
    # the new particles' fill and the restricted start give the same equilibrium, to the
    # residual 1e-4 of both (measured 3e-6 apart; 20 force passes warm, 24 cold: at 900x the
    # quarter beam is nearly linear and a cold Newton solve is cheap already)
    assert warm.compliance == pytest.approx(cold.compliance, rel=1e-4)


def test_negative_curvature_beyond_the_arch_limit_is_reported(
    caplog: pytest.LogCaptureFixture,
) -> None:
    m = arch(span=40, rise=6, thickness=2)
    b = HMPSBackend(relaxation="newton")
    pre = b.solve(m, load_factor=1700.0)  # below the HMPS limit (1 824x)
    assert pre.converged and pre.info["negative_curvature"] == 0
    # just above the limit no equilibrium is near: Newton's CG meets negative curvature on the
    # way, the descent goes on to the snapped branch, and the solve says it passed there
    # (the stability judgement's solves, fallback off, read the count themselves: logged, not
    # warned)
    with caplog.at_level(logging.INFO, logger="hmps"):
        past = b.solve(m, load_factor=1900.0, initial=pre, fallback=False)
    assert (
        past.info["negative_curvature"] >= 1 and "met negative curvature on its way" in caplog.text
    )
    assert not [
        r
        for r in caplog.records
        if r.levelno >= logging.WARNING and "negative curvature on its way" in r.getMessage()
    ]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="hmps"):  # a user's own analysis is warned
        b.solve(m, load_factor=1900.0, initial=pre)
    assert "met negative curvature on its way" in caplog.text
    # the state it ends in is FIRE's snapped one: the crown 4.6x further, the same equilibrium
    # to the residual 1e-4 of both (measured 1.3e-4 apart in compliance)
    snapped = HMPSBackend(relaxation="fire").solve(m, load_factor=1900.0, initial=pre)
    assert past.converged and snapped.converged and not past.info["unstable"]
    assert load_point(m, snapped) > 3.0 * load_point(m, pre)
    assert past.compliance == pytest.approx(snapped.compliance, rel=1e-3)


def test_newton_gives_up_where_the_energy_is_nowhere_convex() -> None:
    # Pi = -|x|^2 / 2 - f.x: every direction has negative curvature; the Newton solve must stop
    # after MAX_NEGATIVE such steps, unconverged, and say so (the caller then relaxes with FIRE)
    f_ext = np.array([1.0, -2.0, 0.5])

    def force(x: np.ndarray) -> tuple[np.ndarray, float]:
        return x + f_ext, float(-0.5 * x @ x - f_ext @ x)

    out = newton_krylov(
        force, lambda v: -v, lambda r: r, np.zeros(3), float(np.linalg.norm(f_ext)), 1e-8
    )
    assert (
        out.gave_up
        and not out.converged
        and out.negative_curvature == MAX_NEGATIVE == out.iterations
    )


def test_the_judgement_with_newton_finds_the_same_arch_limit_as_with_fire() -> None:
    m = arch(span=40, rise=6, thickness=2)
    newton = judge_path(HMPSBackend(), m, 2780.0)  # the default: Newton-Krylov ramps
    fire = judge_path(HMPSBackend(), m, 2780.0, newton=False)
    assert newton.kind == fire.kind == "limit"
    # the same limit of the same discrete model, each bracketed to 2 %: the brackets overlap
    # (measured: identical, 1 810-1 837x)
    assert newton.bracket[0] <= fire.bracket[1] and fire.bracket[0] <= newton.bracket[1]
    assert newton.failure_factor == pytest.approx(fire.failure_factor, rel=0.02)


def test_the_load_path_reproduces_cold_solves() -> None:
    m = clamped_beam(scale=0.25)
    loads = [300.0, 600.0, 900.0, 1200.0]
    b = HMPSBackend(relaxation="newton", tol=1e-8)
    path = b.solve_path(m, loads)
    assert [r.load_factor for r in path] == loads and all(r.converged for r in path)
    cold_iterations = []
    for r, a in zip(path, loads):
        cold = HMPSBackend(relaxation="newton", tol=1e-8).solve(m, load_factor=a)
        cold_iterations.append(cold.info["newton_iterations"])
        # the same equilibrium from another start: both at the residual 1e-8 (C to ~1e-8)
        assert r.compliance == pytest.approx(cold.compliance, rel=1e-7)
    # the predictor pays: each increment after the first needs fewer Newton iterations than a
    # cold solve at its load
    assert all(r.info["newton_iterations"] < n for r, n in zip(path[1:], cold_iterations[1:])), (
        [r.info["newton_iterations"] for r in path],
        cold_iterations,
    )
    with pytest.raises(ValueError, match="load path"):
        b.solve_path(m, [])


@pytest.mark.parametrize("precondition", ["lu", "gmg"])
def test_a_reused_preconditioner_changes_the_iterations_not_the_equilibrium(
    precondition: str,
) -> None:
    # lu: the design before's K_0 factors; gmg: its lambda_max estimate
    m = clamped_beam(scale=0.25)
    b = HMPSBackend(relaxation="newton", tol=1e-8, precondition=precondition)
    base = b.solve(m, load_factor=900.0)
    solid = m.solid.copy()
    solid[10:12, 7:9, :] = False
    solid[m.shape[0] - 12 : m.shape[0] - 10, 7:9, :] = False
    changed = m.with_solid(solid)
    warm = b.solve(changed, load_factor=900.0, initial=base)  # 16 of 1 300 voxels changed: reused
    assert "reused" in warm.info["precondition"]
    fresh = HMPSBackend(relaxation="newton", tol=1e-8, precondition=precondition).solve(
        changed, load_factor=900.0
    )
    assert "reused" not in fresh.info["precondition"]
    assert warm.converged and warm.compliance == pytest.approx(fresh.compliance, rel=1e-7)


def test_arc_length_finds_the_closed_form_limit_of_a_softening_spring() -> None:
    from hmps.arclength import follow_path

    # one DOF, internal force -(x - x^3 / 3) [N]: equilibrium x - x^3/3 = lam, a limit point at
    # x = 1, lam = 2/3; the tangent 1 - x^2 turns negative past it
    state = {"x": 0.0}

    def residual(x: np.ndarray, lam: float) -> np.ndarray:
        state["x"] = float(x[0])
        return np.array([-(x[0] - x[0] ** 3 / 3.0) + lam])

    def hessian(v: np.ndarray) -> np.ndarray:
        return (1.0 - state["x"] ** 2) * v

    x0 = 0.2 - 0.2**3 / 3.0  # lam at x = 0.2
    r = follow_path(
        residual,
        hessian,
        lambda z: z,
        np.array([1.0]),
        np.array([0.2]),
        x0,
        0.05,
        10.0,
        lowest=lambda: (1.0 - state["x"] ** 2, np.array([1.0])),
    )
    # the peak is read off the path to PEAK_TOL = 1e-3 (the parabola through the last three
    # points makes it far closer: measured 2e-7)
    assert r.kind == "limit" and r.load_factor == pytest.approx(2.0 / 3.0, rel=1e-3)
    assert r.bracket[0] <= r.load_factor <= r.bracket[1] * (1 + 1e-12)
    # a fold is no bifurcation: its mode is the load's
    assert all(p.overlap == pytest.approx(1.0) for p in r.points if p.overlap is not None)


def test_limit_point_refuses_a_bad_range() -> None:
    b = HMPSBackend()
    m = arch(span=40, rise=6, thickness=2)
    for start, top in ((0.0, 10.0), (5.0, 5.0), (1.0, float("inf"))):
        with pytest.raises(ValueError, match="0 < start < max_factor"):
            b.limit_point(m, start, top)
