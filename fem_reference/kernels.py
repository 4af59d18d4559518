"""numba kernels of the voxel FEM: CSR construction and the Total-Lagrangian element loop.

Every element is the same cube, so the reference shape-function gradients at the 2 x 2 x 2
Gauss points are constants (:func:`reference_gradients`); the element loop evaluates St
Venant-Kirchhoff (the law of HMPS) at each Gauss point:

    H = sum_a u_a (x) dN_a,  F = I + H,  E = (H + H^T + H^T H)/2,  S = lam tr(E) I + 2 mu E,  P = F
    S,
    f_a = sum_g w P dN_a,
    K_ab,ik = sum_g w [ lam v_ai v_bk + mu ((F F^T)_ik dN_a.dN_b + v_bi v_ak) + delta_ik dN_a.S dN_b
    ]

with ``v_a = F dN_a``: the first three terms are the material tangent ``dE : C : dE`` of SVK
written out, the last the geometric (initial-stress) tangent.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from numerics.corners import shape_gradients

#: Gauss abscissae of the 2-point rule on [0, 1]: 1/2 -+ 1/(2 sqrt 3).
GAUSS_01 = (0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0))


def reference_gradients(l0: float) -> tuple[np.ndarray, float]:
    """Trilinear shape-function gradients of a cube of edge ``l0`` at its 8 Gauss points.

    Returns
    -------
    dN : ndarray, shape (8, 8, 3)
        ``dN[g, a]`` = gradient [1/m] of the shape function of corner ``a`` (VTK order,
        :data:`voxel.CORNERS`) at Gauss point ``g``.
    w : float
        Quadrature weight times Jacobian, ``l0^3 / 8`` [m^3] for every point.
    """
    pts = np.array([(x, y, z) for x in GAUSS_01 for y in GAUSS_01 for z in GAUSS_01])
    return shape_gradients(pts, l0), l0**3 / 8.0


@njit(cache=True)
def csr_from_blocks(blocks, linked, order, flat_off, grid_nodes, point_of, free_index, n_free):  # noqa: ANN001
    """Write the condensed CSR arrays of a block-assembled matrix.

    Parameters
    ----------
    blocks : float64 (27, n_nodes, 3, 3)
        ``blocks[d, i]`` couples node ``i`` with node ``i + offset d``.
    linked : bool (27, n_nodes)
        Structural pattern (a solid voxel holds both nodes).
    order : int64 (27,)
        Offsets in increasing flat-offset order (sorted columns).
    flat_off : int64 (27,)
        Flat node-grid offset of each of the 27 offsets.
    grid_nodes : int64 (Np,)
        Grid node of each mesh point.
    point_of : int64 (n_nodes,)
        Mesh point of each grid node (-1: inactive).
    free_index : int64 (3 Np,)
        Position among the free DOFs (-1: supported).
    n_free : int
        Number of free DOFs.

    Returns
    -------
    indptr, indices, data
        CSR arrays of the (n_free, n_free) matrix, columns sorted.
    """
    Np = grid_nodes.shape[0]
    indptr = np.zeros(n_free + 1, dtype=np.int64)
    for p in range(Np):
        gi = grid_nodes[p]
        for a in range(3):
            row = free_index[3 * p + a]
            if row < 0:
                continue
            cnt = 0
            for q in range(27):
                d = order[q]
                if linked[d, gi]:
                    j = point_of[gi + flat_off[d]]
                    for b in range(3):
                        if free_index[3 * j + b] >= 0:
                            cnt += 1
            indptr[row + 1] = cnt
    for r in range(n_free):
        indptr[r + 1] += indptr[r]
    nnz = indptr[n_free]
    indices = np.empty(nnz, dtype=np.int32)
    data = np.empty(nnz)
    for p in range(Np):
        gi = grid_nodes[p]
        for a in range(3):
            row = free_index[3 * p + a]
            if row < 0:
                continue
            k = indptr[row]
            for q in range(27):
                d = order[q]
                if linked[d, gi]:
                    j = point_of[gi + flat_off[d]]
                    for b in range(3):
                        col = free_index[3 * j + b]
                        if col >= 0:
                            indices[k] = col
                            data[k] = blocks[d, gi, a, b]
                            k += 1
    return indptr, indices, data


@njit(parallel=True, cache=True)
def csr_positions(corner_points, free_index, indptr, indices):  # noqa: ANN001
    """Position in the CSR data of every element-matrix entry, int64 (Ne, 24, 24); -1 for supported
    DOFs."""
    Ne = corner_points.shape[0]
    pos = np.full((Ne, 24, 24), -1, dtype=np.int64)
    for e in prange(Ne):
        for kk in range(24):
            row = free_index[3 * corner_points[e, kk // 3] + kk % 3]
            if row < 0:
                continue
            lo0 = indptr[row]
            hi0 = indptr[row + 1]
            for ll in range(24):
                col = free_index[3 * corner_points[e, ll // 3] + ll % 3]
                if col < 0:
                    continue
                lo = lo0
                hi = hi0
                while lo < hi:  # binary search in the sorted row
                    mid = (lo + hi) // 2
                    if indices[mid] < col:
                        lo = mid + 1
                    else:
                        hi = mid
                pos[e, kk, ll] = lo
    return pos


@njit(parallel=True, cache=True, fastmath={"contract", "reassoc", "nsz", "arcp"})
def tl_elements(ue, dN, w, lam, mu, fe, Ke, We, want_K):  # noqa: ANN001
    """Total-Lagrangian SVK element loop.

    Parameters
    ----------
    ue : float64 (Ne, 8, 3)
        Corner displacements (VTK order) [m].
    dN : float64 (8, 8, 3)
        Reference gradients at the Gauss points [1/m].
    w : float
        Weight x Jacobian per Gauss point [m^3].
    lam, mu : float
        Lamé constants [Pa].
    fe : float64 (Ne, 8, 3)
        Out: internal force [N].
    Ke : float64 (Ne, 24, 24)
        Out when ``want_K``: consistent tangent [N/m].
    We : float64 (Ne,)
        Out: strain energy [J].
    want_K : bool
    """
    Ne = ue.shape[0]
    for e in prange(Ne):
        energy = 0.0
        for a in range(8):
            for i in range(3):
                fe[e, a, i] = 0.0
        if want_K:
            for r in range(24):
                for c in range(24):
                    Ke[e, r, c] = 0.0
        for g in range(8):
            H = np.zeros((3, 3))  # displacement gradient
            for a in range(8):
                for i in range(3):
                    for J in range(3):
                        H[i, J] += ue[e, a, i] * dN[g, a, J]
            F = H + np.eye(3)
            # from H, not F^T F - I: no cancellation at small strain (a 1e-9 strain keeps full
            # precision)
            E = 0.5 * (H + H.T + H.T @ H)
            tr = E[0, 0] + E[1, 1] + E[2, 2]
            S = 2.0 * mu * E
            for i in range(3):
                S[i, i] += lam * tr
            energy += w * (mu * np.sum(E * E) + 0.5 * lam * tr * tr)
            P = F @ S
            for a in range(8):
                for i in range(3):
                    fe[e, a, i] += w * (
                        P[i, 0] * dN[g, a, 0] + P[i, 1] * dN[g, a, 1] + P[i, 2] * dN[g, a, 2]
                    )
            if want_K:
                V = np.empty((8, 3))  # v_a = F dN_a
                SD = np.empty((8, 3))  # S dN_a
                for a in range(8):
                    for i in range(3):
                        V[a, i] = (
                            F[i, 0] * dN[g, a, 0] + F[i, 1] * dN[g, a, 1] + F[i, 2] * dN[g, a, 2]
                        )
                        SD[a, i] = (
                            S[i, 0] * dN[g, a, 0] + S[i, 1] * dN[g, a, 1] + S[i, 2] * dN[g, a, 2]
                        )
                FFt = F @ F.T
                for a in range(8):
                    for b in range(8):
                        dd = (
                            dN[g, a, 0] * dN[g, b, 0]
                            + dN[g, a, 1] * dN[g, b, 1]
                            + dN[g, a, 2] * dN[g, b, 2]
                        )
                        geo = (
                            dN[g, a, 0] * SD[b, 0] + dN[g, a, 1] * SD[b, 1] + dN[g, a, 2] * SD[b, 2]
                        )
                        for i in range(3):
                            for k in range(3):
                                val = lam * V[a, i] * V[b, k] + mu * (
                                    FFt[i, k] * dd + V[b, i] * V[a, k]
                                )
                                if i == k:
                                    val += geo
                                Ke[e, 3 * a + i, 3 * b + k] += w * val
        We[e] = energy


@njit(cache=True)
def scatter_matrix(pos, Ke, data):  # noqa: ANN001
    """``data[pos] += Ke`` over every free entry (serial: the positions collide between
    elements)."""
    data[:] = 0.0
    Ne = pos.shape[0]
    for e in range(Ne):
        for r in range(24):
            for c in range(24):
                p = pos[e, r, c]
                if p >= 0:
                    data[p] += Ke[e, r, c]


@njit(cache=True)
def scatter_vector(corner_points, free_index, fe, out):  # noqa: ANN001
    """Assemble element vectors (Ne, 8, 3) into the free-DOF vector ``out``."""
    out[:] = 0.0
    Ne = corner_points.shape[0]
    for e in range(Ne):
        for a in range(8):
            p = corner_points[e, a]
            for i in range(3):
                r = free_index[3 * p + i]
                if r >= 0:
                    out[r] += fe[e, a, i]
