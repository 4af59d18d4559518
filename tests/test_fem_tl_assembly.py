"""The fem-tl tangent assembled in one kernel (:func:`fem_reference.kernels.tl_assemble`)
against the element matrices of :func:`fem_reference.kernels.tl_elements` summed by scipy."""

from __future__ import annotations

import numba
import numpy as np
import scipy.sparse

from voxel.model import FIXED_SOLID
from voxel.problems import corner_block

from fem_reference.assembly import check_supported, pattern_free
from fem_reference.kernels import tl_elements
from fem_reference.total_lagrangian import TLSystem


def _holed_block(rng: np.random.Generator):  # noqa: ANN202
    """The corner block at scale 0.3 with ~10 % of its voxels removed (fixed-solid ones kept,
    so the supports stay), no symmetry planes (the holes are not symmetric)."""
    m = corner_block(scale=0.3).replace(symmetry=())
    drop = (rng.random(m.shape) < 0.1) & (m.kind != FIXED_SOLID)
    m = m.with_solid(m.solid & ~drop)
    check_supported(m)
    return m


def test_assembled_tangent_equals_the_element_matrices_summed(rng: np.random.Generator) -> None:
    m = _holed_block(rng)
    sys_ = TLSystem.build(m)
    u = rng.normal(size=sys_.dofs.n_free) * 0.02 * m.l0  # 2 % strains: nonlinear, no inversion
    fint, K, We = sys_.evaluate(u)
    # the reference: every element's force and tangent, summed over the free DOFs by scipy
    ue = sys_.element_displacements(u)
    Ne = ue.shape[0]
    fe, Ke, We_ref = np.empty((Ne, 8, 3)), np.empty((Ne, 24, 24)), np.empty(Ne)
    mat = m.material
    tl_elements(ue, sys_.dN, sys_.w, mat.lam, mat.mu, fe, Ke, We_ref, True)
    dof = sys_.dofs.free_index[(3 * sys_.corner_points[:, :, None] + np.arange(3)).reshape(Ne, 24)]
    keep = dof >= 0
    f_ref = np.bincount(dof[keep], fe.reshape(Ne, 24)[keep], minlength=sys_.dofs.n_free)
    both = keep[:, :, None] & keep[:, None, :]
    rows = np.broadcast_to(dof[:, :, None], both.shape)[both]
    cols = np.broadcast_to(dof[:, None, :], both.shape)[both]
    n = sys_.dofs.n_free
    K_ref = scipy.sparse.csr_matrix((Ke[both], (rows, cols)), shape=(n, n))
    # the same pattern as the linear FEM's (structural: entries that sum to 0 are kept)
    P = pattern_free(m, sys_.dofs)
    assert np.array_equal(K.indptr, P.indptr) and np.array_equal(K.indices, P.indices)
    # only the order of the sums differs: a few roundings of the largest entry (2.2e-16 each)
    assert abs(K - K_ref).max() <= 1e-12 * abs(K_ref).max()
    assert np.abs(fint - f_ref).max() <= 1e-12 * np.abs(f_ref).max()
    np.testing.assert_allclose(We, We_ref, rtol=1e-12)
    f_only, none, _ = sys_.evaluate(u, want_K=False)
    assert none is None and np.array_equal(f_only, fint)


def test_assembly_does_not_depend_on_the_thread_count(rng: np.random.Generator) -> None:
    # slabs of one parity share no node: the same sums in the same order with 1 thread or all
    sys_ = TLSystem.build(_holed_block(rng))
    u = rng.normal(size=sys_.dofs.n_free) * 0.02 * sys_.model.l0
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        f1, K1, _ = sys_.evaluate(u)
    finally:
        numba.set_num_threads(before)
    f2, K2, _ = sys_.evaluate(u)
    assert np.array_equal(f1, f2) and np.array_equal(K1.data, K2.data)
