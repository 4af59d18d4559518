"""The state of an HMPS solve and its energy, forces and tangent products on a lattice.

A solve's :class:`State` holds its work arrays on the padded node grid of the lattice
(:mod:`hmps.lattice`).  :func:`stress` is pass 1 (the least-squares ``F``, the SVK stress,
the particle energies ``W`` and ``U_art``: docs/formulation.md §2), :func:`forces` adds pass 2
(the force ``-dPi/du`` and the step's reductions), and :class:`FreeView` gives the chosen
DOFs as one flat vector with the exact Hessian products on it.  The kernels are
:mod:`hmps.kernels`'s; this module only arranges their arrays.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np

from voxel.model import CORNERS
from voxel.response import Response

from numerics.precondition import AdaptedPreconditioner, Preconditioner

from . import kernels as K
from .lattice import Lattice
from .params import DIM


@dataclass
class State:
    """Work arrays of one solve (padded grid G, particles N, chunks C), structure of arrays."""

    u: np.ndarray  # (3, G)
    v: np.ndarray  # (3, G)
    Q: np.ndarray  # (9, G)
    H: np.ndarray  # (9, N) displacement gradient of the last pass 1
    vol_g: np.ndarray  # (G,)
    W: np.ndarray  # (N,)
    DE: np.ndarray  # (3, N)
    Uart: np.ndarray  # (N,)
    f: np.ndarray  # (3, N)
    red: np.ndarray  # (C, N_RED)
    fext: np.ndarray  # (3, N)
    free: np.ndarray  # (3, N)
    minv: np.ndarray  # (N,)

    def particle_u(self, lat: Lattice) -> np.ndarray:
        """Displacements of the particles, (N, 3)."""
        return lat.from_grid(self.u)

    def set_particle_u(self, lat: Lattice, up: np.ndarray) -> None:
        """Set the particles' displacements from an (N, 3) array."""
        self.u[:, lat.gidx.astype(np.int64)] = up.T


def new_state(lat: Lattice, load_factor: float) -> State:
    """A solve's state at rest under ``load_factor`` times the model's loads (dead loads on
    the free components only)."""
    m = lat.model
    G, N = lat.n_grid, lat.n_particles
    fext = lat.node_field_to_particles(m.loads) * load_factor
    free = (~lat.node_field_to_particles(m.effective_fixed)).astype(np.float64)
    return State(
        u=np.zeros((3, G)),
        v=np.zeros((3, G)),
        Q=np.zeros((9, G)),
        H=np.zeros((9, N)),
        vol_g=lat.to_grid(lat.volume),
        W=np.zeros(N),
        DE=np.zeros((3, N)),
        Uart=np.zeros(N),
        f=np.zeros((3, N)),
        red=np.zeros((len(lat.chunk_i), K.N_RED)),
        fext=np.ascontiguousarray((fext * free).T),
        free=np.ascontiguousarray(free.T),
        minv=1.0 / (m.material.rho * lat.volume),
    )


def c_art(lat: Lattice, E_art_ratio: float) -> float:
    """Kondo's oscillation-suppression stiffness ``c = d E_art / S`` [Pa/m^2]
    (docs/formulation.md §2), ``E_art = E_art_ratio E``."""
    return DIM * E_art_ratio * lat.model.material.E / lat.S


def stress(lat: Lattice, st: State, c: float, want_art: bool) -> None:
    """Pass 1 on the current ``st.u``: ``H``, ``Q``, ``W``, ``DE`` (and ``U_art`` per particle
    where ``want_art``); ``c`` from :func:`c_art`."""
    mat = lat.model.material
    K.stress_pass(K.lattice_record(lat), K.state_record(st), mat.lam, mat.mu, c, want_art)


def forces(
    lat: Lattice, st: State, c: float, visc: float = 0.0, want_art: bool = False
) -> np.ndarray:
    """Passes 1 and 2 on the current ``st.u`` (and the MPS viscous force where ``visc > 0``);
    returns the per-block reductions summed, (N_RED,)."""
    stress(lat, st, c, want_art)
    rec, sr = K.lattice_record(lat), K.state_record(st)
    K.force_pass(rec, sr)
    if visc > 0.0:
        K.viscous_pass(rec, sr, visc)
    return st.red.sum(axis=0)


