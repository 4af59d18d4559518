"""Voxel FEM reference: assembly, patch tests, convergence, Total Lagrangian, arc-length."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import scipy.sparse.linalg
from skfem import Basis, ElementHex1, ElementVector, asm
from skfem.models.elasticity import linear_elasticity

from voxel import DESIGN, STEEL, VoxelModel
from voxel.model import mirror_field
from voxel.problems import cantilever, clamped_beam, corner_block

from fem_reference import (
    FEMError,
    LinearFEMBackend,
    TotalLagrangianBackend,
    buckled_limit_load,
    limit_load,
)
from fem_reference.assembly import (
    assemble_free,
    dofs_of,
    element_stiffness,
    lu_factor,
    negative_pivots,
    nested_dissection,
)
from fem_reference.kernels import reference_gradients, tl_elements
from fem_reference.linear import auto_solver
from fem_reference.mesh import voxel_mesh
from fem_reference.total_lagrangian import TLSystem, weak_form_residual, weak_form_tangent

from optimize import get_backend
from optimize.stability import min_jacobian

from validation.cantilever import timoshenko_tip, tip

from .conftest import model_from_solid

L0 = 1e-3


def irregular_cantilever(rng: np.random.Generator) -> VoxelModel:
    m = cantilever(5, 3, 3).replace(symmetry=())
    solid = m.solid.copy()
    holes = rng.random((4, 3, 3)) < 0.3
    holes[:, 0, :] = False  # keep a bottom layer: every voxel stays face-connected to the clamp
    solid[2:6][holes] = False
    return m.with_solid(solid)


def skfem_dof_permutation(basis: Basis) -> np.ndarray:
    """Our DOF 3 p + c -> scikit-fem's global DOF (both number mesh points p alike)."""
    return basis.nodal_dofs.T.ravel()


# -- mesh and linear assembly ------------------------------------------------------------
def test_mesh_is_the_solid_voxels_by_coordinates(rng: np.random.Generator) -> None:
    m = irregular_cantilever(rng)
    vm = voxel_mesh(m)
    # hard kill, no orphans
    assert vm.n_elements == m.solid_count and vm.n_points == m.n_active_nodes
    vol = Basis(vm.mesh, ElementHex1(), intorder=3).dx.sum()
    assert vol == pytest.approx(m.solid_count * L0**3, rel=1e-12)  # positive Jacobians, right cubes


def test_replicated_assembly_equals_scikit_fem(rng: np.random.Generator) -> None:
    m = irregular_cantilever(rng)
    vm = voxel_mesh(m)
    basis = Basis(vm.mesh, ElementVector(ElementHex1()), intorder=3)
    Kg = asm(linear_elasticity(STEEL.lam, STEEL.mu), basis)
    perm = skfem_dof_permutation(basis)
    d = dofs_of(m)
    ref = Kg[perm][:, perm][d.free][:, d.free]
    K = assemble_free(m, d, element_stiffness(STEEL.E, STEEL.nu, m.l0))
    assert abs(K - ref).max() / abs(ref).max() < 1e-12


def _face_traction_loads(m: VoxelModel, axis: int, traction: float) -> np.ndarray:
    """Consistent nodal forces of a uniform traction on the face x_axis = max (bilinear quads)."""
    loads = np.zeros(m.node_shape + (3,))
    n = m.shape
    idx = [slice(None)] * 3
    idx[axis] = n[axis]
    w = np.ones(tuple(k + 1 for i, k in enumerate(n) if i != axis))
    w[0, :] *= 0.5
    w[-1, :] *= 0.5
    w[:, 0] *= 0.5
    w[:, -1] *= 0.5
    loads[tuple(idx) + (axis,)] = traction * m.l0**2 * w
    return loads


def _symmetric_block(n: int = 3) -> VoxelModel:
    """An n^3 block on symmetry rollers (u_x = 0 at x = 0, u_y = 0 at y = 0, u_z = 0 at z = 0)."""
    m = model_from_solid(np.ones((n, n, n), bool), L0)
    fixed = np.zeros_like(m.fixed)
    fixed[0, :, :, 0] = fixed[:, 0, :, 1] = fixed[:, :, 0, 2] = True
    return m.replace(fixed=fixed, loads=_face_traction_loads(m, 0, 1e8))


