"""LOBPCG started from an E_art floor mode misses a negative tangent eigenvalue (issue 39).

The judgement's eigenvalue test (:meth:`optimize.stability.TangentModes.lowest`, one mode)
starts from the previous design's mode (``start_mode``) mixed with half a random vector.  When
that mode is one of the E_art particle modes at the floor (mu ~ 0.08, the lowest of most
designs far from failure), LOBPCG converges in that cluster and can report it while a
structural mode of the design lies below it, even a negative one.

This script loads a design of the half block's Case 2 run at 7 500x (``eigen_start/``: step 56,
fill 0.057, which bifurcates near 7 400x), solves its path to the margin's 7 650x (rungs 0.5,
0.8, 1.0, 1.02 of the design load, each from the tangent predictor of the one below: the
state the shadow run's fast judgement reached), and computes the lowest eigenvalues there:
from a random start (four modes), then from each of the higher modes found, with one mode
and with a random second column.

    python benchmarks/eigen_start.py [DESIGN.npz]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from _common import machine
from numerics.eigen import lowest_eigenpairs, start_block
from optimize import stability
from optimize.registry import backend_from_config
from validation.cases import case_text
from voxel import io
from voxel.config import load_text

HERE = Path(__file__).parent


def main() -> int:
    design = Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / "eigen_start" / "half_block_case2_step56.npz"
    alpha = 7500.0  # the run's load factor: Case 2's 30 000x x 0.5^2 (validation.paper.block_load_scale)
    cfg = load_text(case_text("corner_block", 0.5, 4, alpha, 50), "<half block, case 2>")
    model = cfg.build_model()
    m = model.with_solid(io.load_design(design, model).solid)
    b = backend_from_config(cfg)
    extra = stability.ramp_solver(b)
    extra["fallback"] = False
    modes = stability.TangentModes(m, b)
    print(f"# {machine()}: {design.name}, fill {m.design_solid_count / m.design_count:.4f}, at {1.02 * alpha:g}x")
    u_lin = modes.linear_response(stability.PROBE * alpha)
    r = b.solve(m, load_factor=0.5 * alpha, initial=stability._start(m, u_lin * (0.5 / stability.PROBE), 0.5 * alpha), **extra)
    below = 0.5 * alpha
    for f in (0.8, 1.0, 1.02):
        a = f * alpha
        modes.rate(r.u)
        u0 = r.u + (a - below) * modes.dofs.to_grid(m, modes.rate_vector)
        r = b.solve(m, load_factor=a, initial=stability._start(m, u0, a), **extra)
        below = a
        if not r.converged:
            print(f"the solve at {a:g}x did not converge")
            return 1
    vals, vecs = modes.lowest(r.u, None, k=4)
    print(f"four modes from a random start: {np.round(vals, 5)}")
    A = modes._operator(r.u)
    missed = 0
    for j in range(1, 4):
        one, _ = modes.lowest(r.u, vecs[:, j], k=1)
        X = np.column_stack([start_block(modes.n, 1, np.random.default_rng(0), vecs[:, j]), np.random.default_rng(1).standard_normal(modes.n)])
        two, _ = lowest_eigenpairs(A, modes.K0s, X, modes._precondition(), stability.EIG_TOL, stability.EIG_MAXITER)
        print(f"started from the mode at {vals[j]:.5f}: one mode {np.round(one, 5)}; with a random second column {np.round(two, 5)}")
        missed += int(one[0] > 0.0 > vals[0])
    print(f"starts that miss the negative eigenvalue {vals[0]:.5f}: {missed} of 3")
    return 0


if __name__ == "__main__":
    sys.exit(main())
