"""The size guard against the peaks it predicts: ``hmps-topopt analyze`` and short ``run``s of the
solid corner block refined (``benchmarks/memory.py``'s model: scales 0.5, 1, 2 of the paper's
94 x 30 x 94 at the same physical size and load), each a child process whose peak resident
memory is read from ``wait4``; then the least-squares line of the peaks over the voxel count
per backend and kind, and the guard's estimate (:func:`numerics.sizing.estimate`) over each
measured peak.

    python benchmarks/size_guard.py [--backends hmps fem-linear fem-tl] [--kinds analysis run
                                    judged] [--scales 0.5 1 2] [--json]

Kinds: ``analysis`` (``analyze`` at 10 000x scaled as the cases are); ``run`` (small-deformation
IESO at load factor 1, two removal steps: its peak is the solid first step's); ``judged`` (the
same at 10 000x with the judgement on, two steps and one CA step: each design judged on its
load path; without the end-of-run certificate, whose FEM-TL factorisations are not linear in
the model).  fem-linear has no judged kind.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np
from _common import emit


def config_text(backend: str, scale: float, kind: str) -> str:
    """The TOML of one measurement (the block at ``scale``, l0 = 1 mm / scale, pad 4 mm)."""
    w = max(2, int(round(4 * scale)) // 2 * 2)
    alpha = 1.0 if kind == "run" else 10000.0
    text = (
        f'[model]\nproblem = "corner_block"\nscale = {scale}\nl0 = {1e-3 / scale!r}\n'
        f'load_width = {w}\n[solver]\nbackend = "{backend}"\nload_factor = {alpha}\n'
    )
    if kind != "analysis":
        steps = 1 if kind == "judged" else 0
        stability = "on" if kind == "judged" else "off"
        text += (
            "[optimizer]\nvolume_ratio = 0.9\nremoval_rate = 0.05\nca_rate = 0.05\n"
            f'steps = {steps}\nstability = "{stability}"\n'
        )
    if kind == "judged":
        # the end-of-run certificate is left out: its FEM-TL arc length factorises the tangent
        # (a sparse LU, whose fill grows faster than the model), 14 GB on this 90 % half block
        text += "certify = false\n"
    return text


def measure(backend: str, scale: float, kind: str) -> dict:
    """One child: its peak [MiB] and the guard's estimate [MiB]."""
    from voxel.config import load_text

    from numerics.sizing import estimate

    d = tempfile.mkdtemp(prefix="size_guard_")
    cfg = os.path.join(d, "case.toml")
    with open(cfg, "w") as fh:
        fh.write(config_text(backend, scale, kind))
    if kind == "analysis":
        cmd = ["hmps-topopt", "analyze", cfg, "--ignore-size"]
    else:
        cmd = ["hmps-topopt", "run", cfg, "-o", os.path.join(d, "run"), "--ignore-size"]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    # wait4's maximum also counts the (small, ~60 MiB) parent the child was forked from, which
    # Linux carries into the child's maximum at exec: below every peak measured here
    _, status, ru = os.wait4(p.pid, 0)
    err = p.stderr.read() if p.stderr else ""
    c = load_text(config_text(backend, scale, kind), cfg)
    est = estimate(c.model_shape(), backend, kind=kind, available=None)
    return {
        "backend": backend,
        "kind": kind,
        "scale": scale,
        "voxels": int(np.prod(c.model_shape())),
        "status": status,
        "peak_mib": ru.ru_maxrss / 1024,
        "estimate_mib": est.memory / 2**20,
        "error": err.strip().splitlines()[-1] if status and err.strip() else "",
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backends", nargs="+", default=["hmps", "fem-linear", "fem-tl"])
    p.add_argument("--kinds", nargs="+", default=["analysis", "run", "judged"])
    p.add_argument("--scales", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = []
    for backend in args.backends:
        for kind in args.kinds:
            if kind == "judged" and backend == "fem-linear":
                continue
            mine = []
            for s in args.scales:
                r = measure(backend, s, kind)
                rows.append(r)
                mine.append(r)
                print(
                    f"{backend:10s} {kind:8s} scale {s:4g} {r['voxels']:9d} voxels  peak "
                    f"{r['peak_mib']:8.0f} MiB  estimate {r['estimate_mib']:8.0f} MiB  "
                    f"({r['estimate_mib'] / r['peak_mib']:.2f})  {r['error']}",
                    flush=True,
                )
            ok = [r for r in mine if r["status"] == 0]
            if len(ok) >= 2:
                n = np.array([r["voxels"] for r in ok], dtype=float)
                b, a = np.polyfit(n, [r["peak_mib"] * 1024 for r in ok], 1)
                print(f"{backend:10s} {kind:8s} slope {b:.3f} KiB/voxel, fixed {a / 1024:.0f} MiB")
    if args.json:
        emit(rows, True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
