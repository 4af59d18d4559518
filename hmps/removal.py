"""The removal energy of each voxel on the HMPS energy: the sensitivity IESO actually needs.

For a design ``S`` in equilibrium under loads that do not depend on it, the compliance change
of removing voxel ``e`` is, to first order, ``2 [Pi(u; S) - Pi(u; S - e)]`` at the *frozen*
displacement ``u`` (``Pi = U + U_art``, the HMPS energy, docs/formulation.md §2): the energy the
structure loses with the voxel.  Today's default sensitivity (:class:`hmps.solver.HMPSBackend`
``sensitivity="shares"``) is each voxel's share of its 8 particles' ``V_i W_i``, which is not
that: removing a voxel also takes bonds from particles up to 2 l0 away (their one-sided
least-squares fits change: their ``A_i`` and ``H_i``) and changes its corners' volumes, and at a
surface those terms dominate (with the voxel shares, HMPS-driven IESO ended, at full scale, in
a design HMPS itself rates 9.2 % less stiff than the fem-linear design).

What changes when ``e`` goes (:mod:`hmps.lattice`'s rules, counted exactly):

* the volumes ``V_i = (solid voxels at i)/8 l0^3`` of its 8 corners (``"nodal"``; a particle
  whose only voxel it was vanishes, with its energy, under either volume rule);
* a bond ``(i, i + d)`` exists while each of its sample points ``i + t d`` (t = 1/4, 1/2, 3/4)
  lies in the closure of a solid voxel and both ends are particles; a sample point in the
  closure of ``e`` loses its support when ``e`` was its only solid voxel there.  Such a point is
  at most ``3/4 x 2 = 1.5 l0`` from ``i`` per axis, so the particles whose bonds can change have
  node indices ``e_a - 1 ... e_a + 2`` on every axis (64 nodes); a bond to a vanished particle
  also loses its ``t = 3/4`` support (every voxel containing that point contains the far end),
  so no wider window is needed;
* every changed particle's energy ``V_i W(H_i) + V_i c/2 sum_j w_ij |u_j - u_i - H_i r0_ij|^2`` is
  recomputed with its new bonds (new ``A_i``, new ``H_i``); nothing else in ``Pi`` reads them.

The energy is :mod:`hmps.energy`'s, the functions the backend's passes call (``H`` from the
bond sums and ``A_i^{-1}``, the Green strain, ``W``, the fit residuals of ``U_art``); this
module finds only the bonds, ``A_i`` and the volumes of a design with or without a voxel.

The difference is taken between two evaluations by the same code (no fast-math), so a
particle that does not change contributes exactly zero; each particle's energy in the design as
it is is computed once, by the same function.  Cost: on the solid half block (48 x 15 x 48,
34 560 voxels) ~1 s on one thread, ~250 times less than the windowed re-evaluation (two lattices
per voxel) ``benchmarks/arbiter.py`` used before; tested against the backend's own energy of the
design rebuilt without each voxel (``tests/test_removal.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from voxel.model import DESIGN

from .energy import (
    art_bond,
    art_energy,
    displacement_gradient,
    fit_residual,
    green_strain,
    svk_energy,
)
from .lattice import BOND_SAMPLES, Lattice, _closure_offsets

#: The most closure voxels of one sample point (a point at a node: 8).
MAX_CLOSURE = 8


def _sample_table(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per stencil offset and sample: the sample point times 4 (integers), its closure voxels.

    Returns
    -------
    p4 : int64 (K, S, 3)
        ``4 t d`` (exact: t is a multiple of 1/4).
    nclos : int64 (K, S)
        Number of closure voxels of the point.
    clos : int64 (K, S, MAX_CLOSURE, 3)
        Their offsets relative to the particle's node.
    """
    K, S = len(offsets), len(BOND_SAMPLES)
    p4 = np.zeros((K, S, 3), dtype=np.int64)
    nclos = np.zeros((K, S), dtype=np.int64)
    clos = np.zeros((K, S, MAX_CLOSURE, 3), dtype=np.int64)
    for k, d in enumerate(offsets):
        for s, t in enumerate(BOND_SAMPLES):
            p4[k, s] = np.rint(4.0 * t * d).astype(np.int64)
            cs = _closure_offsets(t * d.astype(np.float64))
            nclos[k, s] = len(cs)
            clos[k, s, : len(cs)] = cs
    return p4, nclos, clos