def particle_index(lat: Lattice, entries: np.ndarray) -> np.ndarray:
    """Flat index into a (3, N) particle array of each flat node-grid-field index in ``entries``."""
    m = lat.model
    node_particle = np.full(m.n_nodes, -1, dtype=np.int64)
    node_particle[np.ravel_multi_index(lat.node.T, m.node_shape)] = np.arange(lat.n_particles)
    part = node_particle[entries // 3]
    if (part < 0).any():
        raise ValueError("a DOF of the numbering is on a node with no particle")
    return (entries % 3) * lat.n_particles + part


class FreeView:
    """Chosen DOFs of a solve's particle arrays as one flat vector, and Hessian products on it.

    ``pidx`` indexes the (3, N) particle arrays (:func:`particle_index`); ``c`` is the
    oscillation-suppression stiffness (:func:`c_art`); the other arrays are the work arrays
    of :meth:`hessian`.
    """

    def __init__(
        self,
        lat: Lattice,
        st: State,
        pidx: np.ndarray,
        c: float,
        work: State | None = None,
        share: bool = False,
    ) -> None:
        G, N = lat.n_grid, lat.n_particles
        self.lat, self.arr, self.pidx, self.c = lat, st, pidx, c
        self.gidx = lat.gidx.astype(np.int64)
        if work is not None:
            # the work arrays of a state the caller holds for this view alone
            # (:class:`TangentWork`): its u, zero off the chosen entries, is the direction, its
            # v and fext (zero) the velocity and load
            self.v, self.dQ, self.dDE, self.still = work.u, work.Q, work.DE, work.v
            self.no_load, self.f, self.red = work.fext, work.f, work.red
        else:
            self.v = np.zeros((3, G))  # the direction on the padded grid
            if share:
                # ``st``'s pass-1 outputs, which only its next pass 2 reads (pass 1 remakes
                # them first), and its velocity, zero in a static solve: 12 G + 3 N floats
                self.dQ, self.dDE, self.still = st.Q, st.DE, st.v
            else:
                self.dQ = np.zeros((9, G))
                self.dDE = np.zeros((3, N))
                self.still = np.zeros((3, G))  # no velocity: the power sums are unused
            self.no_load = np.zeros((3, N))
            self.f = np.zeros((3, N))
            self.red = np.zeros_like(st.red)
        # a vector on all particle components, zero off ``pidx`` (made at the first set_u: the
        # tangent operators' views never set u)
        self._full: np.ndarray | None = None
        comp, part = np.divmod(pidx, N)
        # where each chosen entry sits in the padded (3, G) grid
        self._gpos = comp * G + self.gidx[part]
        # the passes' records, made once: every array in them is filled in place, never replaced
        self._rec = K.lattice_record(lat)
        # the linearised state: the direction as u, the state's H, the rates into dQ and dDE
        self._lin = K.state_record(st)._replace(
            u=self.v,
            v=self.still,
            Q=self.dQ,
            DE=self.dDE,
            f=self.f,
            red=self.red,
            fext=self.no_load,
        )

    def at_gradient(self, H: np.ndarray) -> FreeView:
        """This view's products about another state's displacement gradient ``H`` (9, N): a
        view that shares every work array with this one (so products of the two are made one
        after the other, never together), its own only the linearised state's record."""
        other = copy.copy(self)
        other._lin = self._lin._replace(H=H)
        return other

    def gather(self, a: np.ndarray) -> np.ndarray:
        """The chosen entries of a (3, N) particle array, (n,) (a copy)."""
        return a.reshape(-1)[self.pidx]

    def _spread(self, x: np.ndarray) -> np.ndarray:
        if self._full is None:
            self._full = np.zeros(3 * self.lat.n_particles)
        self._full[self.pidx] = x
        return self._full.reshape(3, -1)

    def set_u(self, x: np.ndarray) -> None:
        """Put the displacements ``x`` (n,) [m] into ``arr.u`` (the other components zero)."""
        self.arr.u[:, self.gidx] = self._spread(x)

    def hessian(self, v: np.ndarray) -> np.ndarray:
        """``K_t v`` [N] on the chosen entries, ``v`` (n,) [m]: the Hessian of ``U + U_art`` at the
        state of the last pass 1 on ``arr`` (its ``H``), exactly: the linearised pass 1
        (:func:`hmps.kernels.tangent_pass`) and the force pass with no load.

        The direction is put straight into the padded grid and the result taken from the forces
        by two numba loops (the numpy scatter and gather cost 10 of the 33 ms of a product on
        the full block).  ``v`` off the chosen entries is zero: nothing else is ever written
        there.
        """
        mat = self.lat.model.material
        K.put(self.v.reshape(-1), self._gpos, np.ascontiguousarray(v, dtype=np.float64))
        K.tangent_pass(self._rec, self._lin, mat.lam, mat.mu, self.c)
        K.force_pass(self._rec, self._lin)
        out = np.empty(self.pidx.size)
        K.take_negated(self.f.reshape(-1), self.pidx, out)
        return out


class TangentWork:
    """What every tangent operator of one lattice on one numbering shares: a state whose pass 1
    gives each operator its displacement gradient, and one :class:`FreeView` whose work arrays
    are that state's own (:meth:`FreeView.at_gradient`).

    An operator then holds only its ``H`` (9 N floats, written by its pass 1), where a state
    and a view of its own were ~75 N: the judgement keeps three at a time (the reference
    tangent, the last eigen-solve's bound to the multigrid, the rate's), which was ~1 KiB a
    particle of the solid block (``benchmarks/memory.py``).

    Parameters
    ----------
    lat : Lattice
    pidx : ndarray of int64, shape (n,)
        The entries of the (3, N) particle arrays the operators act on
        (:func:`particle_index`).
    c : float
        The oscillation-suppression stiffness (:func:`c_art`).
    """

    def __init__(self, lat: Lattice, pidx: np.ndarray, c: float) -> None:
        self.lat, self.c = lat, c
        self.state = new_state(lat, 0.0)
        self.view = FreeView(lat, self.state, pidx, c, work=self.state)

    def operator(self, u_particles: np.ndarray) -> FreeView:
        """The tangent at the particle displacements ``u_particles`` (N, 3) [m] (zero on the
        supported components): a view of its own ``H`` over the shared work arrays."""
        st = self.state
        st.set_particle_u(self.lat, u_particles)
        st.H = np.empty_like(st.H)  # pass 1 writes the new operator's own H (no copy)
        stress(self.lat, st, self.c, False)
        st.u[:] = 0.0  # the views' direction: zero off the chosen entries
        return self.view.at_gradient(st.H)


def free_view(
    lat: Lattice,
    st: State,
    pc: Preconditioner | AdaptedPreconditioner,
    c: float,
    share: bool = False,
) -> FreeView:
    """The free DOFs of ``pc.dofs`` (the K_0 numbering) as a view of a solve's particle arrays.

    ``share``: the view's products use ``st``'s ``Q``, ``DE`` and ``v`` as their work arrays
    (:class:`FreeView`); only for a static solve, whose every force evaluation starts with a
    pass 1 and whose velocity stays zero while it uses the view."""
    m = lat.model
    return FreeView(
        lat,
        st,
        particle_index(
            lat, pc.dofs.from_grid(np.arange(m.n_nodes * 3).reshape(m.node_shape + (3,)))
        ),
        c,
        share=share,
    )


def warm_start(lat: Lattice, st: State, initial: Response) -> None:
    """Start ``st`` from ``initial``'s displacement: particles present in both designs take it,
    new particles the mean of their bonded neighbours that were present."""
    if initial.u.shape != lat.model.node_shape + (3,):
        raise ValueError(
            f"initial response is on node grid {initial.u.shape[:3]}, the model's is "
            f"{lat.model.node_shape}"
        )
    free = st.free.T
    up = lat.node_field_to_particles(initial.u) * free
    if initial.active is not None:
        known = lat.node_field_to_particles(initial.active)
    else:  # backends always set it; without it, a free particle at exactly zero is new
        known = np.any(up != 0.0, axis=1) | np.all(free == 0.0, axis=1)
    if not known.all():
        up = fill_new_particles(lat, up, known) * free
    st.set_particle_u(lat, up)


def fill_new_particles(
    lat: Lattice, up: np.ndarray, known: np.ndarray, sweeps: int = 4
) -> np.ndarray:
    """Give particles absent from the previous design the mean displacement of their known bonded
    neighbours."""
    up = up.copy()
    known = known.copy()
    bonded = lat.bonded()
    nbr = neighbour_table(lat)  # (N, K) particle index or -1
    for _ in range(sweeps):
        new = np.flatnonzero(~known)
        if new.size == 0:
            break
        idx = nbr[new]
        ok = bonded[new] & (idx >= 0)
        ok &= known[np.where(idx >= 0, idx, 0)]
        cnt = ok.sum(axis=1)
        has = cnt > 0
        s = np.einsum("nk,nkc->nc", ok, up[np.where(idx >= 0, idx, 0)])
        up[new[has]] = s[has] / cnt[has, None]
        known[new[has]] = True
    return up


def neighbour_table(lat: Lattice) -> np.ndarray:
    """Particle index of each stencil neighbour, int64 (N, K), -1 where no particle."""
    where = np.full(lat.n_grid, -1, dtype=np.int64)
    g = lat.gidx.astype(np.int64)
    where[g] = np.arange(lat.n_particles)
    return where[(g[:, None] + lat.off.astype(np.int64)[None, :]) % lat.n_grid]


def response(
    lat: Lattice, st: State, load_factor: float, result: dict[str, Any], wall: float
) -> Response:
    """The :class:`Response` of a solve's final state (after a pass 1 with ``U_art``):
    node-grid displacements, each voxel's share of its particles' ``V_i W_i``, compliance
    ``f_ext . u``, and ``result`` with the energies and the lattice's size in ``info``."""
    m = lat.model
    up = st.particle_u(lat)
    u_nodes = lat.particles_to_node_field(up)
    U = float(lat.volume @ st.W)
    U_art = float(st.Uart.sum())
    C = float((st.fext.T * up).sum())
    share = lat.volume * st.W / lat.node_field_to_particles(m.solid_per_node).astype(np.float64)
    share_nodes = lat.particles_to_node_field(share)
    nx, ny, nz = m.shape
    Ue = np.zeros(m.shape)
    for dx, dy, dz in CORNERS:
        Ue += share_nodes[dx : dx + nx, dy : dy + ny, dz : dz + nz]
    Ue *= m.solid
    info = result | {
        "U": U,
        "U_art": U_art,
        "wall_s": wall,
        "particles": lat.n_particles,
        "bonds": lat.n_bonds,
    }
    return Response(
        u=u_nodes,
        element_energy=Ue,
        compliance=C,
        strain_energy=U,
        load_factor=load_factor,
        converged=result["converged"],
        info=info,
        active=m.active_nodes,
    )