def test_linear_patch_test_uniform_stretch() -> None:
    m = _symmetric_block()
    sigma = 1e8  # Pa
    r = LinearFEMBackend().solve(m)
    X = m.node_coordinates()
    exact = np.stack(
        [
            sigma / STEEL.E * X[..., 0],
            -STEEL.nu * sigma / STEEL.E * X[..., 1],
            -STEEL.nu * sigma / STEEL.E * X[..., 2],
        ],
        -1,
    )
    np.testing.assert_allclose(r.u, exact, rtol=0, atol=1e-12 * np.abs(exact).max())
    # uniform stress: every element stores sigma^2 / (2E) l0^3
    np.testing.assert_allclose(r.element_energy, sigma**2 / (2 * STEEL.E) * L0**3, rtol=1e-10)
    assert r.compliance == pytest.approx(2 * r.strain_energy, rel=1e-12)


def test_amg_cg_matches_the_direct_solve() -> None:
    m = cantilever(12, 3, 3)
    d = LinearFEMBackend(linear_solver="direct").solve(m)
    a = LinearFEMBackend(linear_solver="amg", cg_rtol=1e-10).solve(m)
    assert a.info["solver"] == "amg-cg" and a.info["cg_iterations"] < 100
    np.testing.assert_allclose(a.u, d.u, atol=1e-8 * np.abs(d.u).max())


def test_nested_dissection_factors_solve_and_count_like_superlus_own_ordering(
    rng: np.random.Generator,
) -> None:
    # a 3D model with holes, supported at x = 0 (model_from_solid): the geometric order is a
    # permutation of the free DOFs, its factors solve K x = f as SuperLU's MMD ones do (to
    # round-off: 1e-10 leaves the conditioning of a 1 000-DOF stiffness, ~1e5, a wide margin)
    # and keep the inertia of a shifted, indefinite K (Sylvester: the count of eigenvalues below
    # the shift, which the arc length and bifurcation tests read)
    solid = np.ones((8, 6, 6), bool)
    solid[rng.integers(2, 7, 4), rng.integers(1, 5, 4), rng.integers(1, 5, 4)] = (
        False  # interior holes: no mechanism
    )
    fixed = np.zeros((9, 7, 7, 3), bool)
    fixed[0] = True  # clamped at x = 0
    loads = np.zeros((9, 7, 7, 3))
    loads[8, :, :, 1] = -1.0
    m = VoxelModel(
        solid=solid,
        kind=np.full(solid.shape, DESIGN, np.int8),
        l0=L0,
        material=STEEL,
        fixed=fixed,
        loads=loads,
    )
    d = dofs_of(m)
    K = assemble_free(m, d, element_stiffness(m.material.E, m.material.nu, m.l0))
    order = nested_dissection(m, d)
    assert np.array_equal(np.sort(order), np.arange(d.n_free))
    f = rng.standard_normal(d.n_free)
    x0 = lu_factor(K).solve(f)
    x1 = lu_factor(K, order).solve(f)
    assert np.abs(x1 - x0).max() < 1e-10 * np.abs(x0).max()
    eig = np.linalg.eigvalsh(K.toarray())
    shift = 0.5 * (eig[6] + eig[7])  # 7 eigenvalues below it
    Ks = (K - shift * scipy.sparse.identity(d.n_free)).tocsr()
    assert negative_pivots(lu_factor(Ks)) == negative_pivots(lu_factor(Ks, order)) == 7