@njit(inline="always")
def _has_support(n0, n1, n2, k, s, e0, e1, e2, solid, nclos, clos):  # noqa: ANN001, ANN202
    """Whether sample point ``s`` of offset ``k`` from node ``n`` lies in the closure of a solid
    voxel other than ``e``."""
    for q in range(nclos[k, s]):
        x, y, z = n0 + clos[k, s, q, 0], n1 + clos[k, s, q, 1], n2 + clos[k, s, q, 2]
        if solid[x, y, z] and not (x == e0 and y == e1 and z == e2):
            return True
    return False


@njit(inline="always")
def _voxels_at(n0, n1, n2, e0, e1, e2, solid):  # noqa: ANN001, ANN202
    """The number of solid voxels other than ``e`` that have node ``n`` as a corner."""
    nv = 0
    for a in range(2):
        for b in range(2):
            for c in range(2):
                x, y, z = n0 - a, n1 - b, n2 - c
                if solid[x, y, z] and not (x == e0 and y == e1 and z == e2):
                    nv += 1
    return nv


@njit(cache=True)
def _particle_energy(
    n0, n1, n2, e0, e1, e2, solid, u, offsets, wk, r0, nclos, clos, vol_mode, l0, lam, mu, c_art
):  # noqa: ANN001, ANN202
    """``V W(H) + U_art`` of the particle at padded node ``(n0, n1, n2)`` with voxel ``e`` removed
    (``e0 < 0``: nothing removed) [J]; 0 where the node is no particle (:mod:`hmps.energy`).

    ``solid`` and ``u`` are padded by :data:`PAD` voxels / nodes on every side (so every index is in
    range)."""
    nv = _voxels_at(n0, n1, n2, e0, e1, e2, solid)  # its volume, and whether it is a particle
    if nv == 0:
        return 0.0
    V = nv / 8.0 * l0**3 if vol_mode == 0 else l0**3
    K = offsets.shape[0]
    S = nclos.shape[1]
    A = np.zeros(6)  # xx yy zz xy xz yz
    B = np.zeros(9)
    bond = np.zeros(K, dtype=np.bool_)
    for k in range(K):
        if wk[k] == 0.0:
            continue
        j0, j1, j2 = n0 + offsets[k, 0], n1 + offsets[k, 1], n2 + offsets[k, 2]
        if _voxels_at(j0, j1, j2, e0, e1, e2, solid) == 0:  # the far end must be a particle
            continue
        ok = True
        for s in range(S):
            if not _has_support(n0, n1, n2, k, s, e0, e1, e2, solid, nclos, clos):
                ok = False
                break
        if not ok:
            continue
        bond[k] = True
        w = wk[k]
        x0, x1, x2 = r0[k, 0], r0[k, 1], r0[k, 2]
        A[0] += w * x0 * x0
        A[1] += w * x1 * x1
        A[2] += w * x2 * x2
        A[3] += w * x0 * x1
        A[4] += w * x0 * x2
        A[5] += w * x1 * x2
        for r in range(3):
            du = w * (u[j0, j1, j2, r] - u[n0, n1, n2, r])
            B[3 * r] += du * x0
            B[3 * r + 1] += du * x1
            B[3 * r + 2] += du * x2
    # A^-1 by cofactors (A is symmetric positive definite on a voxel lattice: lattice.py)
    a00, a11, a22, a01, a02, a12 = A[0], A[1], A[2], A[3], A[4], A[5]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    inv = (
        c00 / det,
        c01 / det,
        c02 / det,
        c01 / det,
        c11 / det,
        c12 / det,
        c02 / det,
        c12 / det,
        c22 / det,
    )
    h = displacement_gradient((B[0], B[1], B[2], B[3], B[4], B[5], B[6], B[7], B[8]), inv)
    W = svk_energy(green_strain(h), lam, mu)
    res = 0.0
    if c_art > 0.0:
        for k in range(K):
            if not bond[k]:
                continue
            j0, j1, j2 = n0 + offsets[k, 0], n1 + offsets[k, 1], n2 + offsets[k, 2]
            du0 = u[j0, j1, j2, 0] - u[n0, n1, n2, 0]
            du1 = u[j0, j1, j2, 1] - u[n0, n1, n2, 1]
            du2 = u[j0, j1, j2, 2] - u[n0, n1, n2, 2]
            res += art_bond(wk[k], fit_residual(du0, du1, du2, h, r0[k, 0], r0[k, 1], r0[k, 2]))
    return V * W + art_energy(c_art, V, res)


