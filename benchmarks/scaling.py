"""How the cost of a static solve grows with the model: the solid corner block refined (scales
0.5, 1 and 2 of the paper's 94 x 30 x 94 at the same physical size and load,
``benchmarks/memory.py``'s model), solved by HMPS's Newton-Krylov with the voxel multigrid and by
fem-linear's GMG-CG.

    python benchmarks/scaling.py [--scales 0.5 1 2] [--load-factor 10000] [--repeats 2]
                                 [--threads 2] [--plot docs/figures/scaling.png] [--json]

Each scale runs in a fresh child process, which compiles on the block at scale 0.2 first and
then solves ``repeats`` times; the fastest wall time is kept (the VM is shared: the fastest is
the code's own cost).  The fit is ``t = a N^p`` by least squares in log-log over the scales, N
the voxel count; the iteration counts (Newton, Krylov, CG) should not grow with N if the
multigrid does its job.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np
from _common import emit
from memory import _model


def child(scale: float, alpha: float, repeats: int) -> list[dict]:
    """The two solves of the block at ``scale``, fastest of ``repeats`` each."""
    from hmps import HMPSBackend

    from fem_reference import LinearFEMBackend

    warm = _model(0.2)
    HMPSBackend().solve(warm, load_factor=alpha)
    LinearFEMBackend(linear_solver="gmg").solve(warm, load_factor=alpha)
    model = _model(scale)
    rows = []
    for name, make in (
        ("hmps newton", lambda: HMPSBackend()),
        ("fem-linear gmg-cg", lambda: LinearFEMBackend(linear_solver="gmg")),
    ):
        best = None
        for _ in range(repeats):
            t = time.perf_counter()
            r = make().solve(model, load_factor=alpha)
            wall = time.perf_counter() - t
            if best is None or wall < best["seconds"]:
                best = {"seconds": wall, "info": r.info, "compliance": r.compliance}
        info = best["info"]
        rows.append(
            {
                "solver": name,
                "scale": scale,
                "voxels": model.n_voxels,
                "seconds": best["seconds"],
                "compliance": best["compliance"],
                "newton": info.get("newton_iterations"),
                "krylov": info.get("krylov_iterations", info.get("cg_iterations")),
                "setup_s": info.get("precondition_s", info.get("assemble_s")),
            }
        )
    return rows


def fit(rows: list[dict]) -> tuple[float, float]:
    """``t = a N^p``: (p, a [s])."""
    n = np.log([r["voxels"] for r in rows])
    t = np.log([r["seconds"] for r in rows])
    p, loga = np.polyfit(n, t, 1)
    return float(p), float(np.exp(loga))


def plot(rows: list[dict], path: str) -> None:
    """Log-log time against voxels, one line per solver with its fitted exponent."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    for name in dict.fromkeys(r["solver"] for r in rows):
        mine = [r for r in rows if r["solver"] == name]
        p, a = fit(mine)
        n = np.array([r["voxels"] for r in mine], dtype=float)
        ax.loglog(n, [r["seconds"] for r in mine], "o", label=f"{name}: p = {p:.2f}")
        ax.loglog(n, a * n**p, "-", color=ax.lines[-1].get_color(), lw=0.8)
    n0 = np.array([min(r["voxels"] for r in rows), max(r["voxels"] for r in rows)], dtype=float)
    t0 = min(r["seconds"] for r in rows if r["voxels"] == n0[0])
    ax.loglog(n0, t0 * n0 / n0[0], "k:", lw=0.8, label="p = 1")
    ax.set_xlabel("voxels")
    ax.set_ylabel("wall time of one solve [s]")
    ax.set_title("Solid corner block refined, 10 000x, 2 threads")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scales", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    p.add_argument("--load-factor", type=float, default=10000.0)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--plot", help="write the log-log plot here (PNG)")
    p.add_argument("--child", type=float, help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if args.child is not None:
        import numba

        numba.set_num_threads(args.threads)
        print(json.dumps(child(args.child, args.load_factor, args.repeats)))
        return 0
    rows: list[dict] = []
    for s in args.scales:
        cmd = [sys.executable, __file__, "--child", str(s), "--load-factor", str(args.load_factor)]
        cmd += ["--repeats", str(args.repeats), "--threads", str(args.threads)]
        res = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
        if res.returncode:
            print(f"scale {s}: failed\n{res.stderr[-2000:]}", file=sys.stderr)
            continue
        for row in json.loads(res.stdout.strip().splitlines()[-1]):
            rows.append(row)
            print(
                f"{row['solver']:18s} scale {s:4g} {row['voxels']:9d} voxels "
                f"{row['seconds']:8.2f} s  newton {row['newton']}  krylov/cg {row['krylov']}  "
                f"set-up {row['setup_s']:.2f} s",
                flush=True,
            )
    for name in dict.fromkeys(r["solver"] for r in rows):
        mine = [r for r in rows if r["solver"] == name]
        if len(mine) >= 2:
            e, a = fit(mine)
            print(f"{name:18s} t = {a:.3g} s x N^{e:.3f}")
    if args.plot and rows:
        plot(rows, args.plot)
    if args.json:
        emit(rows, True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
