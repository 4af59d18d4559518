"""Property-based tests of the CA-IESO update: any energies, any sequence of steps.

The driver's whole update (IESO removal, the clean-up that keeps loads attached and drops
unheld parts, CA addition at the target; the stability rule with random verdicts) is run on
random energy fields from the full domain down to the target and on, without a solver, and
every design it proposes is checked: mirror-symmetric, fixed voxels untouched, every load pad
held by the supports, no unheld solid, and the voxel counts the step's note reports exact.
"""

from __future__ import annotations

import re
from types import SimpleNamespace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from voxel import DESIGN, FIXED_SOLID
from voxel.config import load_text
from voxel.model import AXES, mirror_field
from voxel.response import Response
from voxel.topology import parts

from optimize import rules
from optimize.driver import CAIESO

CASES = {
    # 3D, two mirror planes of a square plan; the load pad on the top face
    "block": '[model]\nproblem = "corner_block"\nscale = 0.12\n',
    # plate-like, one mirror plane, a point load on the bottom edge
    "beam": '[model]\nproblem = "clamped_beam"\nscale = 0.12\n',
}


def _driver(case: str, ratio: float, rate: float, ca: float, rule: str, tmp: str) -> CAIESO:
    text = CASES[case] + (
        f"[optimizer]\nvolume_ratio = {ratio}\nremoval_rate = {rate}\nca_rate = "
        f'{ca}\nfilter_radius = 1.5\nsteps = 50\nupdate_rule = "{rule}"\n'
    )
    opt = CAIESO(load_text(text), backend=None, run_dir=tmp)  # type: ignore[arg-type]  # the update needs no solver
    opt.judging = opt.stability_rule = rule == "stability"
    return opt


def _check(opt: CAIESO, before: np.ndarray, after: np.ndarray, note: str) -> None:
    m = opt.model
    for axis in m.symmetry:
        ax = AXES.index(axis)
        assert np.array_equal(mirror_field(after, ax, False), after), (
            f"not symmetric about {axis}: {note}"
        )
    assert (
        after[m.kind == FIXED_SOLID].all()
        and not after[(m.kind != DESIGN) & (m.kind != FIXED_SOLID)].any()
    )
    held = parts(m, after).held_voxels()
    assert rules.loads_held(held, m.kind, opt.loaded), note
    assert not (after & ~held).any(), f"unheld solid voxels left: {note}"
    design = m.kind == DESIGN
    gone = int(np.count_nonzero(before & ~after & design))
    new = int(np.count_nonzero(after & ~before & design))
    nums = {
        k: sum(int(x) for x in re.findall(pat, note))
        for k, pat in (
            ("removed", r"IESO removed (\d+)"),
            ("islands", r"removed (\d+) voxels no support holds"),
            ("added", r"CA added (\d+)"),
        )
    }
    if "back to the last stable design" in note:
        return  # counted from the stable design, not from ``before``
    assert new == nums["added"], note
    assert gone == nums["removed"] + nums["islands"], note


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    case=st.sampled_from(sorted(CASES)),
    ratio=st.floats(0.15, 0.6),
    rate=st.floats(0.02, 0.3),
    ca=st.floats(0.0, 0.2),
    rule=st.sampled_from(["paper", "stability"]),
)
def test_every_update_keeps_the_design_admissible(
    tmp_path_factory, seed: int, case: str, ratio: float, rate: float, ca: float, rule: str
) -> None:  # noqa: ANN001
    rng = np.random.default_rng(seed)
    opt = _driver(case, ratio, rate, ca, rule, str(tmp_path_factory.mktemp("upd")))
    m = opt.model
    for _ in range(40):
        # skewed: many near-ties and a few high
        energy = np.where(opt.solid, rng.random(m.shape) ** 3, 0.0)
        r = Response(
            u=np.zeros(m.node_shape + (3,)),
            element_energy=energy,
            compliance=1.0,
            strain_energy=0.5,
            load_factor=1.0,
            converged=True,
        )
        at_target = opt.at_target(opt.solid)
        if at_target:
            opt.reached_target = True
        # a random verdict, and a random buckling-mode energy for the stability rule's weight
        phi = np.where(opt.solid, rng.random(m.shape), 0.0)
        v = (
            SimpleNamespace(
                stable=bool(rng.random() < 0.7),
                lowest_eigenvalue=None,
                mode_energy=lambda phi=phi: phi,
            )
            if opt.stability_rule
            else None
        )
        before = opt.solid.copy()
        opt.exhausted = ""
        after, note = opt._update(r, at_target, v)
        _check(opt, before, after, note)
        if not at_target and not opt.stability_rule:
            # IESO never goes below the target count
            assert (
                int(np.count_nonzero(after & (m.kind == DESIGN))) >= opt.n_target
                or "no support holds" in note
            )
        if opt.exhausted:
            break
        opt.solid = after