@njit(cache=True)
def _changes(n0, n1, n2, e0, e1, e2, solid, offsets, wk, p4, nclos, clos):  # noqa: ANN001, ANN202
    """Whether removing voxel ``e`` changes the particle at node ``n`` (its volume, or a bond's
    support)."""
    if e0 <= n0 <= e0 + 1 and e1 <= n1 <= e1 + 1 and e2 <= n2 <= e2 + 1:
        return True
    K = offsets.shape[0]
    S = nclos.shape[1]
    for k in range(K):
        if wk[k] == 0.0:  # a padding offset of the lattice's stencil: never a bond
            continue
        for s in range(S):
            # the sample point, times 4, inside the closure of e (times 4)?
            q0 = 4 * n0 + p4[k, s, 0]
            q1 = 4 * n1 + p4[k, s, 1]
            q2 = 4 * n2 + p4[k, s, 2]
            if not (
                4 * e0 <= q0 <= 4 * e0 + 4
                and 4 * e1 <= q1 <= 4 * e1 + 4
                and 4 * e2 <= q2 <= 4 * e2 + 4
            ):
                continue
            if not _has_support(n0, n1, n2, k, s, e0, e1, e2, solid, nclos, clos):
                return True  # this sample point (if its bond was there) loses its only support
    return False


@njit(parallel=True, cache=True)
def _energy_pass(nodes, solid, u, offsets, wk, r0, nclos, clos, vol_mode, l0, lam, mu, c_art, out):  # noqa: ANN001
    """``out[n] = `` each particle's energy in the design as it is [J], at the padded nodes
    ``nodes``."""
    for i in prange(nodes.shape[0]):
        n0, n1, n2 = nodes[i, 0], nodes[i, 1], nodes[i, 2]
        out[n0, n1, n2] = _particle_energy(
            n0,
            n1,
            n2,
            -1,
            -1,
            -1,
            solid,
            u,
            offsets,
            wk,
            r0,
            nclos,
            clos,
            vol_mode,
            l0,
            lam,
            mu,
            c_art,
        )


@njit(parallel=True, cache=True)
def _removal_pass(
    voxels, solid, u, energy, offsets, wk, r0, p4, nclos, clos, vol_mode, l0, lam, mu, c_art, out
):  # noqa: ANN001
    """``out[v] = Pi(u; S) - Pi(u; S - e_v)`` for each padded voxel index ``voxels[v]`` [J]
    (``energy``: :func:`_energy_pass`'s, on the padded node grid)."""
    for v in prange(voxels.shape[0]):
        e0, e1, e2 = voxels[v, 0], voxels[v, 1], voxels[v, 2]
        d = 0.0
        for a in range(-1, 3):
            for b in range(-1, 3):
                for c in range(-1, 3):
                    n0, n1, n2 = e0 + a, e1 + b, e2 + c
                    if not _changes(n0, n1, n2, e0, e1, e2, solid, offsets, wk, p4, nclos, clos):
                        continue
                    d += energy[n0, n1, n2] - _particle_energy(
                        n0,
                        n1,
                        n2,
                        e0,
                        e1,
                        e2,
                        solid,
                        u,
                        offsets,
                        wk,
                        r0,
                        nclos,
                        clos,
                        vol_mode,
                        l0,
                        lam,
                        mu,
                        c_art,
                    )
        out[v] = d


