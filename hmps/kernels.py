"""numba kernels of HMPS (docs/formulation.md §2), on the padded node grid of :mod:`hmps.lattice`.

Physics
-------
State is the displacement ``u = x - X`` (not the position), so the displacement gradient
``H_i = (sum_j w_ij (u_j - u_i) (x) r0_ij) A_i^{-1}`` keeps full precision at small strains
and ``F_i = I + H_i`` is the least-squares deformation gradient (eq. 6-11, exact for affine
motion).  St Venant-Kirchhoff *[paper]*: ``E = (H + H^T + H^T H)/2``,
``S = 2 mu E + lam tr(E) I``, ``Pi = F S``, ``W = mu E:E + lam/2 (tr E)^2``.  These, and
Kondo's ``U_art`` below, are defined once, in :mod:`hmps.energy`, which the passes call:
:func:`stress_pass` evaluates the energy, and the force (:func:`stress_pass` then
:func:`force_pass`) and the Hessian product (:func:`tangent_pass` then :func:`force_pass`)
are its derivatives written by hand, tested against central differences of it
(``tests/test_hmps_energy.py``).

The elastic force (eq. 20, the exact gradient of ``U = sum V_i W_i``) and Kondo's
oscillation suppression (``U_art = sum_i V_i c/2 sum_j w_ij |r_ij - F_i r0_ij|^2``,
``c = d E_art / S``; its force needs no derivative of ``F`` because ``F_i`` minimises that
sum) combine into one gather: with ``Q_i = V_i Pi_i A_i^{-1} - c V_i H_i``,

    f_i = sum_j w_ij [ (Q_i + Q_j) r0_ij + c (V_i + V_j) (u_j - u_i) ],

antisymmetric per bond (linear and angular momentum are conserved) and exactly zero at
rest.  The kernels evaluate it regrouped as ``Q_i M_i + sum_j w_ij Q_j r0_ij + c (V_i D_i +
E_i)`` with the constant ``M_i = sum_j w_ij r0_ij`` and ``D_i = sum_j w_ij (u_j - u_i)``,
``E_i = sum_j w_ij V_j (u_j - u_i)`` from pass 1, which already streams ``u_j - u_i``: pass 2
then reads only ``Q_j`` (measured: half the load streams, 2x faster).

Layout (why it is fast)
-----------------------
Particles are ordered by padded-grid index, whose fastest axis is the model's longest one,
and cut into *chunks* of at most :data:`CHUNK` consecutive grid nodes.  The hot loops run
over groups of :data:`GROUP` stencil offsets outside and the particles of a chunk inside;
the group's bonds are unrolled (an ``inline="always"`` helper per bond), so the
accumulators stay in registers for 8 bonds and, for a fixed offset, the neighbours
``u[g + off_k]`` of consecutive particles form one contiguous stream: the particle loop
vectorises without gathers.  Measured on the full clamped beam, one thread: the pass-1
accumulation took 2.9 ms with one offset per loop, 1.7 ms with 4 and 1.5 ms with 8 (a
loop over the group instead of unrolled calls was vectorised *across offsets*, with
gathers, and ran at 3.8 ms).  Arrays are structure-of-arrays (``u`` is (3, G), ``Q``
(9, G)); indices are unsigned (numba adds no negative-index wrap-around; negative offsets
wrap in two's complement) and written ``(g0 + off) + t`` so LLVM sees consecutive
addresses; each chunk's accumulators are allocated inside the loop body so LLVM knows they
alias nothing (a shared scratch array was 1.5x slower and did not scale to 2 threads).
Reductions are per-chunk partial sums added in a fixed order: results are bit-identical
for any number of threads.

Arguments
---------
The passes take the lattice's arrays as one :class:`LatticeRecord` and a solve's work arrays
as one :class:`StateRecord` (named tuples: numba passes them as their arrays), plus their
scalars, and unpack them before the parallel loop.  Measured against the positional
arguments they replace (``benchmarks/hmps_step_against.py``): see :class:`LatticeRecord`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numba import njit, prange

from .energy import (
    art_bond,
    art_energy,
    displacement_gradient,
    first_piola,
    first_piola_rate,
    fit_residual,
    green_strain,
    green_strain_rate,
    svk_energy,
    svk_stress,
)

#: fast-math flags without 'nnan'/'ninf': a NaN must survive to be detected.
FASTMATH = {"contract", "reassoc", "nsz", "arcp"}
#: Most particles per chunk (consecutive grid nodes); accumulators are (9, CHUNK) float64
#: = 4.6 kB, well inside L1.
CHUNK = 64

#: Stencil offsets per unrolled group; the lattice pads its stencil to a multiple of it with
#: zero-weight dummies (8 divides 64, so a group's bits sit in one mask word; 32 = 4 groups
#: for r_e = 2.1).
GROUP = 8

#: Columns of the per-chunk reductions written by :func:`force_pass`.
N_RED = 5


class LatticeRecord(NamedTuple):
    """What the passes read of a :class:`hmps.lattice.Lattice` (its attributes of these names).

    A numba argument like any other: numba passes a tuple of arrays as its arrays, and the
    passes unpack it before their parallel loop, whose machine code is then that of the
    positional arrays it replaced (compared: the loops of :func:`force_pass`
    identical but for stack offsets, those of :func:`stress_pass` and :func:`tangent_pass` but
    for register names and the order of a few instructions).  Its price is in the dispatch,
    2-4 us a call for both records (13 -> 16 us for pass 1 on a 6 x 2 x 2 cantilever), 0.1 %
    of a full-beam step; ``benchmarks/hmps_step_against.py`` times the step and the tangent
    product against the positional code (on the shared 2-core VM: 0.93-0.98 of its median
    throughput, the same code against itself 0.95-1.02: noise).
    """

    chunk_i: np.ndarray  #: uint64 (C,) first particle of each chunk
    chunk_len: np.ndarray  #: int64 (C,) its number of particles (<= CHUNK)
    chunk_g: np.ndarray  #: uint64 (C,) its first padded-grid index
    mask: np.ndarray  #: uint64 (N, nw) bond bits over the stencil
    off: np.ndarray  #: uint64 (K,) flat stencil offsets (two's complement for negative ones)
    r0: np.ndarray  #: float64 (K, 3) reference bond vectors [m]
    wk: np.ndarray  #: float64 (K,) weight of each offset
    Ainv: np.ndarray  #: float64 (9, N) ``A_i^{-1}`` row-major [1/m^2]
    volume: np.ndarray  #: float64 (N,) ``V_i`` [m^3]
    M: np.ndarray  #: float64 (3, N) ``sum_j w_ij r0_ij`` [m]


class StateRecord(NamedTuple):
    """The work arrays of one solve the passes read and write (``hmps.solver._Arrays``'s names).

    For a Hessian product the same record holds the *linearised* state: ``u`` the direction,
    ``H`` the state's gradient, ``Q`` and ``DE`` their rates (:func:`tangent_pass`).
    """

    u: np.ndarray  #: float64 (3, G) displacements on the padded grid [m]
    v: np.ndarray  #: float64 (3, G) velocities on the padded grid [m/s]
    Q: np.ndarray  #: float64 (9, G) ``V Pi A^{-1} - c V H`` at the particles [N/m]
    H: np.ndarray  #: float64 (9, N) displacement gradient row-major, of the last pass 1
    vol_g: np.ndarray  #: float64 (G,) ``V`` on the padded grid (0 off the particles) [m^3]
    W: np.ndarray  #: float64 (N,) SVK energy density [J/m^3]
    DE: np.ndarray  #: float64 (3, N) ``c (V_i D_i + E_i)``, the artificial force not in Q [N]
    Uart: np.ndarray  #: float64 (N,) ``U_art`` per particle [J]
    f: np.ndarray  #: float64 (3, N) force on free components [N]
    red: np.ndarray  #: float64 (C, N_RED) per-chunk reductions (:func:`force_pass`)
    fext: np.ndarray  #: float64 (3, N) external force on free components [N]
    free: np.ndarray  #: float64 (3, N) 1 for free components, 0 for supported ones
    minv: np.ndarray  #: float64 (N,) ``1 / m_i`` [1/kg]


def lattice_record(lat: Any) -> LatticeRecord:
    """The :class:`LatticeRecord` of a :class:`hmps.lattice.Lattice` (its arrays, not copies)."""
    return LatticeRecord(
        lat.chunk_i,
        lat.chunk_len,
        lat.chunk_g,
        lat.mask,
        lat.off,
        lat.r0,
        lat.wk,
        lat.Ainv,
        lat.volume,
        lat.M,
    )


def state_record(arr: Any) -> StateRecord:
    """The :class:`StateRecord` of an object with arrays of its field names
    (:class:`hmps.state.State`)."""
    return StateRecord(
        arr.u,
        arr.v,
        arr.Q,
        arr.H,
        arr.vol_g,
        arr.W,
        arr.DE,
        arr.Uart,
        arr.f,
        arr.red,
        arr.fext,
        arr.free,
        arr.minv,
    )


@njit(inline="always", fastmath=FASTMATH)
def _bond_stress(a, k, o, tt, mk, wk, r0, u, vol_g, u0, u1, u2):  # noqa: ANN001, ANN202
    """One bond's share of B = sum w du (x) r0, D = sum w du, E = sum w V_j du (15-tuple)."""
    j = o + tt
    w = wk[k] * np.float64((mk >> np.uint64(k & 63)) & np.uint64(1))
    d0 = w * (u[0, j] - u0)
    d1 = w * (u[1, j] - u1)
    d2 = w * (u[2, j] - u2)
    x0 = r0[k, 0]
    x1 = r0[k, 1]
    x2 = r0[k, 2]
    vj = vol_g[j]
    return (
        a[0] + d0 * x0,
        a[1] + d0 * x1,
        a[2] + d0 * x2,
        a[3] + d1 * x0,
        a[4] + d1 * x1,
        a[5] + d1 * x2,
        a[6] + d2 * x0,
        a[7] + d2 * x1,
        a[8] + d2 * x2,
        a[9] + d0,
        a[10] + d1,
        a[11] + d2,
        a[12] + vj * d0,
        a[13] + vj * d1,
        a[14] + vj * d2,
    )


@njit(inline="always", fastmath=FASTMATH)
def _bond_force(a, k, o, tt, mk, wk, r0, Q):  # noqa: ANN001, ANN202
    """One bond's share of sum w Q_j r0 (3-tuple)."""
    j = o + tt
    w = wk[k] * np.float64((mk >> np.uint64(k & 63)) & np.uint64(1))
    x0 = r0[k, 0]
    x1 = r0[k, 1]
    x2 = r0[k, 2]
    return (
        a[0] + w * (Q[0, j] * x0 + Q[1, j] * x1 + Q[2, j] * x2),
        a[1] + w * (Q[3, j] * x0 + Q[4, j] * x1 + Q[5, j] * x2),
        a[2] + w * (Q[6, j] * x0 + Q[7, j] * x1 + Q[8, j] * x2),
    )


@njit(inline="always", fastmath=FASTMATH)
def _store_q(Q, DE, g, i, acc, tt, v, c_art, P, A, H):  # noqa: ANN001, ANN202
    """Write ``Q = V Pi A^{-1} - c V H`` (row-major 9-tuples) and ``DE = c (V D + E)`` of one
    particle."""
    cv = c_art * v
    DE[0, i] = cv * acc[9, tt] + c_art * acc[12, tt]
    DE[1, i] = cv * acc[10, tt] + c_art * acc[13, tt]
    DE[2, i] = cv * acc[11, tt] + c_art * acc[14, tt]
    Q[0, g] = v * (P[0] * A[0] + P[1] * A[3] + P[2] * A[6]) - cv * H[0]
    Q[1, g] = v * (P[0] * A[1] + P[1] * A[4] + P[2] * A[7]) - cv * H[1]
    Q[2, g] = v * (P[0] * A[2] + P[1] * A[5] + P[2] * A[8]) - cv * H[2]
    Q[3, g] = v * (P[3] * A[0] + P[4] * A[3] + P[5] * A[6]) - cv * H[3]
    Q[4, g] = v * (P[3] * A[1] + P[4] * A[4] + P[5] * A[7]) - cv * H[4]
    Q[5, g] = v * (P[3] * A[2] + P[4] * A[5] + P[5] * A[8]) - cv * H[5]
    Q[6, g] = v * (P[6] * A[0] + P[7] * A[3] + P[8] * A[6]) - cv * H[6]
    Q[7, g] = v * (P[6] * A[1] + P[7] * A[4] + P[8] * A[7]) - cv * H[7]
    Q[8, g] = v * (P[6] * A[2] + P[7] * A[5] + P[8] * A[8]) - cv * H[8]


@njit(inline="always")
def _load9(A, i):  # noqa: ANN001, ANN202
    """The 9 rows of column ``i`` of a (9, N) array (a row-major 3 x 3 matrix per particle)."""
    return A[0, i], A[1, i], A[2, i], A[3, i], A[4, i], A[5, i], A[6, i], A[7, i], A[8, i]


@njit(inline="always")
def _store9(A, i, x):  # noqa: ANN001, ANN202
    """Write the 9-tuple ``x`` into column ``i`` of a (9, N) array (explicit stores: a loop here
    would make the caller's particle loop non-innermost and scalar)."""
    A[0, i] = x[0]
    A[1, i] = x[1]
    A[2, i] = x[2]
    A[3, i] = x[3]
    A[4, i] = x[4]
    A[5, i] = x[5]
    A[6, i] = x[6]
    A[7, i] = x[7]
    A[8, i] = x[8]


@njit(inline="always", fastmath=FASTMATH)
def _accumulate(i0, L, g0, mask, off, r0, wk, u, vol_g):  # noqa: ANN001, ANN202
    """The bond sums of one chunk: ``B``, ``D``, ``E`` of :func:`_bond_stress` per particle, (15,
    L).

    Allocated here, inside the caller's chunk loop, so that LLVM knows it aliases nothing.
    """
    K = off.shape[0]
    acc = np.zeros((15, L))
    for kb in range(0, K, GROUP):
        o0 = g0 + off[kb]
        o1 = g0 + off[kb + 1]
        o2 = g0 + off[kb + 2]
        o3 = g0 + off[kb + 3]
        o4 = g0 + off[kb + 4]
        o5 = g0 + off[kb + 5]
        o6 = g0 + off[kb + 6]
        o7 = g0 + off[kb + 7]
        kw = kb >> 6
        for t in range(L):
            tt = np.uint64(t)
            g = g0 + tt
            mk = mask[i0 + tt, kw]
            u0 = u[0, g]
            u1 = u[1, g]
            u2 = u[2, g]
            a = (
                acc[0, tt],
                acc[1, tt],
                acc[2, tt],
                acc[3, tt],
                acc[4, tt],
                acc[5, tt],
                acc[6, tt],
                acc[7, tt],
                acc[8, tt],
                acc[9, tt],
                acc[10, tt],
                acc[11, tt],
                acc[12, tt],
                acc[13, tt],
                acc[14, tt],
            )
            a = _bond_stress(a, kb, o0, tt, mk, wk, r0, u, vol_g, u0, u1, u2)
            a = _bond_stress(a, kb + 1, o1, tt, mk, wk, r0, u, vol_g, u0, u1, u2)
            a = _bond_stress(a, kb + 2, o2, tt, mk, wk, r0, u, vol_g, u0, u1, u2)
            a = _bond_stress(a, kb + 3, o3, tt, mk, wk, r0, u, vol_g, u0, u1, u2)
            a = _bond_stress(a, kb + 4, o4, tt, mk, wk, r0, u, vol_g, u0, u1, u2)
            a = _bond_stress(a, kb + 5, o5, tt, mk, wk, r0, u, vol_g, u0, u1, u2)
            a = _bond_stress(a, kb + 6, o6, tt, mk, wk, r0, u, vol_g, u0, u1, u2)
            a = _bond_stress(a, kb + 7, o7, tt, mk, wk, r0, u, vol_g, u0, u1, u2)
            # explicit stores: a loop here would make this loop non-innermost and scalar
            acc[0, tt] = a[0]
            acc[1, tt] = a[1]
            acc[2, tt] = a[2]
            acc[3, tt] = a[3]
            acc[4, tt] = a[4]
            acc[5, tt] = a[5]
            acc[6, tt] = a[6]
            acc[7, tt] = a[7]
            acc[8, tt] = a[8]
            acc[9, tt] = a[9]
            acc[10, tt] = a[10]
            acc[11, tt] = a[11]
            acc[12, tt] = a[12]
            acc[13, tt] = a[13]
            acc[14, tt] = a[14]
    return acc


@njit(parallel=True, cache=True, fastmath=FASTMATH)
def stress_pass(lat, st, lam, mu, c_art, want_art):  # noqa: ANN001
    """Pass 1 on ``st.u``: ``Q`` on the grid, the energy density ``W`` (and ``U_art``) per particle.

    Parameters
    ----------
    lat : LatticeRecord
    st : StateRecord
        Reads ``u``, ``vol_g``; writes ``Q``, ``W``, ``DE``, ``H`` (what :func:`tangent_pass`
        linearises about) and, when ``want_art``, ``Uart``.
    lam, mu : float
        Lamé constants [Pa].
    c_art : float
        ``d E_art / S`` [Pa/m^2].
    want_art : bool
        Also compute ``Uart`` (a second bond loop: energy reports only).
    """
    ci, cl, cg = lat.chunk_i, lat.chunk_len, lat.chunk_g
    mask, off, r0, wk, Ainv, vol = lat.mask, lat.off, lat.r0, lat.wk, lat.Ainv, lat.volume
    u, vol_g, Q, W, DE, Uart, Hout = st.u, st.vol_g, st.Q, st.W, st.DE, st.Uart, st.H
    nc = ci.shape[0]
    K = off.shape[0]
    for c in prange(nc):
        i0 = ci[c]
        L = cl[c]
        g0 = cg[c]
        acc = _accumulate(i0, L, g0, mask, off, r0, wk, u, vol_g)
        for t in range(L):
            tt = np.uint64(t)
            i = i0 + tt
            g = g0 + tt
            b = _load9(acc, tt)  # B before A^{-1}: with 'reassoc' LLVM's sums follow the load order
            a = _load9(Ainv, i)
            h = displacement_gradient(b, a)
            e = green_strain(h)
            s = svk_stress(e, lam, mu)
            W[i] = svk_energy(e, lam, mu)
            _store_q(Q, DE, g, i, acc, tt, vol[i], c_art, first_piola(h, s), a, h)
            _store9(Hout, i, h)
            _store9(acc, tt, h)  # keep H for the U_art loop
        if want_art:
            res = np.zeros(L)
            for k in range(K):
                o = g0 + off[k]
                kw = k >> 6
                sh = np.uint64(k & 63)
                wkk = wk[k]
                x0 = r0[k, 0]
                x1 = r0[k, 1]
                x2 = r0[k, 2]
                for t in range(L):
                    tt = np.uint64(t)
                    w = wkk * np.float64((mask[i0 + tt, kw] >> sh) & np.uint64(1))
                    du0 = u[0, o + tt] - u[0, g0 + tt]
                    du1 = u[1, o + tt] - u[1, g0 + tt]
                    du2 = u[2, o + tt] - u[2, g0 + tt]
                    res[tt] += art_bond(w, fit_residual(du0, du1, du2, _load9(acc, tt), x0, x1, x2))
            for t in range(L):
                tt = np.uint64(t)
                Uart[i0 + tt] = art_energy(c_art, vol[i0 + tt], res[tt])


@njit(parallel=True, cache=True, fastmath=FASTMATH)
def tangent_pass(lat, lin, lam, mu, c_art):  # noqa: ANN001
    """Pass 1 linearised: ``dQ = dQ/du . v`` and ``dDE`` for a direction ``v``, about the state
    whose ``H`` is ``Hu``.

    ``H`` is linear in ``u``, so ``dH = H(v)`` (the same bond sums on ``v``); with ``F = I + H``,
    ``dE = (dF^T F + F^T dF)/2``, ``dS = 2 mu dE + lam tr(dE) I``, ``dPi = dF S + F dS`` and
    ``dQ = V dPi A^{-1} - c V dH``; ``DE`` is linear in ``u``.  :func:`force_pass` on ``(dQ, dDE)``
    with no external force then gives the derivative of the internal force along ``v``:
    ``-K_t v``, exactly (the Hessian of ``U + U_art``).

    Parameters
    ----------
    lat : LatticeRecord
    lin : StateRecord
        The linearised state: reads the direction ``v`` as ``u`` [m], ``Hu`` as ``H`` (written
        by :func:`stress_pass`) and ``vol_g``; writes ``dQ`` as ``Q`` [N/m] and ``dDE`` as
        ``DE`` [N]; nothing else.
    lam, mu, c_art : float
        :func:`stress_pass`'s.
    """
    ci, cl, cg = lat.chunk_i, lat.chunk_len, lat.chunk_g
    mask, off, r0, wk, Ainv, vol = lat.mask, lat.off, lat.r0, lat.wk, lat.Ainv, lat.volume
    v, Hu, vol_g, dQ, dDE = lin.u, lin.H, lin.vol_g, lin.Q, lin.DE
    nc = ci.shape[0]
    for c in prange(nc):
        i0 = ci[c]
        L = cl[c]
        g0 = cg[c]
        acc = _accumulate(i0, L, g0, mask, off, r0, wk, v, vol_g)
        for t in range(L):
            tt = np.uint64(t)
            i = i0 + tt
            g = g0 + tt
            a = _load9(Ainv, i)
            d = displacement_gradient(_load9(acc, tt), a)  # dH = B(v) A^{-1}
            h = _load9(Hu, i)
            s = svk_stress(green_strain(h), lam, mu)  # S at the state
            ds = svk_stress(green_strain_rate(h, d), lam, mu)
            _store_q(dQ, dDE, g, i, acc, tt, vol[i], c_art, first_piola_rate(h, s, d, ds), a, d)


@njit(parallel=True, cache=True, fastmath=FASTMATH)
def force_pass(lat, st):  # noqa: ANN001
    """Pass 2: the force on every particle and the step's reductions.

    Parameters
    ----------
    lat : LatticeRecord
    st : StateRecord
        Reads ``Q`` and ``DE`` (from :func:`stress_pass`), the velocity ``v``, ``fext`` (on free
        components, at the solved load), ``free``, ``minv``; writes ``f``, the elastic +
        artificial + external force on free components [N], and ``red``'s columns 0-3 per
        chunk: ``f.v``, ``sum m |v|^2``, ``sum |f|^2 / m``, ``sum |f|^2``.
    """
    ci, cl, cg = lat.chunk_i, lat.chunk_len, lat.chunk_g
    mask, off, r0, wk, M = lat.mask, lat.off, lat.r0, lat.wk, lat.M
    Q, DE, v, fext, free, minv, f, red = st.Q, st.DE, st.v, st.fext, st.free, st.minv, st.f, st.red
    nc = ci.shape[0]
    K = off.shape[0]
    for c in prange(nc):
        i0 = ci[c]
        L = cl[c]
        g0 = cg[c]
        acc = np.zeros((3, L))
        for kb in range(0, K, 4):  # groups of 4 here: with 8 the 72 load streams ran 2x slower
            o0 = g0 + off[kb]
            o1 = g0 + off[kb + 1]
            o2 = g0 + off[kb + 2]
            o3 = g0 + off[kb + 3]
            kw = kb >> 6
            for t in range(L):
                tt = np.uint64(t)
                mk = mask[i0 + tt, kw]
                a = (acc[0, tt], acc[1, tt], acc[2, tt])
                a = _bond_force(a, kb, o0, tt, mk, wk, r0, Q)
                a = _bond_force(a, kb + 1, o1, tt, mk, wk, r0, Q)
                a = _bond_force(a, kb + 2, o2, tt, mk, wk, r0, Q)
                a = _bond_force(a, kb + 3, o3, tt, mk, wk, r0, Q)
                acc[0, tt] = a[0]
                acc[1, tt] = a[1]
                acc[2, tt] = a[2]
        r_fv = 0.0
        r_mvv = 0.0
        r_ffm = 0.0
        r_res = 0.0
        for t in range(L):
            tt = np.uint64(t)
            i = i0 + tt
            g = g0 + tt
            m0 = M[0, i]
            m1 = M[1, i]
            m2 = M[2, i]
            f0 = (
                acc[0, tt] + Q[0, g] * m0 + Q[1, g] * m1 + Q[2, g] * m2 + DE[0, i] + fext[0, i]
            ) * free[0, i]
            f1 = (
                acc[1, tt] + Q[3, g] * m0 + Q[4, g] * m1 + Q[5, g] * m2 + DE[1, i] + fext[1, i]
            ) * free[1, i]
            f2 = (
                acc[2, tt] + Q[6, g] * m0 + Q[7, g] * m1 + Q[8, g] * m2 + DE[2, i] + fext[2, i]
            ) * free[2, i]
            f[0, i] = f0
            f[1, i] = f1
            f[2, i] = f2
            v0 = v[0, g]
            v1 = v[1, g]
            v2 = v[2, g]
            mi = minv[i]
            ff = f0 * f0 + f1 * f1 + f2 * f2
            r_fv += f0 * v0 + f1 * v1 + f2 * v2
            r_mvv += (v0 * v0 + v1 * v1 + v2 * v2) / mi
            r_ffm += ff * mi
            r_res += ff
        red[c, 0] = r_fv
        red[c, 1] = r_mvv
        red[c, 2] = r_ffm
        red[c, 3] = r_res


@njit(parallel=True, cache=True, fastmath=FASTMATH)
def viscous_pass(lat, st, visc):  # noqa: ANN001
    """Add the MPS viscous force ``m_i visc sum_j w_ij (v_j - v_i)`` (eq. 21) to ``st.f``.

    Kept out of :func:`force_pass` (measured: the branch there, even when not taken, cost
    the main loop its vectorisation, 3.2 ms against 1.4 ms).  ``st.red[:, 4]`` receives
    ``f_visc . v`` per chunk; ``visc`` [1/s].
    """
    ci, cl, cg, mask, off, wk = lat.chunk_i, lat.chunk_len, lat.chunk_g, lat.mask, lat.off, lat.wk
    v, free, minv, f, red = st.v, st.free, st.minv, st.f, st.red
    nc = ci.shape[0]
    K = off.shape[0]
    for c in prange(nc):
        i0 = ci[c]
        L = cl[c]
        g0 = cg[c]
        acc = np.zeros((3, L))
        for k in range(K):
            o = g0 + off[k]
            kw = k >> 6
            sh = np.uint64(k & 63)
            wkk = wk[k]
            for t in range(L):
                tt = np.uint64(t)
                w = wkk * np.float64((mask[i0 + tt, kw] >> sh) & np.uint64(1))
                acc[0, tt] += w * (v[0, o + tt] - v[0, g0 + tt])
                acc[1, tt] += w * (v[1, o + tt] - v[1, g0 + tt])
                acc[2, tt] += w * (v[2, o + tt] - v[2, g0 + tt])
        r_vis = 0.0
        for t in range(L):
            tt = np.uint64(t)
            i = i0 + tt
            g = g0 + tt
            s = visc / minv[i]
            for a in range(3):
                fv = s * acc[a, tt] * free[a, i]
                f[a, i] += fv
                r_vis += fv * v[a, g]
        red[c, 4] = r_vis


@njit(parallel=True, cache=True, fastmath=FASTMATH)
def integrate(ci, cl, cg, f, minv, u, v, dt, keep, mix):  # noqa: ANN001
    """Symplectic Euler with FIRE mixing: ``v <- keep v + mix f/m + dt f/m``, then ``u += dt v``.

    ``keep = 1, mix = 0`` is the plain step (kinetic damping); ``keep = 0`` starts from rest
    (a FIRE reset).  Supported components have ``f = 0`` and stay at rest.

    Returns
    -------
    float
        The kinetic energy ``sum m |v|^2 / 2`` after the step [J].
    """
    nc = ci.shape[0]
    ke = np.zeros(nc)
    for c in prange(nc):
        i0 = ci[c]
        L = cl[c]
        g0 = cg[c]
        acc = 0.0
        for t in range(L):
            tt = np.uint64(t)
            i = i0 + tt
            g = g0 + tt
            mi = minv[i]
            s = 0.0
            for a in range(3):
                acc_a = f[a, i] * mi
                va = keep * v[a, g] + (mix + dt) * acc_a
                v[a, g] = va
                u[a, g] += dt * va
                s += va * va
            acc += s / mi
        ke[c] = 0.5 * acc
    return ke.sum()


@njit(parallel=True, cache=True)
def undo_and_stop(ci, cl, cg, u, v, dt):  # noqa: ANN001
    """Kinetic-damping reset: undo the last position update (``u -= dt v``) and stop every
    particle."""
    nc = ci.shape[0]
    for c in prange(nc):
        g0 = cg[c]
        for t in range(cl[c]):
            g = g0 + np.uint64(t)
            for a in range(3):
                u[a, g] -= dt * v[a, g]
                v[a, g] = 0.0


@njit(parallel=True, cache=True)
def put(dst, index, src):  # noqa: ANN001
    """``dst[index] = src`` on flat arrays (the Newton-Krylov vectors into the padded grid)."""
    for j in prange(index.shape[0]):
        dst[index[j]] = src[j]


@njit(parallel=True, cache=True)
def take_negated(src, index, out):  # noqa: ANN001
    """``out = -src[index]`` on flat arrays (the Hessian product back from the particle forces)."""
    for j in prange(index.shape[0]):
        out[j] = -src[index[j]]


@njit(parallel=True, cache=True)
def lattice_moments(bonded, wk, r0, A, mask, screen):  # noqa: ANN001
    """The lattice's moment matrices and bond bits, one particle per iteration.

    ``A[i] = sum_k bonded[i, k] w_k r0_k (x) r0_k`` (row-major 9), summed over ``k`` in
    order with the product ``w_k (r0_ka r0_kb)``: the very sums of ``np.einsum("ik,k,kab->iab")``
    bit for bit (tested), at a tenth of its time on the full block (0.05 s against 0.4 s);
    ``mask[i, k >> 6]`` gets bit ``k & 63`` of each bond; ``screen[i] = det A / (tr A)^3``,
    a lower bound of the eigenvalue ratio ``lambda_min / lambda_max`` (``det <= lambda_min
    lambda_max^2`` and ``tr >= lambda_max``) that spares the exact eigenvalues of every
    well-conditioned particle.
    """
    n, K = bonded.shape
    for i in prange(n):
        a = np.zeros(9)
        for k in range(K):
            if bonded[i, k]:
                w = wk[k]
                for p in range(3):
                    for q in range(3):
                        a[3 * p + q] += w * (r0[k, p] * r0[k, q])
                mask[i, k >> 6] |= np.uint64(1) << np.uint64(k & 63)
        for p in range(9):
            A[i, p] = a[p]
        det = (
            a[0] * (a[4] * a[8] - a[5] * a[7])
            - a[1] * (a[3] * a[8] - a[5] * a[6])
            + a[2] * (a[3] * a[7] - a[4] * a[6])
        )
        tr = a[0] + a[4] + a[8]
        screen[i] = det / (tr * tr * tr) if tr > 0.0 else 0.0
