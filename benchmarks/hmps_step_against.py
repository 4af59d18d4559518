"""The HMPS step and tangent product of this tree against another checkout, side by side.

Each round starts one worker process per tree (``PYTHONPATH`` = the tree) that builds the
case and waits; the driver has them time one batch of calls each in turn, the order swapped
every batch, so that both see the same load of a shared machine, ``--repeats`` batch pairs per
kernel and thread count.  It prints per round the ratio this/other of the median throughput
(``--p10``: of the 10th percentiles of the times), then the median of the rounds' ratios and
their spread.  A *step* is what the relaxation loop does (pass 1, pass 2, the symplectic
update, as ``hmps_step.py``); a *tangent* product is ``FreeView.hessian`` on all free
components (the direction into the grid, the linearised pass 1, the force pass, the result
out); ``--kinds stress`` times pass 1 alone.  ``--this T --other T`` measures the noise floor.

    python benchmarks/hmps_step_against.py --other /tmp/base [--rounds 5] [--cases beam,block]

Both trees need ``HMPSBackend.forces`` and ``.stress``, ``hmps.kernels.integrate`` and the
free-DOF view (``hmps.state.FreeView``, or in trees before the solver's split
``hmps.solver._FreeView``); the measurement is this file's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
#: The displacement of the timed state, in l0 per component (strains ~1e-6: a strained state
#: whose arithmetic is the solver's; the throughput does not depend on its size).
AMPLITUDE = 1e-6
#: Calls per timed batch (a batch of the full block's step is ~0.2 s on one thread).
INNER = 5


def _kernels(case: str) -> tuple[int, dict[str, Callable[[], None]]]:
    """The case's particle count and its step and tangent product, ready to call."""
    from voxel.problems import clamped_beam, corner_block

    from hmps import HMPSBackend
    from hmps import kernels as K

    model = {"beam": clamped_beam, "block": corner_block}[case]()
    backend = HMPSBackend()
    lat = backend.lattice(model)
    # this tree's layout, or a tree before the solver's split (an editable install of another
    # tree would supply hmps.state to an old one, so the layout is told by the backend itself)
    if callable(getattr(backend, "state", None)):
        from hmps.state import FreeView

        arr = backend.state(lat, 1.0)

        def view_of(pidx: np.ndarray):  # noqa: ANN202
            return FreeView(lat, arr, pidx, backend.c_art(lat))
    else:
        from hmps.solver import _FreeView

        arr = backend._arrays(lat, 1.0)

        def view_of(pidx: np.ndarray):  # noqa: ANN202
            return _FreeView(backend, lat, arr, pidx)

    rng = np.random.default_rng(0)
    arr.set_particle_u(lat, rng.standard_normal((lat.n_particles, 3)) * AMPLITUDE * model.l0)
    dt = 1e-3 * backend.time_step(model)
    chunks = (lat.chunk_i, lat.chunk_len, lat.chunk_g)

    def step() -> None:
        backend.forces(lat, arr)
        K.integrate(*chunks, arr.f, arr.minv, arr.u, arr.v, dt, 0.9, 0.0)

    backend.stress(lat, arr, False)
    view = view_of(np.flatnonzero(arr.free.reshape(-1)))
    direction = rng.standard_normal(view.pidx.size) * AMPLITUDE * model.l0
    fns = {"step": step, "tangent": lambda: view.hessian(direction)}
    fns["stress"] = lambda: backend.stress(lat, arr, False)  # pass 1 alone
    return lat.n_particles, fns


def serve(case: str) -> None:
    """Worker: build ``case``, then answer ``threads kind`` lines with the seconds of one call."""
    import numba

    n, fns = _kernels(case)
    for fn in fns.values():
        fn()  # compile / load from the cache
    print(json.dumps({"particles": n}), flush=True)
    for line in sys.stdin:
        threads, kind = line.split()
        numba.set_num_threads(int(threads))
        t = time.perf_counter()
        for _ in range(INNER):
            fns[kind]()
        print(json.dumps((time.perf_counter() - t) / INNER), flush=True)


class Worker:
    """A :func:`serve` process on one tree."""

    def __init__(self, tree: Path, case: str) -> None:
        env = dict(os.environ, PYTHONPATH=str(tree))
        cmd = [sys.executable, str(Path(__file__).resolve()), "--serve", case]
        pipe = subprocess.PIPE
        self.proc = subprocess.Popen(cmd, env=env, cwd=HERE, stdin=pipe, stdout=pipe, text=True)
        self.particles = json.loads(self._line(tree))["particles"]
        self.tree = tree

    def _line(self, tree: Path) -> str:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the worker on {tree} ended (its error is above)")
        return line

    def time(self, threads: int, kind: str) -> float:
        self.proc.stdin.write(f"{threads} {kind}\n")
        self.proc.stdin.flush()
        return float(json.loads(self._line(self.tree)))

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def compare(case: str, this: Path, other: Path, args: argparse.Namespace) -> list[dict]:
    """The rounds of one case: per kernel and thread count, the ratio this/other per round.

    Each round starts a fresh pair of workers: a process's own memory layout (where its arrays
    fall relative to each other) moves its speed by a few % for as long as it lives (measured:
    one tree against itself, 1.03 over the rounds of one pair), so rounds must not share one.
    """
    rows = []
    for r in range(args.rounds):
        a, b = Worker(this, case), Worker(other, case)
        try:
            for threads in args.threads:
                for kind in args.kinds:
                    ta, tb = [], []
                    for k in range(args.repeats):
                        first, second = (a, b) if k % 2 == 0 else (b, a)
                        t1, t2 = first.time(threads, kind), second.time(threads, kind)
                        ta.append(t1 if first is a else t2)
                        tb.append(t2 if first is a else t1)
                    q = 10 if args.p10 else 50
                    ratio = float(np.percentile(tb, q) / np.percentile(ta, q))  # throughput ratio
                    rate = a.particles / float(np.median(ta))
                    row = {"case": case, "threads": threads, "kind": kind, "round": r}
                    rows.append(row | {"ratio": ratio, "this_rate": rate})
        finally:
            a.close()
            b.close()
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--other", type=Path, help="the checkout to compare against (its root)")
    p.add_argument("--this", type=Path, default=HERE.parent, help="the checkout under test")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--cases", default="beam,block")
    p.add_argument("--threads", default="1,2", type=lambda s: [int(t) for t in s.split(",")])
    p.add_argument("--repeats", type=int, default=20, help="batch pairs per round")
    p.add_argument("--kinds", default="step,tangent", type=lambda s: s.split(","), help="or stress")
    p.add_argument("--p10", action="store_true", help="ratios of the 10th percentiles, not medians")
    p.add_argument("--serve", help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true", help="print the per-round records as JSON too")
    args = p.parse_args()
    if args.serve:
        serve(args.serve)
        return 0
    if args.other is None:
        p.error("--other is required")
    records = []
    for case in args.cases.split(","):
        rows = compare(case, args.this, args.other, args)
        records += rows
        for threads in args.threads:
            for kind in args.kinds:
                mine = [r for r in rows if r["threads"] == threads and r["kind"] == kind]
                q = [r["ratio"] for r in mine]
                rate = np.median([r["this_rate"] for r in mine]) / 1e6
                print(
                    f"{case:<6} {kind:<8} {threads} thr {rate:6.1f} M/s  this/other by round: "
                    f"{' '.join(f'{x:.3f}' for x in q)}   median {np.median(q):.3f}  "
                    f"spread {min(q):.3f}-{max(q):.3f}",
                    flush=True,
                )
    if args.json:
        json.dump(records, sys.stdout, indent=1)
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
