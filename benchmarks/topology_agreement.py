"""Why the hmps and fem-linear designs of the 3D corner block differ (docs/validation/README.md,
finding 2).

Run by hand, not in CI:

    python benchmarks/topology_agreement.py sensitivity corner_block 1.0 [DESIGN.npz]
    python benchmarks/topology_agreement.py ieso 0.5 OUT --noise 0.05 --seeds 1 2 --eart 0.1 0.15
    0.2 [--volume 0.05]

``sensitivity`` solves one design (default: the full domain) with both backends and compares
their IESO sensitivities (filtered, symmetrised element energies): rank correlation, the
HMPS/FEM ratio by height, and the overlap of the first removal (and CA addition) sets.
``ieso`` runs the small-deformation CA-IESO of the corner block (V_r ``--volume``, 5 %, r_b 3, 20 CA
steps, as in the topology study) with fem-linear, with fem-linear whose element energies carry
seeded log-normal noise of relative size ``--noise``, and with hmps at each ``--eart``; it
prints every design's FEM compliance and its IoU with the plain fem-linear design.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from voxel import io
from voxel.config import Config
from voxel.model import DESIGN
from voxel.response import Response

from fem_reference import LinearFEMBackend

from optimize import driver, rules
from optimize import runfolder as rf
from optimize.registry import backend_from_config

from validation.topology import CASES, design_iou, ieso_config

#: The full-scale corner-block case of the topology study: (V_r, rate, CA-IESO steps).
_, _, VOLUME, RATE, STEPS = CASES["full-3d"][0]


def _config(
    problem: str,
    scale: float,
    backend: str = "hmps",
    solver_tables: str = "",
    volume: float = VOLUME,
) -> Config:
    """The topology study's settings for ``problem`` at ``scale``."""
    # the paper's settings, as its committed table
    return ieso_config(problem, scale, volume, RATE, STEPS, backend, solver_tables, extra="")


