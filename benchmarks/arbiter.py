"""Each backend's compliance and IESO sensitivity against the refined-FEM arbiter (issue 25).

Run by hand, not in CI:

    python benchmarks/arbiter.py CASE [CASE ...] [--ks 1 2 4] [--eart 0.1 0.15 0.2] [--json
    OUT.json]

Cases: ``cantilever`` (20 x 4 x 4 beyond a 2-voxel clamp), ``quarter-beam`` (the clamped beam at
scale 0.25), ``block-half`` (the corner block at half scale, the full domain), ``block-half-mid``
(the same at 30 % volume: the fem-linear IESO design, V_r 0.3, lambda 0.05, r_b 3, made here).

For each case the arbiter (:func:`validation.arbiter.arbiter`: the same voxel geometry with
``k^3`` hexahedra per voxel, extrapolated) gives the compliance and the per-voxel energies, and
each candidate is measured against it:

* ``fem-linear``: hexahedra at h = l0 on the model's own nodal loads;
* ``hmps``: the HMPS energy's voxel shares (what the optimiser uses today), at each ``--eart``;
* ``hmps-hex8``: the same HMPS displacements, the energy of each voxel from its own 8 particles
  (``1/2 u_e^T K_e u_e``, the trilinear element on the particles' displacements);
* ``hmps+art``: the voxel shares of the particles' whole energy, ``V_i W_i + U_art,i`` (today's
  shares leave the oscillation-suppression energy out);
* ``hmps-removal`` (``--removal``): the exact frozen-displacement removal energy on the HMPS
  energy (:func:`hmps.removal.removal_energies` through the ``sensitivity = "removal"`` option;
  until
  2026-12-17 this benchmark recomputed it by two lattices per mirror orbit in a window, 5 min on
  the half block, which the kernel reproduces to 4e-15);

and prints the compliance ratio, the ratio of the filtered, symmetrised sensitivities (what
IESO ranks, r_b 3) over the solid design voxels (median and IQR, overall and by layer of the
height axis: a ratio that is the same everywhere does not change the ranking, so the IQR over
the median and the range of the layers' medians over the median are what moves designs) and
their rank correlation with the arbiter's (Spearman), and the overlap of the first IESO removal
set (5 %) with the arbiter's.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import machine
from scipy.stats import spearmanr

from voxel import io
from voxel.config import load_text
from voxel.model import CORNERS, DESIGN, FIXED_SOLID, VoxelModel
from voxel.problems import cantilever

from hmps import HMPSBackend

from fem_reference import LinearFEMBackend
from fem_reference.assembly import element_stiffness
from fem_reference.linear import element_energies

from optimize import rules
from optimize.driver import run_in_folder

from validation.arbiter import cached_arbiter
from validation.topology import ieso_config

#: The IESO filter radius of every study (voxels) and the first removal's share (the paper's
#: lambda).
R_B, RATE = 3.0, 0.05


def case_model(name: str, work: Path) -> VoxelModel:
    """The model of a case (``block-half-mid`` runs its fem-linear IESO into ``work``)."""
    if name == "cantilever":
        return cantilever()
    if name == "quarter-beam":
        return load_text(
            '[model]\nproblem = "clamped_beam"\nscale = 0.25\n', "<quarter beam>"
        ).build_model()
    if name in ("block-half", "block-half-mid"):
        # the paper's settings (the arbiter table's mid-run design)
        cfg = ieso_config("corner_block", 0.5, 0.3, RATE, 0, "fem-linear", extra="")
        m = cfg.build_model()
        if name == "block-half":
            return m
        run = run_in_folder(cfg, work / "block-half-mid", resume=True)
        return m.with_solid(io.load_design(run.run / "best.npz").solid | (m.kind == FIXED_SOLID))
    raise SystemExit(
        f"unknown case {name!r}; known: cantilever, quarter-beam, block-half, block-half-mid"
    )


def height_axis(m: VoxelModel) -> int:
    """The axis the load acts along (the layers of the table)."""
    return int(np.argmax(np.abs(m.loads.reshape(-1, 3)).sum(axis=0)))


def compare(m: VoxelModel, energy: np.ndarray, ref: np.ndarray) -> dict:
    """How one candidate's element energies rank against the arbiter's (module docstring)."""
    live = m.solid & (m.kind == DESIGN)
    a = rules.sensitivity(energy, R_B, m.symmetry)
    b = rules.sensitivity(ref, R_B, m.symmetry)
    ratio = a[live] / b[live]
    ax = height_axis(m)
    layers = {}
    for j in range(m.shape[ax]):
        sel = np.take(live, j, axis=ax)
        if sel.any():
            r = np.take(a, j, axis=ax)[sel] / np.take(b, j, axis=ax)[sel]
            layers[j] = [
                float(np.median(r)),
                float(np.percentile(r, 25)),
                float(np.percentile(r, 75)),
            ]
    orbits = rules.orbit_labels(m.shape, m.symmetry)
    n_rm = max(1, int(RATE * live.sum()))
    gone = [live & ~rules.remove_lowest(s, m.solid, m.kind, n_rm, orbits)[0] for s in (a, b)]
    jac = np.count_nonzero(gone[0] & gone[1]) / max(1, np.count_nonzero(gone[0] | gone[1]))
    med = [v[0] for v in layers.values()]
    return {
        "median": float(np.median(ratio)),
        "spread": float((np.percentile(ratio, 75) - np.percentile(ratio, 25)) / np.median(ratio)),
        "layer_tilt": float((max(med) - min(med)) / np.median(ratio)),
        "iqr": [float(np.percentile(ratio, 25)), float(np.percentile(ratio, 75))],
        "spearman": float(spearmanr(a[live], b[live]).statistic),
        "first_removal_jaccard": float(jac),
        "layers": layers,
        "axis": ax,
    }


def hmps_full_shares(m: VoxelModel, u: np.ndarray, backend: HMPSBackend) -> np.ndarray:
    """Each voxel's share of its 8 particles' whole HMPS energy, ``V_i W_i + U_art,i`` (today's
    sensitivity shares ``V_i W_i`` only) [J], shape (nx, ny, nz)."""
    lat = backend.lattice(m)
    arr = backend.state(lat, 0.0)
    arr.set_particle_u(lat, lat.node_field_to_particles(u))
    backend.stress(lat, arr, True)
    per = (lat.volume * arr.W + arr.Uart) / lat.node_field_to_particles(m.solid_per_node).astype(
        np.float64
    )
    nodes = lat.particles_to_node_field(per)
    nx, ny, nz = m.shape
    out = np.zeros(m.shape)
    for dx, dy, dz in CORNERS:
        out += nodes[dx : dx + nx, dy : dy + ny, dz : dz + nz]
    return out * m.solid


def run_case(
    name: str, ks: tuple[int, ...], earts: list[float], work: Path, removal: bool = False
) -> dict:
    m = case_model(name, work)
    t = time.perf_counter()
    arb = cached_arbiter(m, ks, work / f"arbiter-{name}-k{'-'.join(map(str, ks))}.npz")
    out = {
        "case": name,
        "shape": list(m.shape),
        "solid": int(m.solid_count),
        "arbiter": arb.as_dict(),
        "candidates": {},
    }
    print(
        f"\n## {name} ({m.shape[0]} x {m.shape[1]} x {m.shape[2]}, {m.solid_count} solid): "
        f"arbiter C = {arb.compliance_inf:.6g} J "
        f"(rate {arb.rate:.2f}, extrapolated {arb.extrapolated}; by k: "
        + ", ".join(f"{k}: {c:.6g}" for k, c in arb.compliance.items())
        + f"; {time.perf_counter() - t:.0f} s)",
        flush=True,
    )
    # h = l0 on the model's own nodal loads (the arbiter's k = 1 takes their tributary pressures)
    fem = LinearFEMBackend(cg_rtol=1e-10).solve(m)
    cands = {"fem-linear": (fem.compliance, fem.element_energy)}
    Ke = element_stiffness(m.material.E, m.material.nu, m.l0)
    for e in earts:
        t = time.perf_counter()
        r = HMPSBackend(E_art_ratio=e, tol=1e-8).solve(m)
        log.info("hmps E_art %g: %.1f s", e, time.perf_counter() - t)
        cands[f"hmps E_art {e:g}"] = (r.compliance, r.element_energy)
        cands[f"hmps-hex8 E_art {e:g}"] = (r.compliance, element_energies(m, r.u, Ke))
        cands[f"hmps+art E_art {e:g}"] = (
            r.compliance,
            hmps_full_shares(m, r.u, HMPSBackend(E_art_ratio=e)),
        )
        if removal:
            t = time.perf_counter()
            cands[f"hmps-removal E_art {e:g}"] = (
                r.compliance,
                HMPSBackend(E_art_ratio=e, sensitivity="removal").design_energies(m, r),
            )
            log.info("hmps removal energies, E_art %g: %.1f s", e, time.perf_counter() - t)
    print(
        "| candidate | C / arbiter | sensitivity / arbiter: median (IQR) | IQR / median | layer "
        "medians: range / median | Spearman | first removal Jaccard |"
    )
    print("|---|---|---|---|---|---|---|")
    for label, (C, energy) in cands.items():
        c = compare(m, energy, arb.energy_inf)
        c["compliance_ratio"] = C / arb.compliance_inf
        out["candidates"][label] = c
        print(
            f"| {label} | {c['compliance_ratio']:.4f} | {c['median']:.4f} "
            f"({c['iqr'][0]:.3f}-{c['iqr'][1]:.3f}) | {c['spread']:.4f} | {c['layer_tilt']:.4f} | "
            f"{c['spearman']:.4f} | {c['first_removal_jaccard']:.3f} |"
        )
    ax = "xyz"[next(iter(out["candidates"].values()))["axis"]]
    print(f"\nby layer ({ax}), median sensitivity ratio:")
    labels = list(out["candidates"])
    print("| " + ax + " | " + " | ".join(labels) + " |")
    print("|---" * (len(labels) + 1) + "|")
    for j in next(iter(out["candidates"].values()))["layers"]:
        print(
            f"| {j} | "
            + " | ".join(f"{out['candidates'][lb]['layers'][j][0]:.4f}" for lb in labels)
            + " |"
        )
    return out


log = logging.getLogger("benchmarks.arbiter")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cases", nargs="+")
    p.add_argument("--ks", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--eart", type=float, nargs="+", default=[0.1])
    p.add_argument("--json", type=Path)
    p.add_argument(
        "--removal", action="store_true", help="also the HMPS frozen-displacement removal energies"
    )
    p.add_argument(
        "--work",
        type=Path,
        help="where block-half-mid's IESO run goes (default: a temporary folder)",
    )
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    work = a.work or Path(tempfile.mkdtemp(prefix="arbiter-"))
    res = {
        "machine": machine(),
        "cases": [run_case(c, tuple(a.ks), a.eart, work, a.removal) for c in a.cases],
    }
    import resource

    res["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB
    print(f"\npeak memory {res['peak_rss_gib']:.2f} GiB")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
