"""The matrix-free hex8 stiffness of fem-linear's GMG-CG path against the assembled matrix."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from voxel import DESIGN, VoxelModel
from voxel.problems import corner_block
from voxel.topology import parts

from fem_reference import LinearFEMBackend, linear
from fem_reference.assembly import assemble_free, check_supported, dofs_of, element_stiffness
from fem_reference.linear import element_energies
from fem_reference.operator import HexStiffness
from fem_reference.solvers import MultigridSolver


def holed_block(seed: int = 5, fraction: float = 0.15) -> VoxelModel:
    """The corner block at scale 0.3 (24 150 DOFs solid) with ``fraction`` of its design voxels
    removed at random and the parts this leaves unsupported dropped; supports and the load pad
    are not design voxels and stay."""
    m = corner_block(scale=0.3)
    rng = np.random.default_rng(seed)
    holed = m.replace(symmetry=()).with_solid(
        m.solid & ~((rng.random(m.shape) < fraction) & (m.kind == DESIGN))
    )
    found = parts(holed)
    held = np.flatnonzero(found.free_modes == 0)
    holed = holed.with_solid(holed.solid & np.isin(found.labels, held[held > 0]))
    check_supported(holed)  # every part held: K is SPD
    return holed


def test_matrix_free_product_is_the_assembled_stiffness(monkeypatch: pytest.MonkeyPatch) -> None:
    m = holed_block()
    Ke = element_stiffness(m.material.E, m.material.nu, m.l0)
    dofs = dofs_of(m)
    K = assemble_free(m, dofs, Ke)
    op = HexStiffness(m, dofs, Ke)
    assert op.shape == K.shape
    X = np.random.default_rng(1).standard_normal((3, dofs.n_free))
    for x in X:
        # the same sums of the same element blocks in the same order as the CSR product: equal
        # bit for bit (1e-12 relative is the brief's bar; any order would meet it, ~1e-15)
        y = K @ x
        assert np.array_equal(op @ x, y)
        assert np.abs(op @ x - y).max() <= 1e-12 * np.abs(y).max()
    # each row is summed by one thread in a fixed order: any thread count, the same bits
    threads = numba.get_num_threads()
    y2 = op @ X[0]
    numba.set_num_threads(1)
    try:
        y1 = op @ X[0]
    finally:
        numba.set_num_threads(threads)
    assert np.array_equal(y1, y2)
    # element energies in blocks: those of the one-piece formula bit for bit, summing to
    # 1/2 x K x (round-off of a sum of ~6 000 positive terms: 1e-12 relative)
    u = dofs.to_grid(m, X[0])
    vox = np.flatnonzero(m.solid.ravel())
    ue = u.reshape(-1, 3)[m.voxel_nodes()[vox]].reshape(len(vox), 24)
    ref = np.zeros(m.n_voxels)
    ref[vox] = 0.5 * np.einsum("ei,ei->e", ue @ Ke, ue)
    monkeypatch.setattr(linear, "ENERGY_BLOCK", 1024)  # 5 blocks, the last 1 863 voxels
    e = element_energies(m, u, Ke)
    assert np.array_equal(e.ravel(), ref)
    assert e.sum() == pytest.approx(0.5 * X[0] @ (K @ X[0]), rel=1e-12)


def test_matrix_free_gmg_solve_equals_the_assembled_one(monkeypatch: pytest.MonkeyPatch) -> None:
    m = holed_block()
    r = LinearFEMBackend(linear_solver="gmg", cg_rtol=1e-8).solve(m)
    assert r.info["solver"] == "gmg-cg" and r.info["matrix_free"] and r.info["nnz"] == 0
    # the assembled path: the same multigrid and CG with K @ v
    Ke = element_stiffness(m.material.E, m.material.nu, m.l0)
    dofs = dofs_of(m)
    K = assemble_free(m, dofs, Ke)
    f = dofs.from_grid(m.external_force(1.0))
    x, info = MultigridSolver(m, dofs).solve(K, f, 1e-8)
    assert info["cg_status"] == "converged"
    # the same operator to round-off (1e-15), so the same CG iterates to round-off amplified
    # by the iterations: far below 1e-7, the bar on the compliance (whose error from a CG
    # stopped at a relative residual of 1e-8 is second order in the energy-norm error)
    assert r.compliance == pytest.approx(float(f @ x), rel=1e-7)
    assert np.abs(r.u - dofs.to_grid(m, x)).max() <= 1e-7 * np.abs(r.u).max()
    assert r.strain_energy == pytest.approx(0.5 * r.compliance, rel=1e-7)
    # the AMG-CG fallback when GMG-CG fails: assembled then, the same solution to the CGs'
    # tolerance (two different Krylov iterations, each to 1e-8: the compliance to ~1e-12)
    real = MultigridSolver.solve_operator

    def failed(self, matvec, b, rtol, max_iter=300):  # noqa: ANN001, ANN202
        x, info = real(self, matvec, b, rtol, max_iter=1)
        return x, info | {"cg_status": "max_iter"}

    monkeypatch.setattr(MultigridSolver, "solve_operator", failed)
    a = LinearFEMBackend(linear_solver="gmg", cg_rtol=1e-8).solve(m)
    assert a.info["solver"] == "amg-cg" and not a.info["matrix_free"] and a.info["nnz"] == K.nnz
    assert a.compliance == pytest.approx(r.compliance, rel=1e-7)
