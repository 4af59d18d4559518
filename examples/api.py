"""The workbench from Python, without a TOML file: the MBB half-beam built in code, analysed
with both backends, designed by CA-IESO into a run folder, certified, and its history plotted.

    python examples/api.py [OUT_DIR]

(tests/test_api.py runs it in CI.)  Every name used here is documented: ``help(Box)``,
``help(optimize.api)``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from voxel.box import Box
from voxel.config import from_tables

from optimize import api


def mbb(nx: int = 40, ny: int = 12) -> Box:
    """The MBB half-beam, ``nx`` x ``ny`` voxels of 1 mm, one thick (a plane model)."""
    # 1 N at the top of the symmetry plane
    return (
        Box(shape=(nx, ny, 1), l0=1e-3, name="MBB half-beam")
        .support(face="-x", fix="x")  # the symmetry plane
        .support(nodes=[[nx, nx], [0, 0], [0, 1]], fix="y")  # the roller: one line of nodes
        .support(face="-z", fix="z")
        .support(face="+z", fix="z")  # plane model
        .load(nodes=[[0, 0], [ny, ny], [0, 1]], force=(0.0, -1.0, 0.0))
    )


def main(out: Path) -> int:
    # the configuration: the same tables as a TOML file, as dicts (errors name the key at fault);
    # stability "off": CA-IESO designs on the HMPS energy without judging every design on its
    # loading path (at 1 N nothing buckles); the certificate below checks the result
    config = from_tables(
        mbb(),
        optimizer={
            "volume_ratio": 0.5,
            "removal_rate": 0.04,
            "filter_radius": 2.0,
            "steps": 4,
            "stability": "off",
        },
    )

    # 1. the full domain analysed by both backends: the same voxels, two methods
    full = {b: api.analyse(config, backend=b) for b in ("hmps", "fem-linear")}
    for b, r in full.items():
        print(f"{b:>10}: C = {r.compliance:.5e} J, max |u| = {abs(r.u).max() * 1e6:.4f} um")
    print(
        "HMPS / FEM compliance of the full domain: "
        f"{full['hmps'].compliance / full['fem-linear'].compliance:.4f}"
    )

    # 2. CA-IESO into a run folder (history.csv, best.npz, report.md, fields for ParaView)
    result = api.run(config, out / "run")
    print(
        f"run: {result.stop_reason}; best design at step {result.best_step}, C = "
        f"{result.best_compliance:.5e} J"
    )

    # 3. the best design by the other backend, and its certificate at the design load
    best = result.best_design()
    fem = api.analyse(config, backend="fem-linear", model=best)
    print(
        f"the best design by fem-linear: C = {fem.compliance:.5e} J "
        f"({fem.compliance / result.best_compliance:.4f} of HMPS's)"
    )
    cert = api.certify(result)
    print(
        f"certificate: {cert.verdict} (margin {cert.margin:.3g}: HMPS {cert.margin_hmps:.3g}, FEM "
        f"{cert.margin_fem:.3g})"
    )

    # 4. the history, as a matplotlib figure
    fig = api.history_figure(result)
    fig.savefig(out / "history_api.png", dpi=100)
    print(f"wrote {out / 'history_api.png'}; the run folder is {result.folder}")
    return 0 if cert.carries else 1


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("runs") / "api"))