def test_gmg_cg_agrees_with_superlu_on_small_3d_models(rng: np.random.Generator) -> None:
    # the solid corner block at scale 0.2 (6 825 DOFs: a two-level multigrid) and the same
    # block with 15 % of its design voxels removed at random; CG to 1e-13 leaves an error of
    # at most cond(K) x 1e-13 ~ 1e-9 and in practice (measured 5e-15 solid) far less: 1e-10
    # of the largest displacement is the bar
    solid = corner_block(scale=0.2)
    holed = solid.replace(symmetry=()).with_solid(
        solid.solid & ~((rng.random(solid.shape) < 0.15) & (solid.kind == DESIGN))
    )
    for m in (solid, holed):
        assert auto_solver(m, dofs_of(m).n_free, 300_000) == "gmg"
        d = LinearFEMBackend(linear_solver="direct").solve(m)
        g = LinearFEMBackend(cg_rtol=1e-13).solve(m)
        assert g.info["solver"] == "gmg-cg" and g.info["cg_iterations"] < 60, g.info
        assert np.abs(g.u - d.u).max() < 1e-10 * np.abs(d.u).max()
        assert g.compliance == pytest.approx(d.compliance, rel=1e-10)
    # finite deformation: every Newton step by GMG-CG against every step by the LU, on the
    # block with a 4 x 4 load pad at 10 000x (4-5 Newton iterations, 6 % strains)
    m = corner_block(scale=0.2, load_width=4)
    d = TotalLagrangianBackend(linear_solver="direct", newton_tol=1e-12).solve(m, 10000.0)
    g = TotalLagrangianBackend(newton_tol=1e-12, cg_rtol=1e-13).solve(m, 10000.0)
    assert d.converged and g.converged and g.info["lu_solves"] == 0 and g.info["cg_iterations"] > 0
    # the forcing keeps Newton's rate
    assert g.info["newton_iterations"] <= d.info["newton_iterations"] + 1
    assert np.abs(g.u - d.u).max() < 1e-10 * np.abs(d.u).max()


def test_tl_refuses_inverted_states_under_a_crushing_load_pad() -> None:
    # the tent pad at 10 000x: 250 kN on 4 mm^2 is 0.30 E, beyond what St Venant-Kirchhoff
    # carries in compression (0.19 E uniaxially, at a stretch of 1/sqrt(3)); without the
    # inversion guard the Newton "converged" here onto a state with det F = -1.47.  Now the
    # solve stops short, says why, and keeps an admissible state (checked by the stability
    # judgement's own Jacobian test); HMPS's judgement puts the same crush at 0.806 of the load
    # on the full and the 0.3-scale block, hence the bracket
    m = corner_block(scale=0.2)
    r = TotalLagrangianBackend().solve(m, 10000.0)
    assert not r.converged and "load_width" in r.info["reason"] and "invert" in r.info["reason"]
    assert 0.75 < r.info["reached_load_factor"] / 10000.0 < 0.9
    assert min_jacobian(m, r.u) > 0.0
    # the same load on a 4 x 4 pad (0.074 E) is carried at once, every voxel far from inverting
    p = TotalLagrangianBackend().solve(corner_block(scale=0.2, load_width=4), 10000.0)
    assert (
        p.converged
        and p.info["increments"] == 1
        and p.info["newton_iterations"] <= 6
        and p.info["min_jacobian"] > 0.85
    )


def test_inertia_counts_the_negative_eigenvalues_of_the_arch_past_its_limit() -> None:
    # the shallow arch's path to just past its limit point: at every state the negative
    # pivots of the tangent's LU (SuperLU's order, and the nested-dissection order used in 3D)
    # equal the dense eigenvalue count, which is 0 before the limit and 1 after it
    m = _arch(rise=6)
    res = limit_load(m, max_steps=60, steps_after_limit=2, keep_states=True)
    sys_ = TLSystem.build(m)
    order = nested_dissection(m, sys_.dofs)
    counts = []
    for p in res.path[res.limit_step - 2 :]:
        _, K, _ = sys_.evaluate(p.u)
        n_neg = int((np.linalg.eigvalsh(K.toarray()) < 0).sum())
        assert negative_pivots(lu_factor(K)) == negative_pivots(lu_factor(K, order)) == n_neg
        counts.append(n_neg)
    assert counts[0] == 0 and counts[-1] == 1


def test_linear_cantilever_is_slightly_stiff_and_converges_at_second_order() -> None:
    # the same 20 x 4 x 4 mm beam with its 2 mm clamp block at h = 2, 1, 0.5 mm
    L, b = 20e-3, 4e-3
    tim = timoshenko_tip(L, b, b, 1.0, STEEL.E, STEEL.nu)
    ratios = []
    for k in (1, 2, 4):
        h = 2e-3 / k
        m = cantilever(10 * k, 2 * k, 2 * k, l0=h, clamp_voxels=k)
        ratios.append(tip(m, LinearFEMBackend().solve(m).u) / tim)
    # full-integration hex8 locks mildly in bending: 0.948 of Timoshenko at 1 mm (prototype)
    assert 0.93 <= ratios[1] <= 0.97 and ratios[1] == pytest.approx(0.948, abs=0.002)
    assert ratios[2] == pytest.approx(0.976, abs=0.002)  # prototype at 2 elements per mm
    # Richardson: the error of hex8 falls ~h^2; 2 elements through the depth are still
    # pre-asymptotic and the clamped edge is a stress singularity, which slows pointwise
    # convergence (measured 1.70; the prototype's 0.948 -> 0.976 -> 0.981 shows the same)
    rate = np.log2((ratios[1] - ratios[0]) / (ratios[2] - ratios[1]))
    assert ratios[0] < ratios[1] < ratios[2] and 1.5 < rate < 2.3, (ratios, rate)


