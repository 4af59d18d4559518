"""LOBPCG started from an E_art floor mode misses a negative tangent eigenvalue in ``(K_t, K_0)``,
and finds it in the reference pencil ``(K_t, K_ref)`` (issue 39).

The judgement's eigenvalue test (:meth:`optimize.tangent.TangentModes.lowest`, one mode)
starts from the previous design's mode mixed with half a random vector.  In the pencil
``(K_t, K_0)`` of earlier releases, far from failure that mode is one of the E_art particle
modes at the floor (mu ~ 0.08), and LOBPCG converges in that cluster and can report it while a
structural mode of the design lies below it, even a negative one.  In the reference pencil
(``optimize.tangent.EIG_PENCIL``: ``K_ref`` the backend's tangent at zero displacement) the particle
modes sit at ~1 and the structural mode is the lowest, whatever the start.

This script loads a design of the half block's Case 2 run at 7 500x (``eigen_start/``: step 56,
fill 0.057, which bifurcates near 7 400x), solves its path to the margin's 7 650x (rungs 0.5,
0.8, 1.0, 1.02 of the design load, each from the tangent predictor of the one below: the
state the shadow run's fast judgement reached), and computes the lowest eigenvalues there in
both pencils: from a random start (four modes), then from each of the higher ``(K_t, K_0)``
modes found (the second a structural mode, the others floor modes), with one mode, and in
``(K_t, K_0)`` also with a random second column.

    python benchmarks/eigen_start.py [DESIGN.npz]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from _common import machine

from voxel import io
from voxel.config import load_text

from numerics.eigen import lowest_eigenpairs, start_block

from optimize import stability
from optimize.registry import backend_from_config

from validation.cases import case_text

HERE = Path(__file__).parent


def main() -> int:
    design = (
        Path(sys.argv[1])
        if len(sys.argv) > 1
        else HERE / "eigen_start" / "half_block_case2_step56.npz"
    )
    # the run's load factor: Case 2's 30 000x x 0.5^2 (validation.cases.block_load_scale)
    alpha = 7500.0
    cfg = load_text(case_text("corner_block", 0.5, 4, alpha, 50), "<half block, case 2>")
    model = cfg.build_model()
    m = model.with_solid(io.load_design(design, model).solid)
    b = backend_from_config(cfg)
    extra = stability.ramp_solver(b)
    extra["fallback"] = False
    modes = stability.TangentModes(m, b)
    print(
        f"# {machine()}: {design.name}, fill {m.design_solid_count / m.design_count:.4f}, at "
        f"{1.02 * alpha:g}x"
    )
    u_lin = modes.linear_response(stability.PROBE * alpha)
    r = b.solve(
        m,
        load_factor=0.5 * alpha,
        initial=stability._start(m, u_lin * (0.5 / stability.PROBE), 0.5 * alpha),
        **extra,
    )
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
    vals, vecs = modes.lowest(r.u, None, k=4, pencil="K0")
    print(f"(K_t, K_0): four modes from a random start: {np.round(vals, 5)}")
    n0 = modes.products
    ref, _ = modes.lowest(r.u, None)
    print(
        f"(K_t, K_ref): one mode from a random start: {ref[0]:.5f} ({modes.products - n0} tangent "
        "products)"
    )
    A = modes._operator(r.u)
    missed = {"K0": 0, "reference": 0}
    for j in range(1, 4):
        n0 = modes.products
        one, _ = modes.lowest(r.u, vecs[:, j], k=1, pencil="K0")
        n1 = modes.products
        alt, _ = modes.lowest(r.u, vecs[:, j], k=1, pencil="reference")
        n2 = modes.products
        X = np.column_stack(
            [
                start_block(modes.n, 1, np.random.default_rng(0), vecs[:, j]),
                np.random.default_rng(1).standard_normal(modes.n),
            ]
        )
        two, _ = lowest_eigenpairs(
            A, modes.K0s, X, modes._precondition(), stability.EIG_TOL, stability.EIG_MAXITER
        )
        print(
            f"started from the higher mode at {vals[j]:.5f}: (K_t, K_0) one mode {one[0]:.5f} "
            f"({n1 - n0} products), with a random second column "
            f"{np.round(two, 5)}; (K_t, K_ref) {alt[0]:.5f} ({n2 - n1} products)"
        )
        missed["K0"] += int(one[0] > 0.0 > vals[0])
        missed["reference"] += int(alt[0] > 0.0 > vals[0])
    print(
        f"higher-mode starts that miss the negative eigenvalue {vals[0]:.5f}: (K_t, K_0) "
        f"{missed['K0']} of 3, (K_t, K_ref) {missed['reference']} of 3"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
