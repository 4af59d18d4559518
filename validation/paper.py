"""The paper's table, side by side with ours.

1. The small-deformation clamped-beam design (HMPS IESO, V_r 0.2): its HMPS snap-through
   factor (paper: 12 910 x 15 N) and, as the independent check, its FEM limit load.
2. CA-IESO from that design at 18 000x (Case 1) and 30 000x (Case 2), lambda = lambda_CA =
   0.01, every design judged on its loading path (:mod:`optimize.stability`), the best one
   certified (:mod:`optimize.certify`): the paper's designs carry their loads, and the Case 1
   design snaps at 30 000x.  At smoke scale one case, at the paper's ratio 18 000 / 12 910 of
   the small design's snap factor.
3. (full scale only) The corner block designed at 10 000x: its HMPS snap factor (paper
   36 700x) and its FEM limit load.

At smoke scale the models are quarter-size, so the paper's numbers are not a reference:
they are listed for orientation (``info``), and only HMPS against FEM is a verdict.

Load edge.  FORMULATION §6 puts the mid-span load on the bottom edge.  The small-deformation
design is then a V hanging from the top corners, its members in tension, and it does not
snap at all (measured at quarter scale: no HMPS snap up to 2e5 x, no FEM limit point).  The
paper's design snaps at 12 910x, so its members are in compression: loaded on the top edge,
IESO makes the inverted V (an arch) and that snaps (quarter scale: it bifurcates at 986x,
FEM branch maximum 991x, HMPS 956x; full scale: 4404x, 4408x, 4215x).
The study therefore runs the paper's snap statements on the top-loaded beam and reports the
bottom-loaded design alongside.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from optimize.driver import CAIESO, run_in_folder
from voxel import io
from voxel.config import load_text

from .checks import StudyResult, at_least, info
from .snapthrough import compare

PAPER = {"beam_small_snap": 12910.0, "beam_18000_stable_at": 18000.0, "beam_18000_snaps_at": 30000.0, "block_10000_snap": 36700.0}
SCALES = {
    "smoke": {"beam": 0.25, "ca_steps": 30, "block": None},  # the stability rule finds a stable design at the target by step 16 (1.39x)
    "full": {"beam": 1.0, "ca_steps": 112, "block": 1.0},
    "full-2d": {"beam": 1.0, "ca_steps": 112, "block": None},  # the 3D block takes hours on 2 cores
    "full-3d": {"beam": None, "ca_steps": 112, "block": 1.0},  # the 3D block only (full = full-2d + full-3d)
}
#: The paper designs at 18 000x a beam whose small-deformation design snaps at 12 910x: 1.394
#: times its snap factor.  At smoke scale the second stage uses that ratio (18 000x means
#: nothing for a quarter-size beam that snaps at ~1 700x).
OVERLOAD = PAPER["beam_18000_stable_at"] / PAPER["beam_small_snap"]


def _run(text: str, folder: Path, initial=None, resume: bool = False) -> CAIESO:  # noqa: ANN001
    return run_in_folder(load_text(text, f"<paper {folder.name}>"), folder, initial, ["hmps-validate", "paper"], resume=resume)


def paper_study(scale: str = "smoke", out: Path | None = None, resume: bool = False) -> StudyResult:
    """Reproduce the paper's snap-through statements at ``scale`` (``resume``: reuse run folders of the same runs)."""
    t0 = time.perf_counter()
    res = StudyResult("paper")
    cfg = SCALES[scale]
    base = Path(out) / "paper" if out is not None else Path(tempfile.mkdtemp(prefix="paper-"))
    if cfg["beam"] is not None:
        _beam(cfg, scale, base, res, out, resume)
    # 3. the 3D block at 10 000x (full scale only: hours on 2 cores)
    if cfg["block"] is not None:
        block = f'[model]\nproblem = "corner_block"\nscale = {cfg["block"]}\n[solver]\nbackend = "hmps"\nload_factor = 10000.0\n[optimizer]\nvolume_ratio = 0.05\nremoval_rate = 0.05\nca_rate = 0.05\nfilter_radius = 3.0\nsteps = 50\nstop_on_repeat = false\n'
        run = _run(block, base / "block-10000", resume=resume)
        if run.best is not None:
            d = run.model.with_solid(io.load_design(run.run / "best.npz").solid)
            data = compare(d, "block_10000_design", res, out, start=1000.0, max_factor=2e5)
            res.data["block_10000"] = {"best_step": run.best["step"], "compliance": run.best["compliance"], **data}
            res.checks.append(info(res.name, "corner block 10 000x design: HMPS snap factor vs the paper's", data["hmps_snap"] or float("nan"), PAPER["block_10000_snap"], "the paper's Fig. 12"))
        else:
            res.checks.append(at_least(res.name, "corner block 10 000x: a converged design at the target", 0.0, 1.0, "CA-IESO found no converged design at V_r = 0.05"))
    res.seconds = time.perf_counter() - t0
    return res


