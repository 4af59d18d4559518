"""The geometric multigrid on the voxel grid (:mod:`numerics.multigrid`) and the HMPS Newton-Krylov
solve it preconditions."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg

from voxel.problems import clamped_beam, corner_block

from numerics import multigrid
from numerics.multigrid import VoxelMultigrid, _coarse_fixed, _stencil_matrix, _stored_stencil
from numerics.stiffness import dofs_of, stiffness_free

from hmps import HMPSBackend

from .conftest import model_from_solid

L0 = 1e-3


def _interpolation_1d(n_fine_voxels: int, factor: int) -> scipy.sparse.csr_matrix:
    """Node interpolation coarse -> fine along one axis, built from its definition."""
    nf = n_fine_voxels + 1
    if factor == 1:
        return scipy.sparse.identity(nf, format="csr")
    nc = -(-n_fine_voxels // 2) + 1
    P = scipy.sparse.lil_matrix((nf, nc))
    for i in range(nf):
        if i % 2 == 0:
            P[i, i // 2] = 1.0
        else:
            P[i, i // 2] = P[i, i // 2 + 1] = 0.5
    return P.tocsr()


def test_the_coarse_level_is_the_galerkin_product_of_the_fine_stiffness(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a design with holes, odd and thin axes: the element-local Galerkin product must equal the
    # assembled P^T K_0 P on the coarse level's free DOFs (round-off apart)
    solid = rng.random((9, 7, 3)) < 0.75
    solid[0, :, :] = True
    m = model_from_solid(solid, L0)
    d = dofs_of(m)
    stored = _stored_stencil(VoxelMultigrid(m, d, coarsest=10).levels[1])  # as the cycle applies it
    monkeypatch.setattr(multigrid, "STENCIL_DTYPE", np.float64)
    mg = VoxelMultigrid(m, d, coarsest=10)
    lev = mg.levels[1]
    assert lev.factors == (2, 2, 1)  # the 3-voxel axis is not coarsened
    K = stiffness_free(m, d)
    Pn = scipy.sparse.kron(
        scipy.sparse.kron(_interpolation_1d(9, 2), _interpolation_1d(7, 2)),
        _interpolation_1d(3, 1),
        format="csr",
    )
    P = scipy.sparse.kron(Pn, scipy.sparse.identity(3), format="csr")
    fine_free = (3 * d.grid_nodes[:, None] + np.arange(3)).ravel()[d.free]
    coarse_free = np.flatnonzero(lev.mask.reshape(-1) > 0)
    Pf = P[fine_free][:, coarse_free]
    ref = (Pf.T @ K @ Pf).toarray()
    full = _stored_stencil(lev)
    got = _stencil_matrix(full, lev.nshape)[coarse_free][:, coarse_free].toarray()
    assert np.abs(got - ref).max() < 1e-12 * np.abs(ref).max()
    # the float32 copy the smoother streams: each coefficient rounded once (2^-24 relative)
    assert stored.dtype == np.float32
    assert np.all(np.abs(stored - full) <= 2.0**-24 * np.abs(full) + 1e-14 * np.abs(full).max())


def test_nodes_of_one_type_share_the_stencil_they_would_assemble(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # a solid block with a one-voxel hole: on the first coarse level the nodes away from the
    # hole's coarse voxel share a handful of stencils, each equal to what they assemble
    solid = np.ones((12, 10, 8), bool)
    solid[5, 4, 3] = False
    m = model_from_solid(solid, L0)
    d = dofs_of(m)
    monkeypatch.setattr(multigrid, "STENCIL_DTYPE", np.float64)
    typed = VoxelMultigrid(m, d, coarsest=10).levels[1]
    monkeypatch.setattr(multigrid, "_typed_stencil", lambda S, types: (S, np.arange(len(types))))
    assembled = _stored_stencil(VoxelMultigrid(m, d, coarsest=10).levels[1])
    own = int((typed.types < 0).sum())
    # the hole's coarse voxel's 8 nodes; 27 boundary classes at most
    assert own == 8 and len(typed.table) - own <= 27
    # the same sums of the same solid voxel matrix, in another order: round-off apart
    assert np.abs(_stored_stencil(typed) - assembled).max() < 1e-13 * np.abs(assembled).max()


def test_coarse_supports_hold_every_node_whose_support_holds_a_fine_one(
    rng: np.random.Generator,
) -> None:
    for shape, F in (((9, 7, 3), (2, 2, 1)), ((8, 5, 6), (2, 2, 2))):
        fixed = rng.random(shape + (3,)) < 0.05
        cn = tuple((s - 1 + f - 1) // f + 1 for s, f in zip(shape, F))
        ref = np.zeros(cn + (3,), dtype=bool)
        for p in np.argwhere(fixed.any(axis=-1)):  # coarse I with |p - 2 I| <= 1 per coarsened axis
            near = [sorted({p[a] // F[a], -(-p[a] // F[a])}) for a in range(3)]
            for I in near[0]:
                for J in near[1]:
                    for K in near[2]:
                        ref[I, J, K] |= fixed[tuple(p)]
        np.testing.assert_array_equal(_coarse_fixed(fixed, F, cn), ref)


@pytest.mark.parametrize(
    "model", [clamped_beam(scale=0.5), corner_block(scale=0.3)], ids=["beam", "block"]
)
def test_the_v_cycle_is_a_symmetric_positive_preconditioner_that_cg_needs_few_steps_with(
    model, rng: np.random.Generator
) -> None:  # noqa: ANN001
    d = dofs_of(model)
    K = stiffness_free(model, d)
    mg = VoxelMultigrid(model, d, operator=lambda v: K @ v)
    x, y = rng.standard_normal(d.n_free), rng.standard_normal(d.n_free)
    # symmetric: the same Chebyshev polynomial before and after the coarse correction (round-off)
    assert abs(x @ mg.solve(y) - mg.solve(x) @ y) < 1e-10 * abs(x @ mg.solve(y))
    assert x @ mg.solve(x) > 0.0
    its = []
    M = scipy.sparse.linalg.LinearOperator(K.shape, matvec=mg.solve)
    u, info = scipy.sparse.linalg.cg(
        K, y, M=M, rtol=1e-8, maxiter=200, callback=lambda _: its.append(1)
    )
    ref = scipy.sparse.linalg.spsolve(K.tocsc(), y)
    assert info == 0 and np.linalg.norm(u - ref) < 1e-6 * np.linalg.norm(ref)
    # measured 2026-12-15: 19 (beam, 16 k DOFs) and 23 (block, 24 k DOFs) iterations to 1e-8
    # (18 and 25 on the beam and block twice as fine), against 478 and 349 without a
    # preconditioner; 30 flags a V-cycle that lost its quality
    assert len(its) <= 30


def test_newton_with_the_multigrid_reaches_the_lu_equilibrium_on_any_thread_count() -> None:
    # the preconditioner changes the iteration count, never the equilibrium
    m = clamped_beam(scale=0.25)
    g1 = HMPSBackend(relaxation="newton", precondition="gmg", tol=1e-9, threads=1).solve(
        m, load_factor=900.0
    )
    g2 = HMPSBackend(relaxation="newton", precondition="gmg", tol=1e-9, threads=2).solve(
        m, load_factor=900.0
    )
    lu = HMPSBackend(relaxation="newton", precondition="lu", tol=1e-9).solve(m, load_factor=900.0)
    assert g1.info["precondition"] == "gmg" and lu.info["precondition"] == "lu"
    # per-node sums, a seeded Lanczos estimate, one BLAS thread
    np.testing.assert_array_equal(g1.u, g2.u)
    assert g1.converged and g1.compliance == pytest.approx(lu.compliance, rel=1e-7)  # both at 1e-9


def test_auto_picks_the_preconditioner_the_sequence_measurement_favours(
    rng: np.random.Generator,
) -> None:
    from voxel.problems import cantilever

    from hmps.preconditioning import GMG_MIN_FILL, GMG_MIN_FILL_3D, auto_precondition

    beam = clamped_beam(scale=0.5)
    # solid plate-like: 0.55 s against the LU's 3.05 s (full beam)
    assert auto_precondition(beam) == "gmg"
    from voxel.model import DESIGN

    i = np.arange(beam.shape[0])
    # mirror-symmetric in x, as the model is
    gone = (np.minimum(i, i[::-1]) % 4 != 0)[:, None, None]
    thin = beam.with_solid(beam.solid & ~(gone & (beam.kind == DESIGN)))  # 3 of 4 design slabs gone
    assert thin.solid_count < GMG_MIN_FILL * thin.n_voxels and auto_precondition(thin) == "lu"
    block = corner_block(scale=0.3)
    assert auto_precondition(block) == "gmg"  # 3D solid: 0.40 s against AMG's 6.36 s (half block)
    # a thin 3D design (vertical rods on a 5-voxel grid, the corner columns) takes K_0's AMG:
    # measured in the judgement, full block at 5.7 %: static solves 5.0 s against the
    # multigrid's 23.3 s
    # mirror-symmetric, as the model is
    j = np.minimum(np.arange(block.shape[0]), np.arange(block.shape[0])[::-1]) % 5 == 0
    rods = j[:, None, None] & j[None, None, :]
    sparse3d = block.with_solid(block.solid & (rods | (block.kind != DESIGN)))
    assert (
        sparse3d.solid_count < GMG_MIN_FILL_3D * sparse3d.n_voxels
        and auto_precondition(sparse3d) == "amg"
    )
    # half gone
    assert (
        auto_precondition(
            beam.with_solid(
                beam.solid
                & ~((np.minimum(i, i[::-1]) % 2 == 0)[:, None, None] & (beam.kind == DESIGN))
            )
        )
        == "gmg"
    )
    assert auto_precondition(cantilever()) == "lu"  # <= 3 000 free DOFs: no hierarchy to build


def test_a_reused_lambda_max_is_estimated_again_once_the_designs_drift_from_its_source() -> None:
    # each design is within REUSE_FRACTION of the one before, but lambda_max grows as holes
    # appear: the estimate may only serve designs close to the one it was made on
    from voxel.model import DESIGN

    m = clamped_beam(scale=0.25)
    b = HMPSBackend(relaxation="newton", precondition="gmg")
    nx = m.shape[0]
    left = np.argwhere((m.kind == DESIGN) & m.solid & (np.arange(nx)[:, None, None] < nx // 2))
    centre = np.array([nx / 4.0, m.shape[1] / 2.0, 0.0])
    # a hole growing at quarter span
    left = left[np.argsort(np.linalg.norm((left - centre)[:, :2], axis=1), kind="stable")]
    step = int(0.03 * m.solid_count)  # 3 % per side, 6 % a step
    kinds, solid = [], m.solid.copy()
    for k in range(4):
        if k:
            for i, j, z in left[(k - 1) * step : k * step]:
                solid[i, j, z] = solid[nx - 1 - i, j, z] = False
        r = b.solve(m.with_solid(solid), load_factor=1.0)
        assert r.converged
        kinds.append(r.info["precondition"])
    assert kinds == ["gmg", "gmg (reused lambda_max)", "gmg", "gmg (reused lambda_max)"], kinds


def test_the_amg_hierarchy_does_not_depend_on_the_global_random_state() -> None:
    # pyamg estimates its smoother's spectral radius from np.random.rand; seeded in
    # numerics.stiffness.amg_hierarchy (unseeded, two identical 3D runs differed by 3e-9), and
    # the global generator left as it was found
    from voxel.problems import corner_block

    from numerics.stiffness import amg_hierarchy, dofs_of, rigid_body_modes, stiffness_free

    m = corner_block(scale=0.2)
    dofs = dofs_of(m)
    K, modes = stiffness_free(m, dofs), rigid_body_modes(m, dofs)
    hierarchies = []
    for seed in (1, 2):
        np.random.seed(seed)
        hierarchies.append(amg_hierarchy(K, modes))
        np.random.seed(seed)
        expected = np.random.rand()
        np.random.seed(seed)
        amg_hierarchy(K, modes)
        assert np.random.rand() == expected  # the global state untouched
    a, b = hierarchies
    assert len(a.levels) == len(b.levels) > 1
    for la, lb in zip(a.levels[:-1], b.levels[:-1]):
        assert (la.P != lb.P).nnz == 0


def test_the_stiffness_operator_is_the_assembled_stiffness(rng: np.random.Generator) -> None:
    """``StiffnessOperator`` (K_0 as a product, the judgement's pencil) against the assembly it
    replaces, on a random mirror-symmetric design of the corner block at quarter scale: the same
    products to round-off (sums of 24 x 8 terms in another order: ~1e-15 of the largest)."""
    from numerics.stiffness import StiffnessOperator

    m = corner_block(scale=0.25, load_width=2)
    s = rng.random(m.shape) < 0.6
    s = s & s[::-1] & s[:, :, ::-1] & s[::-1, :, ::-1]
    m = m.with_solid(s | (m.kind != 0))
    d = dofs_of(m)
    K, op = stiffness_free(m, d), StiffnessOperator(m, d)
    for _ in range(3):
        x = rng.standard_normal(d.n_free)
        assert np.abs(op.matvec(x) - K @ x).max() <= 1e-12 * np.abs(K @ x).max()
    # the same entries, summed in another order
    assert op.diagonal() == pytest.approx(K.diagonal(), rel=1e-14)
    assert op.operator(2.0).matvec(x) == pytest.approx(
        (K @ x) / 2.0, rel=1e-12, abs=1e-12 * np.abs(K @ x).max()
    )


def test_one_blas_thread_holds_blas_to_one_thread_and_restores_it() -> None:
    import threadpoolctl

    from numerics.threads import one_blas_thread

    before = [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]
    with one_blas_thread():
        assert all(
            i["num_threads"] == 1
            for i in threadpoolctl.threadpool_info()
            if i["user_api"] == "blas"
        )
    assert [
        i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"
    ] == before