def sensitivity(problem: str, scale: float, design: str | None) -> None:
    """Print how the two backends' IESO sensitivities of one design (npz; None: the full domain)
    agree."""
    cfg = _config(problem, scale)
    m = cfg.build_model()
    if design:
        m = m.with_solid(io.load_design(design).solid | (m.kind == rules.FIXED_SOLID))
    orbits = rules.orbit_labels(m.shape, m.symmetry)
    alpha = {}
    for name in ("hmps", "fem-linear"):
        t = time.perf_counter()
        r = backend_from_config(cfg, name).solve(m, load_factor=1.0)
        alpha[name] = rules.sensitivity(r.element_energy, cfg.optimizer.filter_radius, m.symmetry)
        print(
            f"{name}: C = {r.compliance:.6g} J, converged {r.converged}, "
            f"{time.perf_counter() - t:.0f} s"
        )
    live = m.solid & (m.kind == DESIGN)
    h, f = alpha["hmps"], alpha["fem-linear"]
    ratio = h[live] / f[live]
    print(
        f"filtered sensitivities: Spearman {spearmanr(h[live], f[live]).statistic:.4f}; hmps/fem "
        f"median {np.median(ratio):.4f}, IQR "
        f"{np.percentile(ratio, 25):.3f}-{np.percentile(ratio, 75):.3f}"
    )
    for y in range(0, m.shape[1], max(1, m.shape[1] // 10)):
        layer = live[:, y, :]
        if layer.any():
            print(
                f"  layer y = {y}: hmps/fem median "
                f"{np.median(h[:, y, :][layer] / f[:, y, :][layer]):.4f}"
            )
    n_design = m.design_count
    n_target = int(np.ceil(cfg.optimizer.volume_ratio * n_design - 1e-9))  # as CAIESO.n_target
    n_rm = rules.removal_count(
        int(live.sum()), n_target, cfg.optimizer.removal_rate, cfg.optimizer.removal_mode, n_design
    )
    if n_rm > 0:
        gone = {
            k: m.solid & ~rules.remove_lowest(a, m.solid, m.kind, n_rm, orbits)[0]
            for k, a in alpha.items()
        }
        a, b = gone["hmps"], gone["fem-linear"]
        print(
            f"removal of {n_rm}: Jaccard {np.count_nonzero(a & b) / np.count_nonzero(a | b):.4f}; "
            f"hmps/fem at the removed voxels {np.median(h[b] / f[b]):.4f}"
        )
    n_add = int(np.ceil(cfg.optimizer.ca_rate * n_target))  # as CAIESO._update
    added = {
        k: rules.add_highest(a, m.solid, m.kind, n_add, orbits)[0] & ~m.solid
        for k, a in alpha.items()
    }
    a, b = added["hmps"], added["fem-linear"]
    if (a | b).any():
        print(
            f"CA addition of {n_add}: Jaccard "
            f"{np.count_nonzero(a & b) / np.count_nonzero(a | b):.4f}"
        )


@dataclasses.dataclass
class NoisyEnergies:
    """A backend whose element energies carry seeded log-normal noise (relative size ``sigma``)."""

    inner: object
    sigma: float
    seed: int

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.name = f"{self.inner.name}+noise"

    def solve(self, model, load_factor: float = 1.0, initial: Response | None = None) -> Response:  # noqa: ANN001
        r = self.inner.solve(model, load_factor=load_factor, initial=initial)
        return dataclasses.replace(
            r,
            element_energy=r.element_energy
            * np.exp(self.sigma * self.rng.standard_normal(r.element_energy.shape)),
        )


def ieso(
    scale: float, out: Path, noise: float, seeds: list[int], earts: list[float], volume: float
) -> None:
    """Run the corner block's CA-IESO at ``scale`` into ``out/run*`` and print each design's FEM
    compliance [J] and IoU with fem-linear's."""
    runs = {"fem-linear": (_config("corner_block", scale, "fem-linear", volume=volume), None)}
    for s in seeds:
        runs[f"fem-linear, noise {noise:g} seed {s}"] = (runs["fem-linear"][0], s)
    for e in earts:
        runs[f"hmps, E_art {e:g} E"] = (
            _config("corner_block", scale, "hmps", f"[solver.hmps]\nE_art_ratio = {e}\n", volume),
            None,
        )
    designs = {}
    for i, (label, (cfg, seed)) in enumerate(runs.items()):
        backend = backend_from_config(cfg)
        if seed is not None:
            backend = NoisyEnergies(backend, noise, seed)
        folder = out / f"run{i}"
        rf.prepare(folder, True)
        t = time.perf_counter()
        opt = driver.CAIESO(cfg, backend, folder)
        opt.start(["benchmarks/topology_agreement.py", label])
        opt.run_to_end()
        designs[label] = (
            io.load_design(folder / "best.npz").solid if (folder / "best.npz").exists() else None
        )
        print(f"{label}: {time.perf_counter() - t:.0f} s, best {opt.best}", flush=True)
    m = runs["fem-linear"][0].build_model()
    design = m.kind == DESIGN
    if designs["fem-linear"] is None:
        print(
            "fem-linear reached no design at the target: nothing to compare with (a larger "
            "--volume?)"
        )
        return
    ref = designs["fem-linear"] & design
    fem = LinearFEMBackend()
    for label, s in designs.items():
        if s is None:
            print(f"{label}: no design at the target")
            continue
        iou, top = design_iou(s & design, ref)
        print(
            f"{label}: FEM compliance {fem.solve(m.with_solid(s)).compliance:.6g} J, IoU with "
            f"fem-linear {iou:.3f} (top view {top:.3f})"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("sensitivity")
    s.add_argument("problem")
    s.add_argument("scale", type=float)
    s.add_argument("design", nargs="?")
    r = sub.add_parser("ieso")
    r.add_argument("scale", type=float)
    r.add_argument("out", type=Path)
    r.add_argument("--noise", type=float, default=0.05)
    r.add_argument("--seeds", type=int, nargs="*", default=[1, 2])
    r.add_argument("--eart", type=float, nargs="*", default=[0.1])
    r.add_argument(
        "--volume",
        type=float,
        default=VOLUME,
        help=f"target volume ratio ({VOLUME:g} as in the topology study; 0.1 below half scale)",
    )
    a = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if a.cmd == "sensitivity":
        sensitivity(a.problem, a.scale, a.design)
    else:
        ieso(a.scale, a.out, a.noise, a.seeds, a.eart, a.volume)


if __name__ == "__main__":
    main()
