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


#: numba's fastmath flags of the element kernels (those tl_elements always had): contraction
#: and reassociation, but no assumption about NaN or infinity (a diverging Newton iterate must
#: show as one).
FASTMATH = {"contract", "reassoc", "nsz", "arcp"}


@njit(cache=True, fastmath=FASTMATH)
def svk_element(ue, dN, w, lam, mu, fe, Ke, want_K):  # noqa: ANN001, ANN201
    """One element of the Total-Lagrangian SVK loop: its force, tangent and energy.

    Parameters
    ----------
    ue : float64 (8, 3)
        Corner displacements (VTK order) [m].
    dN : float64 (8, 8, 3)
        Reference gradients at the Gauss points [1/m].
    w : float
        Weight x Jacobian per Gauss point [m^3].
    lam, mu : float
        Lamé constants [Pa].
    fe : float64 (8, 3)
        Out: internal force [N].
    Ke : float64 (24, 24)
        Out when ``want_K``: consistent tangent [N/m].
    want_K : bool

    Returns
    -------
    float
        Strain energy [J].
    """
    energy = 0.0
    for a in range(8):
        for i in range(3):
            fe[a, i] = 0.0
    if want_K:
        for r in range(24):
            for c in range(24):
                Ke[r, c] = 0.0
    for g in range(8):
        H = np.zeros((3, 3))  # displacement gradient
        for a in range(8):
            for i in range(3):
                for J in range(3):
                    H[i, J] += ue[a, i] * dN[g, a, J]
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
                fe[a, i] += w * (
                    P[i, 0] * dN[g, a, 0] + P[i, 1] * dN[g, a, 1] + P[i, 2] * dN[g, a, 2]
                )
        if want_K:
            V = np.empty((8, 3))  # v_a = F dN_a
            SD = np.empty((8, 3))  # S dN_a
            for a in range(8):
                for i in range(3):
                    V[a, i] = F[i, 0] * dN[g, a, 0] + F[i, 1] * dN[g, a, 1] + F[i, 2] * dN[g, a, 2]
                    SD[a, i] = S[i, 0] * dN[g, a, 0] + S[i, 1] * dN[g, a, 1] + S[i, 2] * dN[g, a, 2]
            FFt = F @ F.T
            for a in range(8):
                for b in range(8):
                    dd = (
                        dN[g, a, 0] * dN[g, b, 0]
                        + dN[g, a, 1] * dN[g, b, 1]
                        + dN[g, a, 2] * dN[g, b, 2]
                    )
                    geo = dN[g, a, 0] * SD[b, 0] + dN[g, a, 1] * SD[b, 1] + dN[g, a, 2] * SD[b, 2]
                    for i in range(3):
                        for k in range(3):
                            val = lam * V[a, i] * V[b, k] + mu * (
                                FFt[i, k] * dd + V[b, i] * V[a, k]
                            )
                            if i == k:
                                val += geo
                            Ke[3 * a + i, 3 * b + k] += w * val
    return energy