def test_full_clamped_beam_linear_reference() -> None:
    r = LinearFEMBackend().solve(clamped_beam())
    # prototype, same model, 2x2x2 Gauss: 3.25039e-6 J (6 significant digits: +-1.5e-6 relative)
    assert r.compliance == pytest.approx(3.25039e-6, rel=1.6e-6)
    assert r.compliance == pytest.approx(2 * r.strain_energy, rel=1e-9)


def test_floating_and_hinged_parts_are_named() -> None:
    m = cantilever(6, 2, 2).replace(symmetry=())  # voxels x = 0..7: clamp 0-1, pad 7
    solid = m.solid.copy()
    solid[4, :, :] = False  # a cut: the tip with its load pad floats
    with pytest.raises(
        FEMError,
        match=r"part the supports do not hold \(6 rigid-body motion\(s\) free\).*voxel \(5, 0, 0\)",
    ):
        LinearFEMBackend().solve(m.with_solid(solid))
    # the tip joined to the root only along an edge: voxels (4, 0, z) and (5, 1, z) share the
    # edge x = 5, y = 1; a hinge, so the tip part is not held either
    hinge = m.solid.copy()
    hinge[4, 1, :] = False
    hinge[5, 0, :] = False
    with pytest.raises(FEMError, match=r"part the supports do not hold.*voxel \(5, 1, 0\).*hinges"):
        LinearFEMBackend().solve(m.with_solid(hinge))
    with pytest.raises(FEMError, match="supports do not hold"):
        TotalLagrangianBackend().solve(m.with_solid(hinge))


# -- Total Lagrangian ------------------------------------------------------------------------
def test_reference_gradients_reproduce_the_scikit_fem_stiffness() -> None:
    # the TL kernel at u = 0 is linear elasticity: its tangent must equal the scikit-fem matrix
    dN, w = reference_gradients(L0)
    fe = np.empty((1, 8, 3))
    Ke = np.empty((1, 24, 24))
    We = np.empty(1)
    tl_elements(np.zeros((1, 8, 3)), dN, w, STEEL.lam, STEEL.mu, fe, Ke, We, True)
    ref = element_stiffness(STEEL.E, STEEL.nu, L0)
    np.testing.assert_allclose(Ke[0], ref, atol=1e-12 * np.abs(ref).max())
    assert np.abs(fe).max() == 0.0 and We[0] == 0.0


def test_kernel_equals_the_scikit_fem_weak_form(rng: np.random.Generator) -> None:
    m = irregular_cantilever(rng)
    sys_ = TLSystem.build(m)
    vm = voxel_mesh(m)
    basis = Basis(vm.mesh, ElementVector(ElementHex1()), intorder=3)
    perm = skfem_dof_permutation(basis)
    u = rng.normal(size=sys_.dofs.n_free) * 0.05 * L0  # 5 % strains: well into the nonlinear range
    full = np.zeros(sys_.dofs.n_dofs)
    full[sys_.dofs.free] = u
    u_sk = np.zeros(basis.N)
    u_sk[perm] = full
    disp = basis.interpolate(u_sk)
    r_ref = asm(weak_form_residual(STEEL.lam, STEEL.mu), basis, disp=disp)[perm][sys_.dofs.free]
    K_ref = asm(weak_form_tangent(STEEL.lam, STEEL.mu), basis, disp=disp)[perm][:, perm][
        sys_.dofs.free
    ][:, sys_.dofs.free]
    fint, K, _ = sys_.evaluate(u)
    assert np.abs(fint - r_ref).max() <= 1e-10 * np.abs(r_ref).max()
    assert abs(K - K_ref).max() <= 1e-10 * abs(K_ref).max()
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()  # SVK: a potential, a symmetric tangent


