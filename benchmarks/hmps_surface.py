"""The surface particles' treatment of HMPS, measured against the refined-FEM arbiter (issue 25).

Run by hand, not in CI:

    python benchmarks/hmps_surface.py CASE [CASE ...] [--eart 0.1] [--json OUT.json] [--work DIR]

(cases as in ``benchmarks/arbiter.py``: ``cantilever``, ``block-half``, ``block-half-mid``; the
arbiter's fields are read from ``DIR/arbiter-CASE-k1-2-3-4.npz`` where ``arbiter.py --work DIR``
cached them, else computed).

A particle on a surface sees neighbours on one side only.  Its least-squares deformation
gradient ``F_i = (sum_j w r (x) r0) A_i^-1`` is then exact for affine motion but, for a field
that varies, the gradient *at the centroid of its one-sided neighbourhood*, up to l0 inside:
first order in l0 where the interior estimate is second order.  Bending has its largest strains
at the surface, so the estimate there is low.  The candidates, each the *linearised* HMPS energy
(small strain; the models' loads are linear) with the same ``U_art`` (the linear fit's residual,
as today), written as a per-bond gradient operator ``H_i = sum_k (u_j - u_i) (x) g_ik``:

* ``lsq1``: today's, ``g_ik = w_k A_i^-1 r0_k`` (checked against the backend's own tangent
  operator on every case, to round-off);
* ``lsq2``: second-order (quadratic) least squares: the fit of ``u_j - u_i`` by the 3 linear and
  6 quadratic monomials of ``r0``, ``g_ik`` its linear part.  In a full (symmetric)
  neighbourhood the odd moments vanish, so the interior is unchanged; at a surface it is the
  one-sided second-order difference.  Where the 9 x 9 moment matrix is singular (a member two
  particles thick has ``z^2 = z`` on every bond) the particle keeps ``lsq1``
  (:data:`LSQ2_RANK_TOL`);
* ``blend B``: the *A^-1 guard* carried to where it would act: ``A_i`` replaced by
  ``A_i + B (A_full - A_i)`` (``A_full`` a full neighbourhood's), which bounds ``A_i^-1`` at
  every surface particle by the interior's, at the price of affine exactness there.

Each candidate is solved (CG, preconditioned by AMG of the hexahedral stiffness of the same
voxels) and reported as ``benchmarks/arbiter.py`` does: compliance over the arbiter's, the
filtered sensitivity's ratio to the arbiter's (median, IQR over median, layer tilt, Spearman,
first removal overlap).  It also reports the smallest eigenvalue ratio of any ``A_i`` (the guard
of :mod:`hmps.lattice` rejects below 1e-8).
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from _common import machine
from arbiter import cached_arbiter, case_model, compare

from voxel.model import CORNERS, VoxelModel

from numerics.stiffness import amg_hierarchy, dofs_of, rigid_body_modes

from hmps import HMPSBackend

from fem_reference.assembly import assemble_free, element_stiffness

log = logging.getLogger("benchmarks.hmps_surface")

#: ``lsq2`` keeps the linear fit where the 9 x 9 moment matrix (monomials in units of l0) has an
#: eigenvalue ratio below this: exactly singular cases (two particle layers) sit at ~1e-17; a
#: face particle with its single 2 l0 bond of weight 0.05 normal to the face sits at ~1e-3.
LSQ2_RANK_TOL = 1e-9
#: CG tolerance of each candidate's solve (relative residual): compliance to ~1e-10.
CG_RTOL = 1e-10


def bonds(lat) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # noqa: ANN001
    """The lattice's bonds as arrays: ``(i, k, j)`` particle, stencil offset, neighbour."""
    K = lat.offsets.shape[0]
    bits = np.zeros((len(lat.node), K), dtype=bool)
    for k in range(K):
        bits[:, k] = (lat.mask[:, k >> 6] >> np.uint64(k & 63)) & np.uint64(1) != 0
    pid = -np.ones(lat.model.node_shape, dtype=np.int64)
    pid[lat.node[:, 0], lat.node[:, 1], lat.node[:, 2]] = np.arange(len(lat.node))
    i, k = np.nonzero(bits)
    nb = lat.node[i] + lat.offsets[k]
    j = pid[nb[:, 0], nb[:, 1], nb[:, 2]]
    assert (j >= 0).all()
    return i, k, j