@njit(parallel=True, cache=True, fastmath=FASTMATH)
def tl_elements(ue, dN, w, lam, mu, fe, Ke, We, want_K):  # noqa: ANN001
    """Total-Lagrangian SVK element loop (:func:`svk_element` on every element).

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
    unused = np.empty((1, 1))  # the tangent's place when it is not wanted
    for e in prange(Ne):
        if want_K:
            We[e] = svk_element(ue[e], dN, w, lam, mu, fe[e], Ke[e], True)
        else:
            We[e] = svk_element(ue[e], dN, w, lam, mu, fe[e], unused, False)


@njit(cache=True)
def tl_pattern(solid, grid_nodes, point_of, free_index, n_free):  # noqa: ANN001, ANN201
    """The condensed CSR pattern of the voxel stiffness, written straight from the grid.

    The same pattern as :func:`fem_reference.assembly.pattern_free` (a free DOF couples with
    every free DOF of each node that shares a solid voxel with its own), without its
    (27, n_nodes, 3, 3) blocks: one 27-bit word of links per node.

    Parameters
    ----------
    solid : bool (nx, ny, nz)
    grid_nodes : int64 (Np,)
        Grid node of each mesh point.
    point_of : int64 (n_nodes,)
        Mesh point of each grid node (-1: inactive).
    free_index : int64 (3 Np,)
        Position among the free DOFs (-1: supported).
    n_free : int

    Returns
    -------
    indptr : int64 (n_free + 1,)
    indices : int32 (nnz,)
        Columns, sorted in each row.
    rank : uint8 (Np, 27)
        Where in each row of a point the columns of its neighbour at offset ``d`` (index into
        :data:`numerics.stiffness.OFFSETS`, ``(dx+1) 9 + (dy+1) 3 + dz+1``) begin (255: not
        linked).  A row holds at most 27 x 3 = 81 columns, so uint8 suffices.
    """
    nx, ny, nz = solid.shape
    sy = nz + 1  # node-grid strides
    sx = (ny + 1) * sy
    links = np.zeros(point_of.shape[0], dtype=np.uint32)
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if not solid[i, j, k]:
                    continue
                for a in range(8):
                    ai, aj, ak = a >> 2 & 1, a >> 1 & 1, a & 1
                    n = (i + ai) * sx + (j + aj) * sy + k + ak
                    for b in range(8):
                        d = (((b >> 2 & 1) - ai + 1) * 3 + (b >> 1 & 1) - aj + 1) * 3
                        d += (b & 1) - ak + 1
                        links[n] |= np.uint32(1) << np.uint32(d)
    Np = grid_nodes.shape[0]
    nfree = np.zeros(Np, dtype=np.int64)  # free components of each point
    for p in range(Np):
        for c in range(3):
            if free_index[3 * p + c] >= 0:
                nfree[p] += 1
    rank = np.full((Np, 27), 255, dtype=np.uint8)
    indptr = np.zeros(n_free + 1, dtype=np.int64)
    for p in range(Np):
        gi = grid_nodes[p]
        cnt = 0
        for d in range(27):  # lexicographic offsets: increasing neighbour, sorted columns
            if links[gi] >> np.uint32(d) & np.uint32(1):
                q = point_of[gi + (d // 9 - 1) * sx + (d // 3 % 3 - 1) * sy + d % 3 - 1]
                rank[p, d] = cnt
                cnt += nfree[q]
        for c in range(3):
            r = free_index[3 * p + c]
            if r >= 0:
                indptr[r + 1] = cnt
    for r in range(n_free):
        indptr[r + 1] += indptr[r]
    indices = np.empty(indptr[n_free], dtype=np.int32)
    for p in range(Np):
        gi = grid_nodes[p]
        for c in range(3):
            r = free_index[3 * p + c]
            if r < 0:
                continue
            k = indptr[r]
            for d in range(27):
                if rank[p, d] == 255:
                    continue
                q = point_of[gi + (d // 9 - 1) * sx + (d // 3 % 3 - 1) * sy + d % 3 - 1]
                for b in range(3):
                    col = free_index[3 * q + b]
                    if col >= 0:
                        indices[k] = col
                        k += 1
    return indptr, indices, rank


@njit(parallel=True, cache=True, fastmath=FASTMATH)
def tl_assemble(  # noqa: ANN201, PLR0913
    u_full,
    corner_points,
    slab_start,
    pair_offset,
    free_index,
    indptr,
    rank,
    dN,
    w,
    lam,
    mu,
    fint,
    data,
    We,
    want_K,
):  # noqa: ANN001
    """Element loop and assembly in one: :func:`svk_element` on every element, its force and
    tangent added straight into the free-DOF vector and the CSR data, no element array kept.

    The elements go by slabs of equal first voxel index ``i``, the even slabs in parallel,
    then the odd ones: two slabs of one parity share no node, hence no entry, so no two
    threads write one entry, and each entry sums its contributions in one order (a slab's
    elements in turn, the even slab's before the odd one's) whatever the number of threads.
    Within a slab the elements go in voxel order, so that neighbours reuse the rows in cache
    (colouring single elements by their three parities, each row left the cache between its 8
    visits: 0.65 s against 0.36 s for the corner block at scale 0.5, 2 threads).

    Parameters
    ----------
    u_full : float64 (Np, 3)
        Displacement of every mesh point (0 at supported components) [m].
    corner_points : int64 (Ne, 8)
        The elements in voxel (C) order.
    slab_start : int64 (nx + 1,)
        Slab ``i`` is elements ``slab_start[i]:slab_start[i + 1]``.
    pair_offset : int64 (8, 8)
        Offset index (as :func:`tl_pattern`'s ``rank``) from corner ``a`` to corner ``b``.
    free_index, indptr, rank
        As :func:`tl_pattern`.
    dN, w, lam, mu
        As :func:`svk_element`.
    fint : float64 (n_free,)
        Out: internal force [N].
    data : float64 (nnz,)
        Out when ``want_K``: the tangent's CSR data [N/m].
    We : float64 (Ne,)
        Out: strain energy of each element [J].
    want_K : bool
    """
    fint[:] = 0.0
    if want_K:
        data[:] = 0.0
    nx = slab_start.shape[0] - 1
    for parity in range(2):
        for s in prange((nx - parity + 1) // 2):
            slab = 2 * s + parity
            ue = np.empty((8, 3))
            fe = np.empty((8, 3))
            Ke = np.empty((24, 24) if want_K else (1, 1))
            for e in range(slab_start[slab], slab_start[slab + 1]):
                for a in range(8):
                    for i in range(3):
                        ue[a, i] = u_full[corner_points[e, a], i]
                We[e] = svk_element(ue, dN, w, lam, mu, fe, Ke, want_K)
                for a in range(8):
                    p = corner_points[e, a]
                    for i in range(3):
                        row = free_index[3 * p + i]
                        if row < 0:
                            continue
                        fint[row] += fe[a, i]
                        if not want_K:
                            continue
                        for b in range(8):
                            q = corner_points[e, b]
                            at = indptr[row] + rank[p, pair_offset[a, b]]
                            for k in range(3):
                                if free_index[3 * q + k] >= 0:
                                    data[at] += Ke[3 * a + i, 3 * b + k]
                                    at += 1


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