def test_tl_tangent_is_the_derivative_of_the_force_on_the_3d_block(
    rng: np.random.Generator,
) -> None:
    # the consistent tangent against central differences of the internal force, on the 3D
    # corner block (scale 0.2) at a state of ~5 % strains: the FD error is O(h^2) ~ 1e-9 of
    # K v at h = 1e-5 of the state, far under the 1e-6 asked
    from voxel.problems import corner_block

    sys_ = TLSystem.build(corner_block(scale=0.2))
    l0 = sys_.model.l0
    u = rng.normal(size=sys_.dofs.n_free) * 0.05 * l0
    v = rng.normal(size=sys_.dofs.n_free) * l0
    _, K, _ = sys_.evaluate(u)
    h = 1e-5
    fp, _, _ = sys_.evaluate(u + h * v, want_K=False)
    fm, _, _ = sys_.evaluate(u - h * v, want_K=False)
    Kv = K @ v
    assert np.abs((fp - fm) / (2 * h) - Kv).max() <= 1e-6 * np.abs(Kv).max()


def test_tl_uniaxial_stretch_matches_svk_at_20_percent() -> None:
    lam_x = 1.2
    Exx = 0.5 * (lam_x**2 - 1.0)
    Eyy = -STEEL.nu * Exx  # uniaxial SVK: S_yy = 0 gives E_yy = -lam/(2(lam+mu)) E_xx = -nu E_xx
    Pxx = lam_x * STEEL.E * Exx  # first Piola-Kirchhoff = F_xx S_xx, S_xx = E E_xx
    m = _symmetric_block()
    m = m.replace(loads=_face_traction_loads(m, 0, Pxx))  # dead load = P_xx x reference area
    # the closed form is exact: so is the test
    r = TotalLagrangianBackend(increments=4, newton_tol=1e-13).solve(m)
    X = m.node_coordinates()
    lam_y = np.sqrt(1.0 + 2.0 * Eyy)
    exact = np.stack(
        [(lam_x - 1) * X[..., 0], (lam_y - 1) * X[..., 1], (lam_y - 1) * X[..., 2]], -1
    )
    assert r.converged
    np.testing.assert_allclose(r.u, exact, rtol=0, atol=1e-11 * np.abs(exact).max())
    W = STEEL.mu * (Exx**2 + 2 * Eyy**2) + 0.5 * STEEL.lam * (Exx + 2 * Eyy) ** 2
    assert r.strain_energy == pytest.approx(W * m.solid_count * L0**3, rel=1e-9)


def test_tl_newton_converges_quadratically() -> None:
    m = cantilever(20, 4, 4)
    EI = STEEL.E * (4 * L0) ** 4 / 12
    r = TotalLagrangianBackend(newton_tol=1e-12).solve(m, load_factor=0.2 * EI / (20 * L0) ** 2)
    res = np.array(r.info["residuals"])
    assert r.converged and res[-1] <= 1e-12
    # quadratic: r_k+1 <= C r_k^2 with a modest C once r_k < 0.5 (a linearly converging
    # Newton would give r_k+1 / r_k^2 ~ 1 / r_k, i.e. > 1e4 here), and the exponent
    # log r_k+1 / log r_k of the last informative pair ~2 (the prototype's beam: 2.1).
    # Residuals below 1e-11 are the round-off floor (measured 6e-13) and carry no rate.
    k = np.flatnonzero(res < 0.5)
    pairs = [(res[i], res[i + 1]) for i in k if i + 1 < len(res) and res[i + 1] > 1e-11]
    assert len(pairs) >= 2
    assert all(nxt <= 10.0 * cur**2 for cur, nxt in pairs), res
    cur, nxt = pairs[-1]
    assert 1.8 < np.log(nxt) / np.log(cur) < 2.7, res


def test_tl_at_small_load_is_linear() -> None:
    m = cantilever(10, 2, 2)
    lin = LinearFEMBackend().solve(m, load_factor=1e-3)
    tl = TotalLagrangianBackend().solve(m, load_factor=1e-3)
    # geometric nonlinearity scales with the load: at a 1 mN tip load the difference is ~1e-8
    assert tl.compliance == pytest.approx(lin.compliance, rel=1e-6)


