"""Which optimiser defaults make an HMPS-driven 3D IESO as good as the fem-linear one? (run by hand,
not in CI)

    python benchmarks/safe_defaults.py OUT --case cantilever24 --runs fem-linear hmps hmps:avg \\
        hmps:avg:rb=2 fem-linear:avg [--arbiter] [--jobs 2]

A case is a configuration (:data:`CASES`: a 3D box cantilever of a user's kind, the box examples
and the corner block); each run is that case's small-deformation IESO (load factor 1,
``stability = "off"``) with one backend and options, into ``OUT/<case>/<run>`` (resumable):

``avg`` / ``noavg``
    ``history_average`` on / off;
``rb=R``, ``rate=L``, ``ca=L``, ``steps=N``
    filter radius r_b [l0], removal ratio lambda, CA ratio lambda_CA, CA-IESO steps;
``3d``
    ``[optimizer] preset = "3d"`` (r_b 2 with the average; a bare run is ``preset = "paper"``, the
    paper's settings, unless the case's file sets a preset or r_b);
``judged``
    ``stability = "auto"``: the run a user's finite-deformation config gets (judged on its
    loading path, the stability update rule), uncertified.

Every best design is then analysed by HMPS (default settings) and by fem-linear, and compared with
the first fem-linear run's design: both compliances as ratios (HMPS's own measure is the issue's
"self-consistency"), and the IoU; ``--arbiter`` adds the refined-FEM compliance
(:func:`validation.arbiter.cached_arbiter`, k = 2, 3, 4 unless ``--ks``). A table is printed and
written to
``OUT/<case>/safe_defaults.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from _common import machine

log = logging.getLogger("safe_defaults")

ROOT = Path(__file__).resolve().parent.parent

#: The cases: a config file, or TOML text, and the model overrides that make it a case.
CASES = {
    # the 3D cantilever of a user's kind: 24 x 8 x 8 voxels, 30 % volume, z symmetry,
    # 1 N on the tip face, 20 CA-IESO steps (benchmarks/box_cantilever.toml at load factor 1)
    "cantilever24": ROOT / "benchmarks" / "box_cantilever.toml",
    "box_cantilever": ROOT / "examples" / "box" / "cantilever.toml",
    "stl_column": ROOT / "examples" / "box" / "stl_column.toml",
    # the box cantilever with its tip face on a load pad (the loaded face's voxels fixed solid)
    "box_cantilever_pad": (ROOT / "examples" / "box" / "cantilever.toml")
    .read_text()
    .replace('spread = "even"', 'spread = "even"\npad = true'),
    # plane box examples: what the 3D defaults do in 2D
    "mbb": ROOT / "examples" / "box" / "mbb.toml",
    "bridge": ROOT / "examples" / "box" / "bridge.toml",
    "l_bracket": ROOT / "examples" / "box" / "l_bracket.toml",
    # the corner block at half and quarter scale with the topology study's settings (V_r 0.05,
    # lambda = lambda_CA = 0.05, r_b 3, 20 CA steps)
    "block_half": (
        '[model]\nproblem = "corner_block"\nscale = 0.5\n'
        "[optimizer]\nvolume_ratio = 0.05\nremoval_rate = 0.05\nca_rate = 0.05\nsteps = 20\n"
    ),
    "block_full": (
        '[model]\nproblem = "corner_block"\nscale = 1.0\n'
        "[optimizer]\nvolume_ratio = 0.05\nremoval_rate = 0.05\nca_rate = 0.05\nsteps = 20\n"
    ),
    "block_quarter": (
        '[model]\nproblem = "corner_block"\nscale = 0.25\n'
        "[optimizer]\nvolume_ratio = 0.05\nremoval_rate = 0.05\nca_rate = 0.05\nsteps = 20\n"
    ),
}


def case_data(case: str) -> tuple[dict, str]:
    """The case's parsed TOML and the source name its relative paths are read from."""
    src = CASES[case]
    if isinstance(src, Path):
        return tomllib.loads(src.read_text()), str(src)
    return tomllib.loads(src), f"<{case}>"


