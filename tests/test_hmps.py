"""HMPS particle solver: lattice, exact gradients, invariants, closed forms, convergence rules."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from voxel import DESIGN, FIXED_SOLID, STEEL, VoxelModel
from voxel.problems import cantilever, clamped_beam

from hmps import HMPSBackend, HMPSDivergence, HMPSParams, LatticeError, build_lattice, stencil

from optimize import get_backend

from validation.cantilever import timoshenko_tip, tip

from .conftest import model_from_solid

L0 = 1e-3


def irregular_model(rng: np.random.Generator) -> VoxelModel:
    solid = rng.random((5, 4, 3)) < 0.7
    solid[:, 0, 0] = True  # keep it in one piece along an edge
    return model_from_solid(solid, L0)


# -- lattice ---------------------------------------------------------------------------
def test_stencil_and_full_neighbourhood_constants() -> None:
    # 6 at l0, 12 at sqrt2 l0, 8 at sqrt3 l0, 6 at 2 l0 for r_e = 2.1 (docs/formulation.md §2)
    lengths = np.sqrt((stencil(2.1) ** 2).sum(1))
    assert [int(np.sum(np.isclose(lengths, r))) for r in (1, np.sqrt(2), np.sqrt(3), 2)] == [
        6,
        12,
        8,
        6,
    ]
    lat = build_lattice(model_from_solid(np.ones((5, 5, 5), bool), L0))
    i = int(np.flatnonzero((lat.node == [2, 2, 2]).all(1))[0])  # a node with all 32 neighbours
    assert lat.bonded()[i].sum() == 32
    assert lat.n_i[i] == pytest.approx(14.4186, abs=1e-4)  # sum w
    assert lat.n0 == pytest.approx(14.4186, abs=1e-4)
    assert lat.S / L0**2 == pytest.approx(24.536, abs=1e-3)  # sum w |r0|^2
    assert lat.lam_mps / L0**2 == pytest.approx(1.7017, abs=1e-4)
    np.testing.assert_allclose(lat.M[:, i], 0.0, atol=1e-18)  # symmetric neighbourhood
    A = np.linalg.inv(lat.Ainv[:, i].reshape(3, 3))
    np.testing.assert_allclose(A, lat.S / 3.0 * np.eye(3), rtol=1e-12)  # isotropic: S/3 I


def test_bond_counts_of_one_and_two_voxels() -> None:
    one = np.zeros((2, 2, 1), bool)
    one[0, 0, 0] = True
    # one cube: 12 edges + 12 face diagonals + 4 body diagonals; no 2 l0 bond fits
    assert build_lattice(model_from_solid(one, L0)).n_bonds == 28
    two = np.zeros((2, 2, 1), bool)
    two[0, 0, 0] = two[1, 1, 0] = True
    # two cubes sharing only an edge (along z): 28 + 28 - the shared edge once = 55, plus
    # the four 2 l0 bonds along x and y through the shared edge's nodes, each running along
    # one edge of each cube (the rule: both unit edges touch a solid voxel)
    assert build_lattice(model_from_solid(two, L0)).n_bonds == 59


def test_bonds_do_not_cross_a_one_voxel_gap() -> None:
    solid = np.zeros((8, 5, 2), bool)
    solid[:, 0:2, :] = True  # bar A
    solid[:, 3:5, :] = True  # bar B, one voxel layer above
    kind = np.full(solid.shape, DESIGN, np.int8)
    kind[:2][solid[:2]] = FIXED_SOLID
    fixed = np.zeros((9, 6, 3, 3), bool)
    fixed[:3] = True  # both bars clamped at x = 0
    loads = np.zeros((9, 6, 3, 3))
    loads[8, 0:3, :, 1] = -1.0 / 9  # tip of bar A only
    m = VoxelModel(solid=solid, kind=kind, l0=L0, material=STEEL, fixed=fixed, loads=loads)
    lat = build_lattice(m)
    bonded = lat.bonded()
    a_side = lat.node[:, 1] <= 2
    nb = lat.node[:, None, :] + lat.offsets[None, :, :]
    crosses = bonded & (a_side[:, None] != (nb[:, :, 1] <= 2))
    assert not crosses.any()
    r = HMPSBackend(tol=1e-6).solve(m)
    assert r.converged and np.abs(r.u[:, 3:6]).max() == 0.0  # bar B exactly at rest
    assert np.abs(r.u[:, 0:3]).max() > 0.0


def test_moment_matrices_are_the_sums_of_their_bonds(rng: np.random.Generator) -> None:
    """The numba moments are numpy's einsum bit for bit, and the screen bounds the conditioning."""
    lat = build_lattice(irregular_model(rng))
    bonded = lat.bonded().astype(np.float64)
    A = np.einsum("ik,k,kab->iab", bonded, lat.wk, lat.r0[:, :, None] * lat.r0[:, None, :])
    # the lattice keeps A^-1: the same LAPACK inverse of the same sums must match exactly
    np.testing.assert_array_equal(lat.Ainv, np.linalg.inv(A).reshape(-1, 9).T)
    eig = np.linalg.eigvalsh(A)
    ratio = eig[:, 0] / eig[:, 2]
    bound = np.linalg.det(A) / np.trace(A, axis1=1, axis2=2) ** 3
    assert np.all(bound <= ratio * (1 + 1e-12)) and ratio.min() > 0.05  # a corner particle: ~0.2