def test_tl_warm_start_and_failure_is_not_silent(caplog: pytest.LogCaptureFixture) -> None:
    m = cantilever(20, 4, 4)
    b = TotalLagrangianBackend()
    big = 0.5 * STEEL.E * (4 * L0) ** 4 / 12 / (20 * L0) ** 2
    r = b.solve(m, load_factor=big)
    again = b.solve(m, load_factor=big, initial=r)
    assert again.converged and again.info["newton_iterations"] <= 1
    assert again.compliance == pytest.approx(r.compliance, rel=1e-10)
    with caplog.at_level(logging.WARNING, logger="fem_reference.total_lagrangian"):
        bad = TotalLagrangianBackend(max_newton_iterations=1, max_cuts=0).solve(
            m, load_factor=5 * big
        )
    assert not bad.converged and "did not converge" in caplog.text and "reason" in bad.info


def test_fem_backends_are_registered() -> None:
    assert isinstance(get_backend("fem-linear"), LinearFEMBackend)
    tl = get_backend("fem-tl", newton_tol=1e-9, increments=2)
    assert isinstance(tl, TotalLagrangianBackend) and tl.newton_tol == 1e-9


@pytest.mark.slow
def test_full_clamped_beam_tl_reference() -> None:
    r = TotalLagrangianBackend().solve(clamped_beam(), load_factor=18000.0)
    # prototype: C = 923.363 J, max |u| = 3.420 mm, one increment of 5 Newton iterations
    assert r.converged and r.info["increments"] == 1 and r.info["newton_iterations"] == 5
    assert r.compliance == pytest.approx(923.363, rel=1e-6)
    assert r.max_displacement == pytest.approx(3.420e-3, abs=5e-7)
    np.testing.assert_allclose(
        r.info["residuals"], [1, 1.67, 0.28, 1.7e-2, 7.4e-5, 1.4e-9], rtol=0.05
    )


@pytest.mark.slow
def test_tl_slender_cantilever_matches_the_elastica_after_refinement() -> None:
    # 40 x 4 x 4 mm at h = 0.5 mm (8 elements through the depth), 2 mm clamp block
    m = cantilever(80, 8, 8, l0=0.5e-3, clamp_voxels=4)
    L = 40e-3
    EI = STEEL.E * (4e-3) ** 4 / 12
    r = TotalLagrangianBackend(increments=2).solve(m, load_factor=EI / L**2)
    w = tip(m, r.u) / L
    assert r.converged and w == pytest.approx(0.30172, rel=0.03), w  # Mattiasson's elastica


# -- arc-length ------------------------------------------------------------------------------
def _column(n_len: int, depth: int, imperfection: float) -> tuple[VoxelModel, float, float]:
    m = cantilever(n_len, depth, depth)
    L = n_len * L0
    P_cr = np.pi**2 * STEEL.E * (depth * L0) ** 4 / 12 / (4 * L**2)  # fixed-free Euler column
    loads = np.zeros_like(m.loads)
    nn = (depth + 1) ** 2
    loads[m.shape[0], :, :, 0] = -P_cr / nn  # axial compression at load factor 1 = P_cr
    loads[m.shape[0], :, :, 1] = -imperfection * P_cr / nn  # a small lateral imperfection
    return m.replace(loads=loads), L, P_cr


def test_euler_column_reaches_its_plateau(tmp_path) -> None:  # noqa: ANN001
    m, L, _ = _column(60, 6, 1e-3)
    res = limit_load(
        m,
        first_load_factor=0.2,
        max_steps=40,
        stop=lambda p: -p.loaded_u[:, 1].mean() / L >= 0.1,
        csv_path=tmp_path / "column.csv",
    )
    lateral = np.array([-p.loaded_u[:, 1].mean() / L for p in res.path])
    lf = res.arrays()["load_factor"]
    assert res.converged and lateral[-1] >= 0.1
    # the plateau: the load at a lateral tip deflection of 10 % of L (elastica: 1.004 P_cr;
    # 6 hex8 through the depth are ~2 % too stiff in bending) within 5 % of pi^2 EI / (4 L^2)
    plateau = np.interp(0.1, lateral, lf)
    assert abs(plateau - 1.0) < 0.05, plateau
    assert np.all(np.diff(lf) > 0)  # an imperfect column: no limit point on the way
    text = (tmp_path / "column.csv").read_text().splitlines()
    assert (
        text[1].startswith("step,load_factor,load_point_displacement_m")
        and len(text) == len(res.path) + 2
    )


