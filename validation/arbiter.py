"""The arbiter: refined voxel FEM of the same voxel geometry, and its extrapolation.

Each voxel of a model is split into ``k x k x k`` sub-cubes of edge ``h = l0 / k`` and the refined
model is solved by the linear FEM reference (:class:`fem_reference.LinearFEMBackend`, trilinear
hexahedra, geometric-multigrid CG in 3D).  What the coarse model's supports and loads mean on the
finer grid is our choice, made so that the refined models converge to one continuum problem:

* **Supports** (:func:`refine_supports`): a fine node is held in a component when every coarse
  node of the smallest coarse cell, face or edge that holds it is held in it.  A clamped face
  stays a clamped face, a clamped line a line, a clamped block a block, a held node a node.
* **Loads** (:func:`refine_loads`): a nodal load is a uniform traction over the node's tributary
  patch, the quarters next to it of the solid's boundary faces around it.  The patch's faces
  are the *loaded surface*: the boundary faces round the node whose four corners all carry a
  load; where there is none (a point load), the boundary faces normal to the load's largest
  component; where there is none of those either, every boundary face round the node.  The
  fine nodal loads are that traction's consistent loads on the fine faces.  A pad of
  pressure weights (1/2, 1, ..., 1, 1/2, :func:`voxel.problems.pad_weights`) is then the same
  uniform pressure at every ``k``, and a point load a pressure on the ``l0 x l0`` round its node
  (a true point load has no converged energy in 3D: ``u ~ 1/r``).

The arbiter's numbers for a model (:func:`arbiter`) are the compliance and the per-voxel strain
energies (each voxel's the sum over its sub-elements) at every ``k`` asked for, and their
Richardson extrapolation ``C(h) = C_inf + a h^p`` with the rate ``p`` observed on the compliance
of the three finest levels (per voxel with the same ``p``), where that rate is one a smooth
problem allows (:data:`RATE_RANGE`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from voxel import untrusted
from voxel.model import VoxelModel

from fem_reference import LinearFEMBackend

log = logging.getLogger(__name__)

#: The observed rates that the extrapolation accepts.  Trilinear hexahedra converge in energy at
#: ``h^2`` on smooth problems; the re-entrant edges of voxel geometry and the clamped faces' edges
#: slow it (measured on the 20 x 4 x 4 cantilever: 1.70 at h = 2, 1, 0.5 mm; 1.79-1.81 at k = 1-4).
#: Outside 0.5-3 the three levels are not
#: in the asymptotic range (or the differences are round-off) and the finest level is reported
#: unextrapolated.
RATE_RANGE = (0.5, 3.0)


def _split_axis(n_nodes: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For the ``k (n_nodes - 1) + 1`` fine nodes of an axis: the coarse node below (``lo``), the
    one above (``hi``, the same where the fine node lies on a coarse node) and the fraction."""
    j = np.arange(k * (n_nodes - 1) + 1)
    lo = j // k
    frac = (j % k) / k
    hi = np.where(j % k == 0, lo, lo + 1)
    return lo, hi, frac


def refine_supports(fixed: np.ndarray, k: int) -> np.ndarray:
    """The supports of a model refined ``k`` times (module docstring).

    Parameters
    ----------
    fixed : ndarray of bool, shape (nx+1, ny+1, nz+1, 3)
        The coarse model's held components.
    k : int
        Sub-cubes per voxel edge, >= 1.

    Returns
    -------
    ndarray of bool, shape (k nx + 1, k ny + 1, k nz + 1, 3)
    """
    ax = [_split_axis(n, k) for n in fixed.shape[:3]]
    out = np.ones(tuple(len(a[0]) for a in ax) + (3,), dtype=bool)
    for ix in (ax[0][0], ax[0][1]):
        for iy in (ax[1][0], ax[1][1]):
            for iz in (ax[2][0], ax[2][1]):
                out &= fixed[np.ix_(ix, iy, iz)]
    return out


def _quarter_weights(k: int) -> np.ndarray:
    """``w[j] = int_0^{k/2} hat_j(x) dx`` (fine units) for the fine nodes ``j = 0..k`` of a coarse
    edge: the 1D consistent-load weights of a unit traction on the half of the edge next to its
    node 0.  They sum to ``k / 2``; for odd ``k`` the middle fine interval is cut in two."""
    w = np.zeros(k + 1)
    s_end = k / 2.0
    for i in range(k):  # fine interval [i, i + 1], hats i (1 - t) and i + 1 (t)
        s = min(max(s_end - i, 0.0), 1.0)  # covered length of the interval, from its start
        w[i] += s - s * s / 2.0
        w[i + 1] += s * s / 2.0
    return w