def test_small_influence_radius_is_rejected() -> None:
    with pytest.raises(LatticeError, match="r_e must be >= 1.5"):
        build_lattice(cantilever(2, 1, 1), r_e=1.2)
    with pytest.raises(ValueError, match="r_e must be >= 1.5"):
        HMPSParams(r_e=1.4)


def test_uniform_volume_switch() -> None:
    lat = build_lattice(cantilever(3, 1, 1), volume="uniform")
    np.testing.assert_array_equal(lat.volume, L0**3)
    lat = build_lattice(cantilever(3, 1, 1))
    # nodal shares add up to the solid volume
    assert lat.volume.sum() == pytest.approx(5 * L0**3, rel=1e-14)


# -- exact gradient, invariants ------------------------------------------------------------
@pytest.mark.parametrize("E_art_ratio", [0.0, 0.1])
def test_force_is_the_gradient_of_the_energy(rng: np.random.Generator, E_art_ratio: float) -> None:
    m = irregular_model(rng)
    b = HMPSBackend(E_art_ratio=E_art_ratio)
    # strains ~ 1e-3
    u = rng.normal(size=m.node_shape + (3,)) * 2e-3 * L0 * m.active_nodes[..., None]
    f = b.internal_force(m, u)

    def energy(uu: np.ndarray) -> float:
        e = b.energies(m, uu)
        return e["U"] + e["U_art"]

    # central differences with h = 1e-7 l0: truncation ~ (h / (strain l0))^2 ~ 1e-8, round-off
    # ~ 1e-16 U / h ~ 1e-12 of the force scale
    h = 1e-7 * L0
    nodes = np.argwhere(m.active_nodes)
    picks = nodes[rng.choice(len(nodes), size=12, replace=False)]
    fscale = np.abs(f).max()
    for a, bb, c in picks:
        for comp in range(3):
            up, um = u.copy(), u.copy()
            up[a, bb, c, comp] += h
            um[a, bb, c, comp] -= h
            fd = -(energy(up) - energy(um)) / (2 * h)
            assert abs(fd - f[a, bb, c, comp]) <= 1e-6 * fscale, (
                a,
                bb,
                c,
                comp,
                fd,
                f[a, bb, c, comp],
            )


@pytest.mark.parametrize("E_art_ratio", [0.0, 0.1])
def test_exact_tangent_is_the_derivative_of_the_force(
    rng: np.random.Generator, E_art_ratio: float
) -> None:
    from numerics.stiffness import dofs_of

    m = irregular_model(rng)
    b = HMPSBackend(E_art_ratio=E_art_ratio)
    # strains ~ 5e-2: the geometric and the material nonlinearity both matter
    # an admissible state
    u = (
        rng.normal(size=m.node_shape + (3,))
        * 5e-2
        * L0
        * m.active_nodes[..., None]
        * ~m.effective_fixed
    )
    dofs = dofs_of(m)
    entries = dofs.from_grid(np.arange(m.n_nodes * 3).reshape(m.node_shape + (3,)))
    Kt = b.tangent_operator(m, u, entries)
    v, w = rng.normal(size=(2, dofs.n_free)) * L0
    Kv = Kt(v)
    # central differences of the force: the force is a cubic polynomial in u, so the error is
    # h^2/6 times its third derivative, ~ (h |v| / (strain l0))^2 ~ 1e-10 relative at
    # h |v| = 1e-6 l0; round-off ~ 1e-16 |f| / (h |K v|) ~ 1e-9: 1e-6 is the bound
    h = 1e-6
    vg = dofs.to_grid(m, v)
    fd = -(
        dofs.from_grid(b.internal_force(m, u + h * vg))
        - dofs.from_grid(b.internal_force(m, u - h * vg))
    ) / (2 * h)
    assert np.linalg.norm(Kv - fd) <= 1e-6 * np.linalg.norm(fd)
    # the Hessian of an energy is symmetric: exact products are, to round-off
    assert float(w @ Kv) == pytest.approx(float(v @ Kt(w)), rel=1e-12)