def run_data(case: str, spec: str) -> tuple[dict, str]:
    """The configuration data of one run ``BACKEND[:OPTION...]`` of ``case`` (module docstring)."""
    data, source = case_data(case)
    backend, *opts = spec.split(":")
    data.setdefault("solver", {})
    data["solver"] = {k: v for k, v in data["solver"].items() if k in ("hmps", "fem")}
    data["solver"].update(backend=backend, load_factor=1.0)
    opt = data.setdefault("optimizer", {})
    opt.update(stability="off", certify=False)
    opt.setdefault("preset", "paper")
    keys = {
        "rb": ("filter_radius", float),
        "rate": ("removal_rate", float),
        "ca": ("ca_rate", float),
        "steps": ("steps", int),
    }
    for o in opts:
        if o == "avg":
            opt["history_average"] = True
        elif o == "noavg":
            opt["history_average"] = False
        elif o == "judged":
            opt["stability"] = "auto"
        elif o == "3d":
            opt["preset"] = "3d"
        elif "=" in o and o.split("=")[0] in keys:
            name, cast = keys[o.split("=")[0]]
            opt[name] = cast(o.split("=", 1)[1])
        else:
            raise SystemExit(
                f"{spec}: unknown option {o!r} (avg, noavg, 3d, judged, rb=R, rate=L, ca=L, "
                "steps=N)"
            )
    return data, source


def _run(case: str, spec: str, folder: Path) -> float:
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    from voxel.config import from_data

    from optimize.driver import run_in_folder

    data, source = run_data(case, spec)
    t = time.perf_counter()
    run_in_folder(
        from_data(data, source), folder, command=["safe_defaults.py", case, spec], resume=True
    )
    return time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path)
    p.add_argument("--case", choices=sorted(CASES), required=True)
    p.add_argument(
        "--runs", nargs="+", default=["fem-linear", "hmps", "hmps:avg", "fem-linear:avg"]
    )
    p.add_argument(
        "--arbiter", action="store_true", help="also each design's arbiter (k = 2, 3, 4)"
    )
    p.add_argument(
        "--ks",
        type=int,
        nargs="+",
        default=[2, 3, 4],
        help="the arbiter's refinements (the full block: 1 2 3, validation.topology.ARBITER_KS)",
    )
    p.add_argument("--jobs", type=int, default=1, help="runs at once (each one thread)")
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    base = a.out / a.case
    folders = {spec: base / spec.replace(":", "_").replace("=", "") for spec in a.runs}
    seconds = {}
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        futures = {spec: pool.submit(_run, a.case, spec, f) for spec, f in folders.items()}
        for spec, fut in futures.items():
            seconds[spec] = fut.result()
            log.info("%s %s: %.0f s", a.case, spec, seconds[spec])

    from voxel import DESIGN, io
    from voxel.config import from_data

    from hmps import HMPSBackend

    from fem_reference import LinearFEMBackend

    from validation.arbiter import cached_arbiter
    from validation.topology import design_iou

    m = from_data(*run_data(a.case, a.runs[0])).build_model()
    design = m.kind == DESIGN
    hb, fb = HMPSBackend(), LinearFEMBackend()
    ref_spec = next((s for s in a.runs if s.split(":")[0] == "fem-linear"), a.runs[0])
    rows = {}
    for spec, folder in folders.items():
        d = m.with_solid(io.load_design(folder / "best.npz").solid)
        row = {
            "hmps_C": hb.solve(d).compliance,
            "fem_C": fb.solve(d).compliance,
            "seconds": seconds[spec],
            "volume": float((d.solid & design).sum() / design.sum()),
        }
        if a.arbiter:
            row["arbiter_C"] = cached_arbiter(d, tuple(a.ks), folder / "arbiter.npz").compliance_inf
        rows[spec] = (d, row)
    ref_d, ref = rows[ref_spec]
    keys = ["hmps_C", "fem_C"] + (["arbiter_C"] if a.arbiter else [])
    print(f"\n{a.case}: ratios to the {ref_spec} design\n")
    print(
        f"| run | {' | '.join(k + ' [J] (ratio)' for k in keys)} | like for like: "
        f"{', '.join(keys)} | IoU (top view) | volume | run [s] |"
    )
    print("|---|" + "---|" * (len(keys) + 4))
    out = {}
    for spec, (d, row) in rows.items():
        row["iou"], row["iou_top"] = design_iou(d.solid & design, ref_d.solid & design)
        cells = " | ".join(f"{row[k]:.5g} ({row[k] / ref[k]:.4f})" for k in keys)
        # the fem-linear run with the same options, where there is one
        twin = rows.get(":".join(["fem-linear", *spec.split(":")[1:]]))
        like = ", ".join(f"{row[k] / twin[1][k]:.4f}" for k in keys) if twin is not None else "-"
        if twin is not None:
            row["like_for_like"] = {k: row[k] / twin[1][k] for k in keys}
        print(
            f"| {spec} | {cells} | {like} | {row['iou']:.3f} ({row['iou_top']:.3f}) | "
            f"{row['volume']:.4f} | {row['seconds']:.0f} |"
        )
        out[spec] = row
    (base / "safe_defaults.json").write_text(
        json.dumps(
            {"machine": machine(), "case": a.case, "reference": ref_spec, "runs": out}, indent=1
        )
    )


if __name__ == "__main__":
    main()