def _arch(rise: int) -> VoxelModel:
    """The registered clamped parabolic arch, 40 voxels span, 2 thick, crown load."""
    from voxel.problems import arch

    return arch(span=40, rise=rise, thickness=2)


def _mirror_norm(u: np.ndarray, sign: float) -> float:
    """``||u + sign M u|| / ||u||``, ``M u`` the node displacement field mirrored about the
    arch's mid-span (x) plane: with ``sign = 1`` zero for an antisymmetric field, with
    ``sign = -1`` zero for a symmetric one."""
    return float(np.linalg.norm(u + sign * mirror_field(u, 0, vector=True)) / np.linalg.norm(u))


def test_shallow_arch_snaps_through_a_limit_point() -> None:
    res = limit_load(_arch(rise=6), max_steps=60, steps_after_limit=6)
    lf = res.arrays()["load_factor"]
    k = res.limit_step
    assert res.converged and k is not None
    assert res.limit_load_factor >= lf.max() * (1 - 1e-12) or res.limit_load_factor >= lf[k]
    assert lf[k + 1 :].min() < 0.8 * lf[k]  # the path passes the limit and unloads by > 20 %
    assert not res.bifurcation_before_limit  # a shallow arch: a symmetric limit point
    assert res.lost_positive_definiteness_at in (k, k + 1)  # at the limit, not before


def test_deeper_arch_bifurcates_antisymmetrically_before_its_limit() -> None:
    m = _arch(rise=8)
    res = limit_load(m, max_steps=60, steps_after_limit=2, keep_states=True)
    assert res.bifurcation_before_limit
    # independent check: the critical mode at the first indefinite point is antisymmetric
    p = res.path[res.lost_positive_definiteness_at]
    sys_ = TLSystem.build(m)
    _, K, _ = sys_.evaluate(p.u)
    vals, vecs = scipy.sparse.linalg.eigsh(K.tocsc(), k=1, sigma=0.0, which="LM")
    mode = sys_.dofs.to_grid(m, vecs[:, 0])
    assert vals[0] < 0 and _mirror_norm(mode, 1.0) < 1e-6


def test_bifurcation_load_mode_and_imperfect_branch_of_the_deeper_arch() -> None:
    m = _arch(rise=8)
    perfect = limit_load(m, max_steps=60, stop_at_bifurcation=True)
    # the path stops at the point after the crossing that shows the load still rising
    lo, hi = perfect.path[-3].load_factor, perfect.path[-2].load_factor
    assert perfect.path[-3].negative_eigenvalues == 0 and perfect.path[-2].negative_eigenvalues == 1
    assert perfect.path[-1].load_factor > hi
    # the interpolated crossing lies between the last definite and the first indefinite point
    assert (
        perfect.bifurcation_load_factor is not None and lo <= perfect.bifurcation_load_factor <= hi
    )
    # the mode the Lanczos solve returns is the antisymmetric one (mirror symmetry of the arch)
    mode = TLSystem.build(m).dofs.to_grid(m, perfect.mode)
    assert _mirror_norm(mode, 1.0) < 1e-6
    buckled = buckled_limit_load(m, max_steps=40, steps_after_limit=2, keep_states=True)
    ratio = buckled.limit_load_factor / perfect.bifurcation_load_factor
    # the antisymmetric branch of a shallow clamped arch under a crown load is flat, then falls
    # (measured: 2492 at 2486.5): its first maximum is within 1 % of the bifurcation load,
    # the tolerance covering the linear interpolation of the crossing and the parabola fit
    assert ratio == pytest.approx(1.0, abs=0.01), ratio
    # below the symmetric limit (2576)
    assert (
        buckled.limit_load_factor
        < 0.99 * limit_load(m, max_steps=60, steps_after_limit=2).limit_load_factor
    )
    # on the branch the displacement has an antisymmetric part: the path left the symmetric one
    u = TLSystem.build(m).dofs.to_grid(m, buckled.path[-1].u)
    # (measured: 0.333 on the branch, 4.6e-15 at the last fundamental point; the symmetric
    # part, sign +1, is ~2 on either and could not tell them apart)
    assert _mirror_norm(u, -1.0) > 0.1  # 0 on the symmetric fundamental path