def test_tangent_operators_sharing_their_work_arrays_keep_their_own_states(
    rng: np.random.Generator,
) -> None:
    # the operators of one backend share one set of work arrays (hmps.state.TangentWork); each
    # must still be the tangent of its own state, whatever was computed in between: products
    # interleaved with another state's (and with a solve) equal those of an operator made
    # alone on a fresh backend, exactly (the same arithmetic on the same numbers)
    from numerics.stiffness import dofs_of

    m = irregular_model(rng)
    dofs = dofs_of(m)
    entries = dofs.from_grid(np.arange(m.n_nodes * 3).reshape(m.node_shape + (3,)))
    grid = m.active_nodes[..., None] * ~m.effective_fixed
    ua, ub = (rng.normal(size=(2,) + m.node_shape + (3,)) * 5e-2 * L0) * grid
    v = rng.normal(size=dofs.n_free) * L0
    b = HMPSBackend()
    Ka, Kb = b.tangent_operator(m, ua, entries), b.tangent_operator(m, ub, entries)
    first = Ka(v)
    b.solve(m)  # a solve in between (its own state, the same lattice)
    got = [Kb(v), Ka(v), Kb(v)]
    alone_a = HMPSBackend().tangent_operator(m, ua, entries)(v)
    alone_b = HMPSBackend().tangent_operator(m, ub, entries)(v)
    assert np.array_equal(first, alone_a) and np.array_equal(got[1], alone_a)
    assert np.array_equal(got[0], alone_b) and np.array_equal(got[2], alone_b)
    assert not np.array_equal(alone_a, alone_b)