def _beam(cfg: dict, scale: str, base: Path, res: StudyResult, out: Path | None, resume: bool) -> None:
    """Statements 1 and 2: the clamped beam's small-deformation design and its 18 000x evolution."""
    s = cfg["beam"]
    beam = f'[model]\nproblem = "clamped_beam"\nscale = {s}\nload_edge = "{{edge}}"\n[solver]\nbackend = "hmps"\nload_factor = {{alpha}}\n[optimizer]\nvolume_ratio = 0.2\nremoval_rate = {{rate}}\nca_rate = {{rate}}\nfilter_radius = 3.0\nsteps = {{steps}}\nstop_on_repeat = false\n'
    # 0. the bottom-loaded design (FORMULATION's default): a tension structure
    bottom = _run(beam.format(edge="bottom", alpha=1.0, rate=0.05, steps=0), base / "beam-small-bottom", resume=resume)
    mb = bottom.model.with_solid(io.load_design(bottom.run / "best.npz").solid)
    # up to the paper's largest load, 30 000x: whether it snaps in the paper's range
    res.data["beam_small_bottom"] = compare(mb, "beam_small_design_bottom_load", res, out, start=1000.0, max_factor=PAPER["beam_18000_snaps_at"])
    # 1. the top-loaded small-deformation design: HMPS snap factor, FEM limit load
    small = _run(beam.format(edge="top", alpha=1.0, rate=0.05, steps=0), base / "beam-small", resume=resume)
    design = io.load_design(small.run / "best.npz").solid
    model = small.model.with_solid(design)
    res.data["beam_small"] = compare(model, "beam_small_design_top_load", res, out, start=1000.0, max_factor=2e5)
    ours = res.data["beam_small"]["hmps_snap"] or float("nan")
    res.checks.append(info(res.name, f"beam (scale {s:g}, top load) small-deformation design: HMPS snap factor vs the paper's", ours, PAPER["beam_small_snap"], "the paper's design and load details differ; at smoke scale the model is quarter-size"))
    # 2. CA-IESO above that snap factor, judged on the loading path (the paper: Case 1 at
    # 18 000x, Case 2 at 30 000x); the run certifies its best design at its load
    cases = {"case1": 18000.0, "case2": 30000.0} if scale.startswith("full") else {"case1": OVERLOAD * ours}
    for case, alpha in cases.items():
        large = _run(beam.format(edge="top", alpha=alpha, rate=0.01, steps=cfg["ca_steps"]), base / f"beam-{case}", initial=design, resume=resume)
        _certified(res, f"beam (scale {s:g}, top load) {case}, CA-IESO at {alpha:.0f}x", large, alpha, f"beam_{case}")
        cert = large.certificate
        if cert is not None and case == "case1":
            found = cert.margin * alpha
            res.checks.append(info(res.name, f"{case} design: lowest failure factor / small design's snap (paper: between 18 000/12 910 and 30 000/12 910)", found / ours,
                                   PAPER["beam_18000_snaps_at"] / PAPER["beam_small_snap"], "the paper: stable at 18 000x, snaps at 30 000x"))
            if scale.startswith("full"):  # Fig. 7: the Case 1 design under the Case 2 load snaps
                from optimize.certify import certify

                d = large.model.with_solid(io.load_design(large.run / "best.npz").solid)
                c2 = certify(d, PAPER["beam_18000_snaps_at"], name="case 1 design at 30 000x", out=base / "beam-case1-at-30000", max_ratio=1.0)
                res.checks.append(info(res.name, "case 1 design under 30 000x: margin (paper: snaps, < 1)", c2.margin, 1.0, "the paper's Fig. 7"))


def _certified(res: StudyResult, what: str, run: CAIESO, alpha: float, key: str) -> None:
    """The checks of one finite-deformation CA-IESO run: its best design carries its load by HMPS and by FEM."""
    cert = run.certificate
    if cert is None:
        res.checks.append(at_least(res.name, f"{what}: a design at the target that carries the load", 0.0, 1.0,
                                   "the run judged every design on its loading path; none at the target carried the load"))
        res.data[key] = {"load_factor": alpha, "best_step": None, "designs_at_target": len(run.targets), "stable_at_target": 0}
        return
    res.data[key] = {"load_factor": alpha, "best_step": run.best["step"], "compliance": run.best["compliance"], "designs_at_target": len(run.targets),
                     "stable_at_target": sum(1 for t in run.targets if t.get("stable")), "certificate": cert.verdict, "margin": cert.margin,
                     "margin_hmps": cert.margin_hmps, "margin_fem": cert.margin_fem, "hmps_snap": cert.hmps_snap_factor,
                     "fem_bifurcation": cert.fem_bifurcation_factor, "fem_limit": cert.fem_limit_factor, "judgement_s": run.times["analysis"],
                     "run_s": run.times["analysis"] + run.times["update"] + run.times["output"]}
    res.checks.append(at_least(res.name, f"{what}: certified margin by HMPS (snap, imperfect model; bifurcation, perfect model)", cert.margin_hmps, 1.0,
                               "the paper: a design evolved at a load does not snap at it (Fig. 6)"))
    res.checks.append(at_least(res.name, f"{what}: certified margin by FEM-TL (bifurcation, limit of the branch taken)", cert.margin_fem, 1.0,
                               "the independent check of the same design"))