#: Padding of the solid and displacement arrays [voxels / nodes]: a changed particle is at most
#: 1 node below its voxel, its bonds reach 2 further and the far end's voxels 1 more: 4.
PAD = 4
#: The largest influence radius the fixed window and padding serve [l0] (bonds of at most 2 l0 per
#: axis).
MAX_RE = 3.0


def _inputs(lat: Lattice, u: np.ndarray, volume: str, c_art: float) -> tuple:
    """The padded solid and displacement arrays, the sample table and the scalars of the passes."""
    if not lat.r_e < MAX_RE:
        raise ValueError(f"removal_energies needs r_e < {MAX_RE:g} l0, got {lat.r_e!r}")
    model = lat.model
    solid = np.pad(model.solid, PAD, constant_values=False)
    up = np.where(model.active_nodes[..., None], u, 0.0)
    up = np.ascontiguousarray(np.pad(up, ((PAD, PAD), (PAD, PAD), (PAD, PAD), (0, 0))))
    vol_mode = 0 if volume == "nodal" else 1
    mat = model.material
    scalars = (vol_mode, float(model.l0), float(mat.lam), float(mat.mu), float(c_art))
    return solid, up, _sample_table(lat.offsets), scalars


def particle_energies(
    lat: Lattice, u: np.ndarray, volume: str = "nodal", c_art: float = 0.0
) -> np.ndarray:
    """Each particle's ``V_i W_i + U_art,i`` [J] on the node grid, zero off the particles.

    Evaluated from the design alone (each particle's bonds, ``A_i`` and ``H_i`` found anew, no
    fast-math) through :mod:`hmps.energy`: the energy the removal energies are differences of,
    and what the backend's passes are tested against.  Parameters as :func:`removal_energies`.

    Returns
    -------
    ndarray, shape (nx+1, ny+1, nz+1)
    """
    solid, up, (_, nclos, clos), scalars = _inputs(lat, u, volume, c_art)
    energy = np.zeros(up.shape[:3])
    offsets, wk, r0 = lat.offsets, lat.wk, lat.r0
    _energy_pass(lat.node + PAD, solid, up, offsets, wk, r0, nclos, clos, *scalars, energy)
    return energy[PAD:-PAD, PAD:-PAD, PAD:-PAD].copy()


def removal_energies(
    lat: Lattice, u: np.ndarray, volume: str = "nodal", c_art: float = 0.0, design_only: bool = True
) -> np.ndarray:
    """Each solid voxel's frozen-displacement removal energy on the HMPS energy [J], shape (nx, ny,
    nz).

    ``Pi(u; S) - Pi(u; S without the voxel)`` with ``Pi = sum_i V_i W_i + U_art`` (module
    docstring); zero at void voxels (and at non-design ones when ``design_only``).

    Parameters
    ----------
    lat : Lattice
        The design's lattice (:meth:`hmps.solver.HMPSBackend.lattice`): its model ``S`` and its
        stencil, weights and bond vectors; ``r_e < 3`` l0.
    u : ndarray, shape (nx+1, ny+1, nz+1, 3)
        The displacement [m] (values at inactive nodes are not read).
    volume : {"nodal", "uniform"}
        The lattice's particle volumes (:func:`hmps.lattice.build_lattice`).
    c_art : float
        ``c = d E_art / S`` of :class:`hmps.solver.HMPSBackend` [Pa/m^2] (0: no oscillation
        suppression).
    design_only : bool
        Compute design voxels only (what IESO ranks).
    """
    solid, up, (p4, nclos, clos), scalars = _inputs(lat, u, volume, c_art)
    model = lat.model
    offsets, wk, r0 = lat.offsets, lat.wk, lat.r0
    energy = np.zeros(up.shape[:3])
    _energy_pass(lat.node + PAD, solid, up, offsets, wk, r0, nclos, clos, *scalars, energy)
    pick = model.solid & (model.kind == DESIGN) if design_only else model.solid
    vox = np.argwhere(pick).astype(np.int64) + PAD
    out = np.zeros(len(vox))
    _removal_pass(vox, solid, up, energy, offsets, wk, r0, p4, nclos, clos, *scalars, out)
    res = np.zeros(model.shape)
    res[tuple((vox - PAD).T)] = out
    return res