def test_the_lattice_built_in_blocks_equals_the_lattice_built_at_once(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the build's float work runs ROWS particles at a time; blocks of 64 (a short last block)
    # must give the whole build's moment inverses and bonds bit for bit (each particle's inverse
    # is its own LAPACK call), and its weighted sums to BLAS's round-off (a block's rows may take
    # another of its kernels' paths: ~1 ulp)
    import hmps.lattice as L

    m = irregular_model(rng)
    whole = build_lattice(m)
    monkeypatch.setattr(L, "ROWS", 64)
    blocked = build_lattice(m)
    assert whole.n_particles > 64
    for name in ("Ainv", "mask", "volume", "gidx"):
        assert np.array_equal(getattr(whole, name), getattr(blocked, name)), name
    np.testing.assert_allclose(blocked.n_i, whole.n_i, rtol=4e-16)
    np.testing.assert_allclose(blocked.M, whole.M, rtol=0, atol=4e-19)
    assert whole.n_bonds == blocked.n_bonds
    # and the weighted sums are what they say: sum_j w_ij r0_ij, sum_j w_ij
    bonded = whole.bonded().astype(float)
    np.testing.assert_allclose(whole.n_i, bonded @ whole.wk, rtol=1e-15)
    np.testing.assert_allclose(whole.M.T, (bonded * whole.wk) @ whole.r0, rtol=0, atol=1e-18)


def test_internal_forces_conserve_linear_and_angular_momentum(rng: np.random.Generator) -> None:
    m = irregular_model(rng)
    # large, 5 % strains
    u = rng.normal(size=m.node_shape + (3,)) * 0.05 * L0 * m.active_nodes[..., None]
    f = HMPSBackend().internal_force(m, u)[m.active_nodes]
    x = (m.node_coordinates() + u)[m.active_nodes]
    scale = np.abs(f).sum()
    # antisymmetric pair forces: both sums vanish to round-off (1e-12 relative)
    assert np.abs(f.sum(0)).max() <= 1e-12 * scale
    assert np.abs(np.cross(x, f).sum(0)).max() <= 1e-12 * scale * np.abs(x).max()


def _rotation(deg: float, axis: np.ndarray) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    t = np.radians(deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def test_rigid_rotation_is_strain_free(rng: np.random.Generator) -> None:
    m = irregular_model(rng)
    R = _rotation(30.0, np.array([1.0, 2.0, 0.5]))
    X = m.node_coordinates()
    c = np.array([1.0, 0.5, 2.0]) * L0
    u = ((X - c) @ R.T + c - X) * m.active_nodes[..., None]
    b = HMPSBackend()
    F = b.deformation_gradient(m, u)[m.active_nodes]
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", F, F), np.broadcast_to(np.eye(3), F.shape), atol=1e-12
    )
    e = b.energies(m, u)
    # energy scale of a unit strain: E l0^3 = 210 J per voxel; round-off leaves ~1e-28 J
    assert abs(e["U"]) <= 1e-20 and abs(e["U_art"]) <= 1e-20
    f = b.internal_force(m, u)
    assert np.abs(f).max() <= 1e-9 * STEEL.E * L0**2  # vs 210 kN at unit strain


def test_affine_map_gives_exact_F(rng: np.random.Generator) -> None:
    m = irregular_model(rng)
    A = np.eye(3) + rng.normal(size=(3, 3)) * 0.2
    u = ((m.node_coordinates() @ A.T) - m.node_coordinates() + 0.3 * L0) * m.active_nodes[..., None]
    F = HMPSBackend().deformation_gradient(m, u)[m.active_nodes]
    np.testing.assert_allclose(F, np.broadcast_to(A, F.shape), atol=1e-12)
    # and the kernels see the same F: U_art (the residual of the least-squares fit) is zero
    assert HMPSBackend(E_art_ratio=0.1).energies(m, u)["U_art"] <= 1e-20


def test_checkerboard_mode_needs_the_oscillation_suppression() -> None:
    m = model_from_solid(np.ones((6, 6, 6), bool), L0)
    s = (-1.0) ** np.indices(m.node_shape).sum(0)
    u = np.zeros(m.node_shape + (3,))
    u[..., 0] = 1e-6 * L0 * s  # alternate +-x on the lattice
    b = HMPSBackend(E_art_ratio=0.1)
    e = b.energies(m, u)
    interior = np.zeros(m.node_shape, bool)
    interior[2:-2, 2:-2, 2:-2] = True  # full neighbourhoods
    # the least-squares F cannot see it: zero strain energy at every full-neighbourhood particle
    assert np.abs(e["W"][interior]).max() <= 1e-14 * STEEL.E * 1e-12  # vs E strain^2 = 2e-1 J/m^3
    assert e["U_art"] > 0.0
    assert HMPSBackend(E_art_ratio=0.0).energies(m, u)["U_art"] == 0.0


def test_uniform_stretch_matches_svk_closed_form() -> None:
    m = model_from_solid(np.ones((4, 3, 3), bool), L0)
    lam_x = 1.2  # 20 % stretch along x, lateral faces held (a uniaxial-strain state)
    X = m.node_coordinates()
    u = np.zeros_like(X)
    u[..., 0] = (lam_x - 1.0) * X[..., 0]
    b = HMPSBackend(E_art_ratio=0.1)
    Exx = 0.5 * (lam_x**2 - 1.0)
    mat = STEEL
    W = mat.mu * Exx**2 + 0.5 * mat.lam * Exx**2
    e = b.energies(m, u)
    np.testing.assert_allclose(e["W"][m.active_nodes], W, rtol=1e-12)
    assert e["U"] == pytest.approx(W * m.solid_count * L0**3, rel=1e-12)
    # virtual work: -sum f . du/dlam = dU/dlam = Pi_xx V with Pi_xx = lam_x S_xx
    Pxx = lam_x * (2 * mat.mu + mat.lam) * Exx
    f = b.internal_force(m, u)
    assert -(f[..., 0] * X[..., 0]).sum() == pytest.approx(Pxx * m.solid_count * L0**3, rel=1e-10)


# -- solves ----------------------------------------------------------------------------------
def test_linear_cantilever_within_5_percent_of_timoshenko() -> None:
    m = cantilever(20, 4, 4)
    r = HMPSBackend(tol=1e-7).solve(m)
    ratio = tip(m, r.u) / timoshenko_tip(20 * L0, 4 * L0, 4 * L0, 1.0, STEEL.E, STEEL.nu)
    # prototype of this formulation: 1.039 at E_art = 0.1 E; hex8 FEM of the same clamped
    # geometry converges to 0.987.  5 % is the acceptance band.
    assert r.converged and abs(ratio - 1.0) < 0.05, ratio
    assert ratio == pytest.approx(1.039, abs=0.002)


def test_large_deflection_cantilever_within_5_percent_of_elastica() -> None:
    m = cantilever(40, 4, 4)
    L = 40 * L0
    EI = STEEL.E * (4 * L0) ** 4 / 12
    r = HMPSBackend(tol=1e-6).solve(m, load_factor=EI / L**2)  # P L^2 / EI = 1
    w = tip(m, r.u) / L
    # elastica (Mattiasson 1981) w/L = 0.30172; the prototype gave 0.31193 (+3.4 %)
    assert r.converged and abs(w / 0.30172 - 1.0) < 0.05, w


def test_response_fields_and_element_energy() -> None:
    m = clamped_beam(scale=0.25)
    solid = m.solid.copy()
    solid[8:12, 5:9, :] = False
    solid[m.shape[0] - 12 : m.shape[0] - 8, 5:9, :] = False
    m = m.with_solid(solid)
    r = HMPSBackend().solve(m)
    assert r.converged and r.info["criterion"] == "residual" and r.info["residual"] <= 1e-4
    assert r.u.shape == m.node_shape + (3,) and r.element_energy.shape == m.shape
    assert np.all(r.u[~m.active_nodes] == 0.0) and np.all(r.element_energy[~m.solid] == 0.0)
    assert np.all(r.u[m.effective_fixed] == 0.0)
    assert r.element_energy.sum() == pytest.approx(r.strain_energy, rel=1e-12)
    # Clapeyron: at linear equilibrium C = 2 (U + U_art), to the residual's accuracy
    assert r.compliance == pytest.approx(2 * (r.info["U"] + r.info["U_art"]), rel=1e-3)
    assert r.compliance == pytest.approx(float((m.loads * r.u).sum()), rel=1e-12)
    for key in (
        "steps",
        "resets",
        "residual",
        "criterion",
        "U",
        "U_art",
        "wall_s",
        "particles",
        "bonds",
    ):
        assert key in r.info


def test_results_do_not_depend_on_the_thread_count() -> None:
    m = clamped_beam(scale=0.25)
    r1 = HMPSBackend(threads=1).solve(m)
    r2 = HMPSBackend(threads=2).solve(m)
    np.testing.assert_array_equal(r1.u, r2.u)  # fixed chunk partition, fixed summation order
    assert r1.info["steps"] == r2.info["steps"]


@pytest.mark.parametrize("relaxation", ["fire", "newton"])
def test_warm_start_from_the_converged_state(relaxation: str) -> None:
    m = clamped_beam(scale=0.25)
    b = HMPSBackend(tol=1e-6, relaxation=relaxation)
    cold = b.solve(m, load_factor=1000.0)
    warm = b.solve(m, load_factor=1000.0, initial=cold)
    assert warm.converged and warm.compliance == pytest.approx(cold.compliance, rel=1e-5)
    if relaxation == "fire":  # a few steps to re-damp the start
        assert warm.info["steps"] < 0.05 * cold.info["steps"]
    else:  # already at the tolerance: the first residual ends it, no Newton step
        assert warm.info["newton_iterations"] == 0 and warm.info["force_evaluations"] == 1


def test_warm_start_after_removing_voxels_fills_new_particles() -> None:
    m = clamped_beam(scale=0.25)
    b = HMPSBackend(relaxation="fire")  # the step count tells what the filled start saved
    base = b.solve(m)
    solid = m.solid.copy()
    solid[10, 7, :] = False
    solid[m.shape[0] - 11, 7, :] = False
    removed = b.solve(m.with_solid(solid), initial=base)
    grown = b.solve(m, initial=removed)  # nodes of the removed voxels come back
    cold = b.solve(m)
    assert grown.converged and grown.compliance == pytest.approx(cold.compliance, rel=1e-3)
    assert grown.info["steps"] < cold.info["steps"]


def test_paper_convergence_rule() -> None:
    m = clamped_beam(scale=0.25)
    r = HMPSBackend(HMPSParams.paper()).solve(m)
    # checks every 100 steps: it stops on a multiple of 100, on the change + balance test
    assert r.converged and r.info["criterion"] == "paper" and r.info["steps"] % 100 == 0
    assert r.info["relaxation"] == "kinetic"
    # an unreachable balance test: after 2000 steps only the change test applies
    r2 = HMPSBackend(HMPSParams.paper(paper_balance_tol=1e-12)).solve(m)
    assert r2.converged and r2.info["criterion"] == "paper-change" and r2.info["steps"] >= 2000
    assert r2.info["steps"] % 100 == 0


def test_hard_cap_is_never_a_silent_success(caplog: pytest.LogCaptureFixture) -> None:
    m = clamped_beam(scale=0.25)
    with caplog.at_level(logging.WARNING, logger="hmps"):
        r = HMPSBackend(max_steps=50, relaxation="fire").solve(m)
    assert not r.converged and r.info["steps"] == 50 and r.info["criterion"] == "max_steps"
    assert "did not converge in 50 steps" in caplog.text
    # Newton-Krylov counts force passes and Hessian products: 3 leave room for one step of
    # one CG product (a converged solve needs 3 force passes and ~8 products here)
    with caplog.at_level(logging.WARNING, logger="hmps"):
        r = HMPSBackend(max_steps=3).solve(m)
    assert (
        r.info["relaxation"] == "newton" and not r.converged and r.info["criterion"] == "max_steps"
    )
    assert (
        r.info["krylov_iterations"] == 1
        and r.info["fallback"] == ""
        and "stopped at max_steps = 3" in caplog.text
    )
    with caplog.at_level(logging.WARNING, logger="hmps"):
        r = HMPSBackend(HMPSParams.paper(max_steps=300, paper_change_tol=1e-12)).solve(m)
    assert not r.converged and r.info["steps"] == 300


def test_instability_raises_within_100_steps() -> None:
    m = clamped_beam(scale=0.25)
    # kinetic damping at 4x the paper's step: beyond the 2/omega_max ~ 2.8 dt stability limit
    b = HMPSBackend(relaxation="kinetic", courant=2.0)
    with pytest.raises(HMPSDivergence, match=r"diverged at step (\d+).*lower courant") as info:
        b.solve(m)
    step = int(info.value.args[0].split("step ")[1].split(":")[0])
    assert step <= 100


def test_registry_and_config() -> None:
    from voxel.config import load_text

    b = get_backend("hmps", tol=1e-5)
    assert isinstance(b, HMPSBackend) and b.params.tol == 1e-5
    cfg = load_text(
        '[model]\nproblem = "cantilever"\n[solver.hmps]\npreset = "paper"\ncourant = 0.4\n'
    )
    p = HMPSParams.from_config(cfg.solver.hmps)
    assert (
        p.relaxation == "kinetic"
        and p.nu_mps == 0.02
        and p.courant == 0.4
        and p.convergence == "paper"
    )
    assert (
        HMPSParams.from_config(load_text('[model]\nproblem = "cantilever"\n').solver.hmps)
        == HMPSParams()
    )


def test_viscosity_damps_and_keeps_the_equilibrium() -> None:
    m = clamped_beam(scale=0.25)
    plain = HMPSBackend(relaxation="kinetic", tol=1e-6).solve(m)
    visc = HMPSBackend(relaxation="kinetic", nu_mps=0.02, tol=1e-6).solve(m)
    assert visc.converged and visc.compliance == pytest.approx(plain.compliance, rel=1e-5)


@pytest.mark.parametrize("alpha, reference", [(1.0, 3.38358e-6), (18000.0, 979.359)])
def test_full_clamped_beam_matches_the_reference_compliance(alpha: float, reference: float) -> None:
    # docs/formulation.md §7: an independent HMPS prototype (nodal volumes, E_art 0.1 E,
    # residual 1e-8).
    # At the default residual 1e-4 the compliance is within 0.1 % (measured +0.09 / -0.10 %);
    # the target band is 0.5 %.  And the 700-step budget of the issue.
    r = HMPSBackend().solve(clamped_beam(), load_factor=alpha)
    assert r.converged and r.info["steps"] <= 700
    assert r.compliance == pytest.approx(reference, rel=5e-3)
    if alpha > 1:
        assert r.max_displacement == pytest.approx(3.64e-3, rel=0.01)  # prototype: max u 3.64 mm