def _monomials(d: np.ndarray) -> np.ndarray:
    """Linear and quadratic monomials of offsets ``d`` (n, 3) in units of l0: (n, 9)."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    return np.stack([x, y, z, x * x, y * y, z * z, x * y, y * z, x * z], axis=1)


def gradient_weights(lat, kind: str, blend: float = 0.0) -> tuple[np.ndarray, dict]:  # noqa: ANN001
    """``g_ik`` [1/m] per bond of :func:`bonds` for ``kind`` in ``lsq1``, ``lsq2``, ``blend``."""
    i, k, _ = bonds(lat)
    N = len(lat.node)
    d = lat.offsets[k].astype(np.float64)
    w = lat.wk[k]
    A = np.zeros((N, 3, 3))
    np.add.at(A, i, w[:, None, None] * d[:, :, None] * d[:, None, :])
    info = {}
    if kind == "blend":
        full = np.einsum(
            "k,ka,kb->ab", lat.wk, lat.offsets.astype(float), lat.offsets.astype(float)
        )
        A = A + blend * (full - A)
    Ainv = np.linalg.inv(A)
    g = np.einsum("nab,nb->na", Ainv[i], w[:, None] * d)
    if kind == "lsq2":
        p = _monomials(d)
        M = np.zeros((N, 9, 9))
        np.add.at(M, i, w[:, None, None] * p[:, :, None] * p[:, None, :])
        ev = np.linalg.eigvalsh(M)
        ok = ev[:, 0] > LSQ2_RANK_TOL * ev[:, -1]
        Minv = np.zeros_like(M)
        Minv[ok] = np.linalg.inv(M[ok])
        g2 = np.einsum("nab,nb->na", Minv[i][:, :3, :], w[:, None] * p)
        use = ok[i]
        g[use] = g2[use]
        info = {
            "lsq2_particles": int(ok.sum()),
            "lsq1_fallback": int((~ok).sum()),
            "changed": int(
                (
                    np.abs(g2 - np.einsum("nab,nb->na", Ainv[i], w[:, None] * d)).max(axis=1)[use]
                    > 1e-12
                ).sum()
            ),
        }
    return g / lat.model.l0, info


class LinearHMPS:
    """The linearised HMPS energy with per-bond gradient weights, matrix-free.

    ``U = sum_i V_i (mu eps:eps + lam/2 tr(eps)^2) + sum_i c V_i sum_k w_k |du_k - H1_i r0_k|^2 /
    2``,
    ``eps = sym H_i``, ``H_i = sum_k du_k (x) g_ik``, ``H1_i`` today's gradient (``U_art``'s), ``c =
    3
    E_art / S`` (docs/formulation.md §2, linearised)."""

    def __init__(self, lat, g: np.ndarray, E_art_ratio: float) -> None:  # noqa: ANN001
        self.lat = lat
        self.i, self.k, self.j = bonds(lat)
        N = len(lat.node)
        nb = len(self.i)
        self.N = N
        # D: bond differences du_k, (3 nb, 3 N)
        rows = np.arange(3 * nb)
        bi = np.repeat(self.i, 3) * 3 + np.tile(np.arange(3), nb)
        bj = np.repeat(self.j, 3) * 3 + np.tile(np.arange(3), nb)
        self.Dop = scipy.sparse.csr_matrix(
            (np.r_[np.ones(3 * nb), -np.ones(3 * nb)], (np.r_[rows, rows], np.r_[bj, bi])),
            shape=(3 * nb, 3 * N),
        )
        # per-bond sums onto particles
        self.gather = scipy.sparse.csr_matrix((np.ones(nb), (self.i, np.arange(nb))), shape=(N, nb))
        self.g = g
        self.g1 = gradient_weights(lat, "lsq1")[0]
        mat = lat.model.material
        self.lam, self.mu = mat.lam, mat.mu
        self.V = lat.volume
        self.c = 3.0 * E_art_ratio * mat.E / lat.S
        self.r0 = lat.r0[self.k]
        self.wart = self.c * self.V[self.i] * lat.wk[self.k]

    def _H(self, du: np.ndarray, g: np.ndarray) -> np.ndarray:
        return (self.gather @ (du[:, :, None] * g[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3)

    def _HT(self, P: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Adjoint of ``_H``: per-bond (nb, 3) from per-particle (N, 3, 3)."""
        return np.einsum("nab,nb->na", P[self.i], g)

    def matvec(self, u: np.ndarray) -> np.ndarray:
        """``K u`` for ``u`` of shape (3 N,) [N]."""
        du = (self.Dop @ u).reshape(-1, 3)
        H = self._H(du, self.g)
        eps = 0.5 * (H + H.transpose(0, 2, 1))
        tr = np.trace(eps, axis1=1, axis2=2)
        S = 2 * self.mu * eps + self.lam * tr[:, None, None] * np.eye(3)
        out = self._HT(self.V[:, None, None] * S, self.g)
        H1 = self._H(du, self.g1)
        rho = du - np.einsum("nab,nb->na", H1[self.i], self.r0)
        t = self.wart[:, None] * rho
        out = out + t
        # through H1: d rho / d du_m = - r0 (x) g1 ...: adjoint of (du -> H1 r0)
        P = (self.gather @ (t[:, :, None] * self.r0[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3)
        out = out - self._HT(P, self.g1)
        return (self.Dop.T @ out.reshape(-1)).reshape(-1)

    def particle_energy(self, u: np.ndarray) -> np.ndarray:
        """``V_i W_i`` (the material part, what today's shares split), (N,) [J]."""
        du = (self.Dop @ u).reshape(-1, 3)
        H = self._H(du, self.g)
        eps = 0.5 * (H + H.transpose(0, 2, 1))
        tr = np.trace(eps, axis1=1, axis2=2)
        return self.V * (self.mu * (eps * eps).sum(axis=(1, 2)) + 0.5 * self.lam * tr * tr)


def solve(m: VoxelModel, op: LinearHMPS) -> tuple[float, np.ndarray, dict]:
    """Static solve on the free components; returns ``C`` [J], the voxel shares [J] and info."""
    lat = op.lat
    fixed = m.effective_fixed[lat.node[:, 0], lat.node[:, 1], lat.node[:, 2]].reshape(-1)
    free = np.flatnonzero(~fixed)
    f = m.loads[lat.node[:, 0], lat.node[:, 1], lat.node[:, 2]].reshape(-1)

    def mv(x: np.ndarray) -> np.ndarray:
        full = np.zeros(3 * op.N)
        full[free] = x
        return op.matvec(full)[free]

    A = scipy.sparse.linalg.LinearOperator((free.size, free.size), matvec=mv, dtype=float)
    # preconditioner: AMG of the hexahedral stiffness of the same voxels, on the same unknowns
    dofs = dofs_of(m)
    Kf = assemble_free(m, dofs, element_stiffness(m.material.E, m.material.nu, m.l0))
    ml = amg_hierarchy(Kf, rigid_body_modes(m, dofs))
    # map particle components to the FEM's free numbering
    nshape = m.node_shape
    flat = np.ravel_multi_index(lat.node.T, nshape)
    pt = dofs.point_of[flat]
    fem_index = dofs.free_index[(3 * pt[:, None] + np.arange(3)).reshape(-1)][free]
    assert (fem_index >= 0).all() and len(np.unique(fem_index)) == free.size == Kf.shape[0]
    Mpre = ml.aspreconditioner(cycle="V")

    def pre(r: np.ndarray) -> np.ndarray:
        y = np.zeros(Kf.shape[0])
        y[fem_index] = r
        return Mpre @ y if not callable(Mpre) else Mpre(y)

    def pre_mv(r: np.ndarray) -> np.ndarray:
        y = np.zeros(Kf.shape[0])
        y[fem_index] = r
        return (Mpre @ y)[fem_index]

    P = scipy.sparse.linalg.LinearOperator(A.shape, matvec=pre_mv, dtype=float)
    its = [0]

    def cb(_x: np.ndarray) -> None:
        its[0] += 1

    t = time.perf_counter()
    x, status = scipy.sparse.linalg.cg(A, f[free], rtol=CG_RTOL, maxiter=5000, M=P, callback=cb)
    rel = float(np.linalg.norm(f[free] - mv(x)) / np.linalg.norm(f[free]))
    if status != 0 or rel > 10 * CG_RTOL:
        raise RuntimeError(f"CG did not converge: status {status}, relative residual {rel:.2e}")
    u = np.zeros(3 * op.N)
    u[free] = x
    C = float(f @ u)
    pe = op.particle_energy(u)
    per = pe / m.solid_per_node[lat.node[:, 0], lat.node[:, 1], lat.node[:, 2]]
    nodes = np.zeros(nshape)
    nodes[lat.node[:, 0], lat.node[:, 1], lat.node[:, 2]] = per
    nx, ny, nz = m.shape
    share = np.zeros(m.shape)
    for dx, dy, dz in CORNERS:
        share += nodes[dx : dx + nx, dy : dy + ny, dz : dz + nz]
    return (
        C,
        share * m.solid,
        {
            "cg_iterations": its[0],
            "cg_residual": rel,
            "solve_s": time.perf_counter() - t,
            "U": float(pe.sum()),
        },
    )


def check_against_backend(m: VoxelModel, lat, op: LinearHMPS, E_art: float, seed: int = 0) -> float:  # noqa: ANN001
    """Relative difference of ``op``'s ``K v`` from the backend's own tangent at u = 0 (lsq1)."""
    backend = HMPSBackend(E_art_ratio=E_art)
    dofs = dofs_of(m)
    entries = (dofs.grid_nodes[:, None] * 3 + np.arange(3)).reshape(-1)[dofs.free]
    mv = backend.tangent_operator(m, np.zeros(m.node_shape + (3,)), entries)
    rng = np.random.default_rng(seed)
    v = rng.standard_normal(entries.size) * m.l0 * 1e-3
    ref = mv(v)
    full = np.zeros(m.node_shape + (3,)).reshape(-1)
    full[entries] = v
    vp = full.reshape(m.node_shape + (3,))[lat.node[:, 0], lat.node[:, 1], lat.node[:, 2]].reshape(
        -1
    )
    mine = op.matvec(vp).reshape(-1, 3)
    back = np.zeros(m.node_shape + (3,))
    back[lat.node[:, 0], lat.node[:, 1], lat.node[:, 2]] = mine
    got = back.reshape(-1)[entries]
    return float(np.linalg.norm(got - ref) / np.linalg.norm(ref))


def min_condition(lat) -> float:  # noqa: ANN001
    """The smallest ``lambda_min / lambda_max`` of any particle's ``A_i``."""
    i, k, _ = bonds(lat)
    d = lat.offsets[k].astype(np.float64)
    A = np.zeros((len(lat.node), 3, 3))
    np.add.at(A, i, lat.wk[k][:, None, None] * d[:, :, None] * d[:, None, :])
    ev = np.linalg.eigvalsh(A)
    return float((ev[:, 0] / ev[:, 2]).min())


def run_case(name: str, earts: list[float], blends: list[float], work: Path) -> dict:
    m = case_model(name, work)
    arb = cached_arbiter(
        m,
        (1, 2, 3, 4) if name != "quarter-beam" else (1, 2, 4),
        work / f"arbiter-{name}-k{'-'.join(map(str, (1, 2, 3, 4)))}.npz",
    )
    lat = HMPSBackend().lattice(m)
    out = {
        "case": name,
        "arbiter_C": arb.compliance_inf,
        "min_A_ratio": min_condition(lat),
        "candidates": {},
    }
    print(
        f"\n## {name} ({m.shape}): arbiter C = {arb.compliance_inf:.6g} J; smallest A_i "
        f"eigenvalue ratio {out['min_A_ratio']:.3g} (guard 1e-8)",
        flush=True,
    )
    kinds = [("lsq1", 0.0), ("lsq2", 0.0)] + [("blend", b) for b in blends]
    rows = {}
    for e in earts:
        for kind, b in kinds:
            g, info = gradient_weights(lat, kind, b)
            op = LinearHMPS(lat, g, e)
            if kind == "lsq1":
                out[f"tangent_check E_art {e:g}"] = check_against_backend(m, lat, op, e)
                log.info(
                    "lsq1 against the backend's tangent: %.2e", out[f"tangent_check E_art {e:g}"]
                )
            C, share, sinfo = solve(m, op)
            label = f"{kind}{f' {b:g}' if kind == 'blend' else ''} E_art {e:g}"
            c = compare(m, share, arb.energy_inf)
            c |= {"compliance_ratio": C / arb.compliance_inf, "C": C} | info | sinfo
            rows[label] = c
            log.info(
                "%s: C/arb %.4f (%d CG, %.1f s) %s",
                label,
                c["compliance_ratio"],
                sinfo["cg_iterations"],
                sinfo["solve_s"],
                info,
            )
    out["candidates"] = rows
    print(
        "| candidate | C / arbiter | sensitivity / arbiter: median (IQR) | IQR / median | layer "
        "medians: range / median | Spearman | first removal Jaccard |"
    )
    print("|---|---|---|---|---|---|---|")
    for label, c in rows.items():
        print(
            f"| {label} | {c['compliance_ratio']:.4f} | {c['median']:.4f} "
            f"({c['iqr'][0]:.3f}-{c['iqr'][1]:.3f}) | {c['spread']:.4f} | {c['layer_tilt']:.4f} | "
            f"{c['spearman']:.4f} | {c['first_removal_jaccard']:.3f} |"
        )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cases", nargs="+")
    p.add_argument("--eart", type=float, nargs="+", default=[0.1])
    p.add_argument("--blend", type=float, nargs="*", default=[0.5])
    p.add_argument("--json", type=Path)
    p.add_argument("--work", type=Path)
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    work = a.work or Path(tempfile.mkdtemp(prefix="surface-"))
    res = {"machine": machine(), "cases": [run_case(c, a.eart, a.blend, work) for c in a.cases]}
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
