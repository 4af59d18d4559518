"""The HMPS step and tangent product of this tree against another checkout, side by side.

Runs :func:`measure` of both trees in alternating subprocesses (``PYTHONPATH`` = the tree), the
order swapped every round, and prints per case, thread count and kernel the ratio this/other
of the median throughput of each round, then the median ratio and the rounds' spread.  A
*step* is what the relaxation loop does (pass 1, pass 2, the symplectic update, as
``hmps_step.py``); a *tangent* product is ``_FreeView.hessian`` on all free components (the
direction into the grid, the linearised pass 1, the force pass, the result out).

    python benchmarks/hmps_step_against.py --other /tmp/base [--rounds 5] [--cases beam,block]

Both trees must have this module's measurement entry points (``HMPSBackend.forces``,
``hmps.kernels.integrate``, ``hmps.solver._FreeView``); the measurement code is this file's,
run by each tree's interpreter path.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
#: The displacement of the timed state, in l0 per component (strains ~1e-6: a strained state
#: whose arithmetic is the solver's; the throughput does not depend on its size).
AMPLITUDE = 1e-6


def measure(case: str, threads: list[int], repeats: int) -> list[dict]:
    """Median and p10 throughput [particles/s] of the step and the tangent, per thread count."""
    import numba

    from _common import timed
    from hmps import HMPSBackend
    from hmps import kernels as K
    from hmps.solver import _FreeView
    from voxel.problems import clamped_beam, corner_block

    model = {"beam": clamped_beam, "block": corner_block}[case]()
    backend = HMPSBackend()
    lat = backend.lattice(model)
    arr = backend._arrays(lat, 1.0)
    rng = np.random.default_rng(0)
    arr.set_particle_u(lat, rng.standard_normal((lat.n_particles, 3)) * AMPLITUDE * model.l0)
    dt = 1e-3 * backend.time_step(model)

    def step() -> None:
        backend.forces(lat, arr)
        chunks = (lat.chunk_i, lat.chunk_len, lat.chunk_g)
        K.integrate(*chunks, arr.f, arr.minv, arr.u, arr.v, dt, 0.9, 0.0)

    backend.stress(lat, arr, False)
    view = _FreeView(backend, lat, arr, np.flatnonzero(arr.free.reshape(-1)))
    direction = rng.standard_normal(view.pidx.size) * AMPLITUDE * model.l0

    def tangent() -> None:
        view.hessian(direction)

    rows = []
    for n in threads:
        numba.set_num_threads(n)
        for kind, fn in (("step", step), ("tangent", tangent)):
            t = timed(fn, repeats=repeats, inner=5)
            rate = {"median": lat.n_particles / t["p50"], "p10": lat.n_particles / t["p10"]}
            rows.append({"case": case, "threads": n, "kind": kind} | rate)
    return rows


def run_tree(tree: Path, case: str, threads: list[int], repeats: int) -> list[dict]:
    """:func:`measure` in a subprocess on ``tree``'s packages."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", case]
    cmd += ["--threads", ",".join(map(str, threads)), "--repeats", str(repeats)]
    done = subprocess.run(cmd, env=env, cwd=HERE, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"the measurement on {tree} failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--other", type=Path, help="the checkout to compare against (its root)")
    p.add_argument("--this", type=Path, default=HERE.parent, help="the checkout under test")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--cases", default="beam,block")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--repeats", type=int, default=20, help="timed repeats (of 5 calls) per round")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true", help="print the per-round records as JSON too")
    args = p.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    if args.worker:
        print(json.dumps(measure(args.worker, threads, args.repeats)))
        return 0
    if args.other is None:
        p.error("--other is required")
    records = []
    for case in args.cases.split(","):
        ratios: dict[tuple[int, str], list[float]] = {}
        for r in range(args.rounds):
            order = [("this", args.this), ("other", args.other)]
            order = order if r % 2 == 0 else order[::-1]
            res = {name: run_tree(tree, case, threads, args.repeats) for name, tree in order}
            for a, b in zip(res["this"], res["other"]):
                key = (a["threads"], a["kind"])
                ratios.setdefault(key, []).append(a["median"] / b["median"])
                records.append({"round": r, "this": a, "other": b})
        for (n, kind), q in sorted(ratios.items()):
            rounds = " ".join(f"{x:.3f}" for x in q)
            print(
                f"{case:<6} {kind:<8} {n} thread(s)  this/other per round: {rounds}   "
                f"median {np.median(q):.3f}  spread {min(q):.3f}-{max(q):.3f}",
                flush=True,
            )
    if args.json:
        json.dump(records, sys.stdout, indent=1)
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