def boundary_faces(solid: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """The solid's boundary faces normal to each axis: per axis ``a``, a bool array over the face
    grid (``nx+1`` along ``a``, the voxel counts along the others) that is True where exactly one of
    the two voxels the face separates is solid (the box's outside is void)."""
    out = []
    for a in range(3):
        pad = [(0, 0)] * 3
        pad[a] = (1, 1)
        s = np.pad(solid, pad)
        lo = np.take(s, np.arange(s.shape[a] - 1), axis=a)
        hi = np.take(s, np.arange(1, s.shape[a]), axis=a)
        out.append((a, lo != hi))
    return out


def refine_loads(model: VoxelModel, k: int) -> np.ndarray:
    """The nodal loads of ``model`` refined ``k`` times (module docstring: each nodal load a uniform
    traction over its tributary patch of the loaded surface).

    Returns
    -------
    ndarray of float64, shape (k nx + 1, k ny + 1, k nz + 1, 3)
        Fine nodal loads [N]; their sum over any coarse node's patch is that node's load.

    Raises
    ------
    ValueError
        A loaded node with no boundary face round it (inside the solid): its load has no
        surface to act on.
    """
    f = model.loads
    loaded = np.any(f != 0.0, axis=-1)
    faces = boundary_faces(model.solid)
    nshape = model.node_shape
    fine = np.zeros(tuple(k * (n - 1) + 1 for n in nshape) + (3,))
    w = _quarter_weights(k)
    h = model.l0 / k
    for node in np.argwhere(loaded):
        n = tuple(int(i) for i in node)
        load = f[n]
        # candidate faces: (axis, face index) of boundary faces with n as a corner
        cand = []
        for a, bf in faces:
            b, c = [d for d in range(3) if d != a]
            for db in (-1, 0):
                for dc in (-1, 0):
                    idx = [0, 0, 0]
                    idx[a], idx[b], idx[c] = n[a], n[b] + db, n[c] + dc
                    if 0 <= idx[b] < bf.shape[b] and 0 <= idx[c] < bf.shape[c] and bf[tuple(idx)]:
                        corners = []
                        for eb in (0, 1):
                            for ec in (0, 1):
                                q = list(idx)
                                q[b] += eb
                                q[c] += ec
                                corners.append(tuple(q))
                        cand.append((a, b, c, tuple(idx), all(loaded[q] for q in corners)))
        if not cand:
            raise ValueError(
                f"the load on node {n} acts inside the solid (no boundary face round it): it has "
                "no surface to act on"
            )
        chosen = [x for x in cand if x[4]]
        if not chosen:
            main = int(np.argmax(np.abs(load)))
            chosen = [x for x in cand if x[0] == main] or cand
        t = load / (len(chosen) * (model.l0 / 2.0) ** 2)  # traction [Pa] over the patch
        for a, b, c, idx, _ in chosen:
            # the face's fine nodes, ordered away from n along b and c
            sb = 1 if idx[b] == n[b] else -1
            sc = 1 if idx[c] == n[c] else -1
            jb = k * n[b] + sb * np.arange(k + 1)
            jc = k * n[c] + sc * np.arange(k + 1)
            wgt = np.outer(w, w) * h * h  # (k+1, k+1) [m^2]
            sel = [None, None, None]
            sel[a] = np.array([k * n[a]])
            sel[b], sel[c] = jb, jc
            # wgt is symmetric: b, c in either order
            fine[np.ix_(sel[0], sel[1], sel[2])] += np.expand_dims(wgt, a)[..., None] * t
    return fine


def refine_model(model: VoxelModel, k: int) -> VoxelModel:
    """``model`` with each voxel split into ``k^3`` sub-cubes of edge ``l0 / k`` (module docstring).

    Parameters
    ----------
    model : VoxelModel
    k : int
        Sub-cubes per voxel edge, >= 1 (1 returns ``model``).

    Returns
    -------
    VoxelModel
        Shape ``(k nx, k ny, k nz)``, the same material and symmetry planes.  At ``k = 1`` the
        model itself with its loads as their tributary pressures' consistent loads, so that
        every level solves the same problem (a pressure pad is unchanged; equal nodal loads on a
        face, a line load or a point load are not: compare a backend's own model with the
        arbiter knowing that its loads are the nodal ones).
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    # the same voxels, the loads as the tributary pressures' consistent loads (a pad: unchanged)
    if k == 1:
        return model.replace(loads=refine_loads(model, 1), name=f"{model.name} (tributary loads)")
    rep = lambda a: np.repeat(np.repeat(np.repeat(a, k, 0), k, 1), k, 2)  # noqa: E731
    return VoxelModel(
        solid=rep(model.solid),
        kind=rep(model.kind),
        l0=model.l0 / k,
        material=model.material,
        fixed=refine_supports(model.fixed, k),
        loads=refine_loads(model, k),
        symmetry=model.symmetry,
        name=f"{model.name} refined x{k}",
    )


def coarsen_energies(fine: np.ndarray, k: int) -> np.ndarray:
    """Per-voxel sums of sub-element energies: shape ``(k nx, k ny, k nz)`` to ``(nx, ny, nz)``."""
    nx, ny, nz = (s // k for s in fine.shape)
    return fine.reshape(nx, k, ny, k, nz, k).sum(axis=(1, 3, 5))


def observed_rate(h: np.ndarray, c: np.ndarray) -> float:
    """The rate ``p`` of ``c(h) = c_inf + a h^p`` through three points (``h`` decreasing), by
    bisection on ``(c0 - c1) / (c1 - c2) = (h0^p - h1^p) / (h1^p - h2^p)``; NaN where the
    differences change sign (not monotone: no such ``p``)."""
    d1, d2 = c[0] - c[1], c[1] - c[2]
    if d1 == 0.0 or d2 == 0.0 or np.sign(d1) != np.sign(d2):
        return float("nan")
    target = d1 / d2
    g = lambda p: (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) - target  # noqa: E731  (increasing in p)
    lo, hi = 1e-3, 12.0
    if g(lo) > 0.0 or g(hi) < 0.0:
        return float("nan")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if g(mid) < 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass
class Arbiter:
    """The refined-FEM numbers of one model (:func:`arbiter`).

    Attributes
    ----------
    ks : tuple of int
        The refinements solved, increasing.
    compliance : dict
        ``k -> f . u`` [J] of the refined model.
    energy : dict
        ``k -> (nx, ny, nz)`` per-voxel strain energies [J].
    rate : float
        The observed rate on the three finest levels (NaN if fewer, or not monotone).
    compliance_inf, energy_inf
        The extrapolation where ``rate`` lies in :data:`RATE_RANGE`, else the finest level's.
    extrapolated : bool
    seconds : dict
        ``k -> wall [s]`` of each solve.
    dofs : dict
        ``k -> free DOFs``.
    """

    ks: tuple[int, ...]
    compliance: dict[int, float]
    energy: dict[int, np.ndarray]
    rate: float
    compliance_inf: float
    energy_inf: np.ndarray
    extrapolated: bool
    seconds: dict[int, float] = field(default_factory=dict)
    dofs: dict[int, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """The scalars (for results.json)."""
        return {
            "ks": list(self.ks),
            "compliance": {str(k): v for k, v in self.compliance.items()},
            "rate": self.rate,
            "compliance_inf": self.compliance_inf,
            "extrapolated": self.extrapolated,
            "seconds": {str(k): v for k, v in self.seconds.items()},
            "dofs": {str(k): v for k, v in self.dofs.items()},
        }


#: Bumped when the arbiter's rules change (2: the k = 1 level on the tributary loads too).
CACHE_VERSION = 2


def cached_arbiter(m: VoxelModel, ks: tuple[int, ...], path: Path) -> Arbiter:
    """:func:`arbiter`, saved to ``path`` and read back from it for the same model (its shape,
    material, solid, supports and loads hashed, with ``ks`` and :data:`CACHE_VERSION`): a
    full-scale design's levels take many minutes, so a study resumed (or one whose arbiter was
    computed ahead, beside it) does not solve them again."""
    meta = f"{m.shape} {m.l0!r} {m.material.E!r} {m.material.nu!r} {ks} {CACHE_VERSION}".encode()
    key = hashlib.sha1(meta + m.solid.tobytes() + m.fixed.tobytes() + m.loads.tobytes()).hexdigest()
    z = None
    if path.exists():
        try:
            z = untrusted.read_npz(
                path,
                "cache of the arbiter",
                {"key": untrusted.Member("U", ndim=0), "meta": untrusted.Member("U", ndim=0)},
                other=untrusted.Member("f", finite=False),
            )
        except untrusted.FileRefused as exc:
            log.warning("%s; its levels are solved again", exc)
    if z is not None and str(z["key"]) == key:
        try:
            meta = untrusted.loads_json(
                str(z["meta"]), path, "cache of the arbiter", allow_nan=True
            )
            return Arbiter(
                ks=tuple(meta["ks"]),
                compliance={int(k): v for k, v in meta["compliance"].items()},
                energy={int(k): z[f"energy{k}"] for k in meta["ks"]},
                rate=meta["rate"],
                compliance_inf=meta["compliance_inf"],
                energy_inf=z["energy_inf"],
                extrapolated=meta["extrapolated"],
                seconds={int(k): v for k, v in meta["seconds"].items()},
                dofs={int(k): v for k, v in meta["dofs"].items()},
            )
        except (
            KeyError,
            TypeError,
            ValueError,
            AttributeError,
        ) as exc:  # a cache of the right key but not of this layout
            log.warning(
                "%s: not a cache of the arbiter (%s); its levels are solved again", path, exc
            )
    a = arbiter(m, ks)
    np.savez(
        path,
        key=key,
        meta=json.dumps(a.as_dict()),
        energy_inf=a.energy_inf,
        **{f"energy{k}": a.energy[k] for k in a.ks},
    )
    return a


#: Below this solid fraction of its box a design's levels are solved by AMG-CG directly (see
#: :func:`arbiter`; the Newton multigrid's own crossover, ``hmps.preconditioning.GMG_MIN_FILL_3D``,
#: is 0.2 too).
AMG_BELOW_FILL = 0.2


def arbiter(model: VoxelModel, ks: tuple[int, ...] = (1, 2, 4), cg_rtol: float = 1e-10) -> Arbiter:
    """Solve ``model`` refined ``k`` times for each ``k`` and extrapolate (module docstring).

    Parameters
    ----------
    model : VoxelModel
    ks : tuple of int
        Increasing refinements; three or more give an observed rate and the extrapolation.
    cg_rtol : float
        The CG tolerance of each solve: 1e-10, two decades under the default, so that the
        differences between levels (1e-3 to 1e-2 of C) are not the solver's.

    Returns
    -------
    Arbiter
    """
    ks = tuple(sorted(int(k) for k in ks))
    # a thin 3D design: AMG-CG at once (the voxel multigrid works on the whole box and gave up
    # after its 300 iterations on the full block's 5 % designs: 9 of the 11 min of a k = 3 level,
    # before the AMG that then converged; benchmarks/RESULTS.md, "The designs at full scale");
    # a denser one: the backend's choice
    thin = model.solid_count < AMG_BELOW_FILL * model.n_voxels
    backend = LinearFEMBackend(
        cg_rtol=cg_rtol, linear_solver="amg" if thin and min(model.shape) > 2 else "auto"
    )
    C: dict[int, float] = {}
    E: dict[int, np.ndarray] = {}
    secs: dict[int, float] = {}
    dofs: dict[int, int] = {}
    for k in ks:
        t = time.perf_counter()
        r = backend.solve(refine_model(model, k))
        if not r.converged:
            raise RuntimeError(
                f"arbiter {model.name}: the k = {k} solve did not converge (CG rtol {cg_rtol:g}); "
                "its level cannot be extrapolated"
            )
        C[k], E[k] = r.compliance, coarsen_energies(r.element_energy, k)
        secs[k], dofs[k] = time.perf_counter() - t, int(r.info.get("dofs", 0))
        log.info(
            "arbiter %s: k = %d, %d DOFs, C = %.10g J (%.1f s)",
            model.name,
            k,
            dofs[k],
            C[k],
            secs[k],
        )
    rate = float("nan")
    if len(ks) >= 3:
        h = np.array([model.l0 / k for k in ks[-3:]])
        rate = observed_rate(h, np.array([C[k] for k in ks[-3:]]))
    ok = RATE_RANGE[0] <= rate <= RATE_RANGE[1]
    if ok:
        k1, k2 = ks[-2], ks[-1]
        r = (k2 / k1) ** rate  # the error ratio of the two finest levels
        C_inf = C[k2] + (C[k2] - C[k1]) / (r - 1.0)
        E_inf = E[k2] + (E[k2] - E[k1]) / (r - 1.0)
    else:
        C_inf, E_inf = C[ks[-1]], E[ks[-1]]
        if len(ks) >= 3:
            log.warning(
                "arbiter %s: observed rate %.3g outside %s: the finest level is reported, not "
                "extrapolated",
                model.name,
                rate,
                RATE_RANGE,
            )
    return Arbiter(
        ks=ks,
        compliance=C,
        energy=E,
        rate=rate,
        compliance_inf=float(C_inf),
        energy_inf=E_inf,
        extrapolated=bool(ok),
        seconds=secs,
        dofs=dofs,
    )
