"""Small-deformation topology: the same IESO run with ``hmps`` and with ``fem-linear``.

The paper's Fig. 3 (clamped beam) and Fig. 9 (corner block) claim HMPS and voxel FEM give
"almost the same form".  Here: the intersection over union of the two final designs (over
design voxels), each design's compliance evaluated by ``fem-linear`` (the common yardstick),
and the two designs side by side.  In 3D also: each design's compliance by HMPS (the
*self-consistency* check: HMPS-driven IESO should not end in a design HMPS itself rates worse
than the fem-linear design, by more than 1 %) and by the arbiter, refined FEM of the same voxels
(:mod:`validation.arbiter`: which design is stiffer in the converged physics, and which backend's
own compliance is closer to it).

The 3D form check is measured against the method's own resolution: each backend is run twice more
under changes that should not matter (:data:`PERTURBATIONS`: the filter radius 3.1 for 3.0, and a
load pad one voxel wider on each side than the tent), and the IoU of HMPS's design with fem-linear's
must be at
least the smallest IoU of a backend's design with its own perturbed design.  The paper's fixed
0.85 stays in the report as information.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from voxel import DESIGN, io
from voxel.config import Config, load_text

from fem_reference import LinearFEMBackend

from optimize.driver import run_in_folder
from optimize.pictures import THIN
from optimize.registry import backend_from_config

from .arbiter import cached_arbiter
from .checks import StudyResult, at_least, at_most, info, rel

#: Per scale: (problem, model scale, V_r, lambda, CA-IESO steps) - the paper's settings (and
#: :data:`EXTRA_OPTIMIZER`).
CASES = {
    # at scale 0.2 (18 x 6 x 18 voxels) the thinnest frame from the load pad to the four columns
    # needs ~6 % of the domain (measured: every removal below 6.1 % would cut the load off), so
    # the smoke block aims at 10 %.  There its members are one voxel thick, where particles and
    # hexahedra differ most: the converged HMPS design (Newton at 1e-4, FIRE at 1e-6: the same
    # design) is 10.2 % less stiff by FEM than the FEM design, a finding that fails the 5 %
    # check (docs/validation/README.md); FIRE at 1e-4 had passed (-2.5 %) only by its residual's
    # error in the low sensitivities.  At 15 % both relaxations agree with FEM to 1.1 %.
    "smoke": [("clamped_beam", 0.25, 0.2, 0.05, 0), ("corner_block", 0.2, 0.1, 0.05, 0)],
    "full": [("clamped_beam", 1.0, 0.2, 0.05, 0), ("corner_block", 1.0, 0.05, 0.05, 20)],
}
CASES["full-2d"] = CASES["full"][:1]  # the full-size beam only: the 3D block takes hours on 2 cores
# the half block (48 x 15 x 48) with the full block's settings: ~5 min for both runs (the
# half-scale self-consistency and arbiter rows)
CASES["half-3d"] = [("corner_block", 0.5, 0.05, 0.05, 20)]
CASES["full-3d"] = CASES["full"][1:]  # the full-size 3D block only (full = full-2d + full-3d)
#: IoU the paper's "almost the same form" must reach (the issue's tolerances): 0.85 at full
#: scale; at smoke scale a design has a few hundred voxels, so one member shifted by a voxel
#: moves the IoU by several per cent: 0.7.
IOU_MIN = {"smoke": 0.7, "full": 0.85, "full-2d": 0.85, "full-3d": 0.85, "half-3d": 0.85}
#: The self-consistency tolerance: the HMPS design's HMPS compliance at most 1 % above
#: the fem-linear design's.
SELF_TOL = 0.01
#: The arbiter's refinements of a design, per scale (the rate from the three): k = 2, 3, 4 at
#: half scale and below; 1, 2, 3 at full scale, where a level costs ~k^3 x the whole box (the
#: multigrid works on the box's grid, not the design's voxels): on the full block's 5 % design
#: k = 2 took 216 s (407 k DOFs; benchmarks/RESULTS.md, "Measurements cited by the code"), so
#: k = 4 would take ~25 min a design.
ARBITER_KS = {"full-3d": (1, 2, 3), "full": (1, 2, 3)}
ARBITER_KS_DEFAULT = (2, 3, 4)


#: Settings beyond the paper's, per problem, for both backends alike: the
#: corner block runs with BESO's history average of the sensitivity, unjudged.  Without the
#: average the HMPS path is fragile in 3D: the filter radius 3.1 instead of 3.0 moved HMPS's full-
#: scale design by +16.9 % (fem-linear's by 0.6 %), and HMPS-driven IESO ended 9.2 % (full) and
#: 10.3 % (smoke) above the fem-linear design by HMPS's own measure; with it, like for like, 1.012
#: (full), 0.979 (half), 0.977 (smoke) (benchmarks/RESULTS.md, "The HMPS designs at full
#: scale: the removal energy" and "The topology study with the history average").
#: Unjudged (``stability = "off"``) because fem-linear cannot be judged and the comparison is of
#: two sensitivities under a small-deformation load: the study's judged HMPS runs without the
#: average were stable at every one of their 79 (half) and 80 (full) steps.  The beam keeps the
#: paper's settings: in 2D the backends agree without the average (IoU 0.995).
EXTRA_OPTIMIZER = {"corner_block": 'history_average = true\nstability = "off"\n'}
#: The 3D cases' perturbations that should not move a design (name: (``[model]`` TOML lines,
#: filter radius r_b [l0])): r_b 3.1 for 3.0 (a 3 % change of the filter, which moved the full
#: block's averaged designs by 0.5-0.7 % in compliance, benchmarks/RESULTS.md "How steady the
#: averaged paths are"), and the load spread one voxel further on each side: a 4 x 4-voxel pad
#: (5 x 5 top nodes) for the tent, which is the 2 x 2 pad (3 x 3 nodes;
#: voxel.problems.corner_block).
PERTURBATIONS = {"rb3.1": ("", 3.1), "pad4": ("load_width = 4\n", 3.0)}
PERTURBATION_TEXT = {"rb3.1": "filter radius 3.1 for 3.0", "pad4": "a 4 x 4 load pad for the tent"}


def ieso_config(
    problem: str,
    scale: float,
    volume: float,
    rate: float,
    steps: int,
    backend: str,
    solver_tables: str = "",
    extra: str | None = None,
    filter_radius: float = 3.0,
    model_extra: str = "",
) -> Config:
    """The study's IESO settings for one case: the paper's, plus ``extra`` (more ``[optimizer]``
    TOML; default :data:`EXTRA_OPTIMIZER` of the problem, ``""`` for the paper's alone)
    (``solver_tables``: more TOML after ``[solver]``, e.g. ``[solver.hmps]``; ``filter_radius``:
    r_b [l0], the paper's 3 unless a benchmark perturbs it; ``model_extra``: more ``[model]``
    TOML, e.g. a load pad)."""
    extra = EXTRA_OPTIMIZER.get(problem, "") if extra is None else extra
    return load_text(
        f'[model]\nproblem = "{problem}"\nscale = {scale}\n{model_extra}[solver]\nbackend = '
        f'"{backend}"\n{solver_tables}'
        f'[optimizer]\npreset = "paper"\nvolume_ratio = {volume}\nremoval_rate = {rate}\nca_rate '
        f"= {rate}\nfilter_radius = {filter_radius!r}\nsteps = {steps}\n{extra}",
        f"<topology {problem} {backend}>",
    )


def run_ieso(
    problem: str,
    scale: float,
    volume: float,
    rate: float,
    steps: int,
    backend: str,
    folder: Path,
    resume: bool = False,
) -> Path:
    """One run of the paper's settings; returns its run folder (``resume``: continue a checkpoint of
    the same run)."""
    run_in_folder(
        ieso_config(problem, scale, volume, rate, steps, backend),
        folder,
        command=["hmps-validate", "topology"],
        resume=resume,
    )
    return folder


def plan(scale: str = "smoke", out: Path | None = None) -> list:
    """The study's runs at ``scale``, independent of one another (:mod:`validation.executor`):
    each case with both backends, into the folders :func:`topology_study` uses."""
    from .executor import RunJob

    if out is None:
        return []
    base = Path(out) / "topology"
    jobs = []
    for problem, s, vol, rate, steps in CASES[scale]:
        three_d = is_3d(problem, s)
        for b in ("hmps", "fem-linear"):
            jobs.append(
                RunJob(
                    ieso_config(problem, s, vol, rate, steps, b),
                    base / f"{problem}-{b}",
                    ("hmps-validate", "topology"),
                    label=f"{problem} {b}",
                )
            )
            if three_d:
                jobs += [
                    RunJob(
                        perturbed_config(problem, s, vol, rate, steps, b, name),
                        base / f"{problem}-{b}-{name}",
                        ("hmps-validate", "topology"),
                        label=f"{problem} {b} {name}",
                    )
                    for name in PERTURBATIONS
                ]
    return jobs


def is_3d(problem: str, scale: float) -> bool:
    """Whether the case's model is 3D (every side more than :data:`optimize.pictures.THIN` voxels),
    from its shape alone."""
    return min(load_text(f'[model]\nproblem = "{problem}"\nscale = {scale}\n').model_shape()) > THIN


def perturbed_config(
    problem: str, scale: float, volume: float, rate: float, steps: int, backend: str, name: str
) -> Config:
    """:func:`ieso_config` of a case under the perturbation ``name`` of :data:`PERTURBATIONS`."""
    model_extra, rb = PERTURBATIONS[name]
    return ieso_config(
        problem, scale, volume, rate, steps, backend, filter_radius=rb, model_extra=model_extra
    )


def design_iou(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Intersection over union of two voxel masks (nx, ny, nz), and of their views from above.

    The view from above (any solid along y, the thinnest-looking axis of a 3D design) is
    reported because thin 3D members shifted by a voxel leave little voxel overlap while the
    form agrees.
    """
    pa, pb = a.any(axis=1), b.any(axis=1)
    return float((a & b).sum() / (a | b).sum()), float((pa & pb).sum() / (pa | pb).sum())


def _agreement_checks(
    res: StudyResult,
    scale: str,
    problem: str,
    s: float,
    iou: float,
    c: dict[str, float],
    three_d: bool,
) -> None:
    """The two designs' IoU and their FEM compliances against each other."""
    res.checks += [
        (info if three_d else at_least)(
            res.name,
            f"{problem} (scale {s:g}): IoU of the hmps and fem-linear designs",
            iou,
            IOU_MIN[scale],
            "the paper: 'almost the same form'; see IOU_MIN"
            + ("; in 3D the check is the resolution row's" if three_d else ""),
        ),
        rel(
            res.name,
            f"{problem} (scale {s:g}): FEM compliance of the hmps design / of the fem design",
            c["hmps"],
            c["fem-linear"],
            0.05,
            "5 %: a design HMPS chose should be as stiff, by the common yardstick",
        ),
    ]


def _case(
    res: StudyResult,
    scale: str,
    case: tuple,
    base: Path,
    out: Path | None,
    resume: bool,
) -> None:
    """One case (``problem, scale, volume, rate, steps``) with both backends: its runs, the
    designs' agreement, in 3D the resolution and fidelity rows, the figure."""
    problem, s, vol, rate, steps = case
    runs = {
        b: run_ieso(problem, s, vol, rate, steps, b, base / f"{problem}-{b}", resume)
        for b in ("hmps", "fem-linear")
    }
    missing = [b for b, r in runs.items() if not (r / "best.npz").exists()]
    if missing:
        res.checks.append(
            at_least(
                res.name,
                f"{problem} (scale {s:g}): runs that reached the target",
                2 - len(missing),
                2,
                f"no converged design at the target with {', '.join(missing)}",
            )
        )
        return
    designs = {b: io.load_design(r / "best.npz") for b, r in runs.items()}
    cfg = load_text(f'[model]\nproblem = "{problem}"\nscale = {s}\n')
    model = cfg.build_model()
    design = model.kind == DESIGN
    iou, iou_top = design_iou(designs["hmps"].solid & design, designs["fem-linear"].solid & design)
    fem = LinearFEMBackend()
    c = {k: fem.solve(model.with_solid(d.solid)).compliance for k, d in designs.items()}
    res.data[problem] = {
        "scale": s,
        "iou": iou,
        "iou_top_view": iou_top,
        "fem_compliance": c,
        "runs": {k: str(v) for k, v in runs.items()},
    }
    three_d = min(model.shape) > THIN
    if three_d:  # the form against the method's own resolution; the paper's 0.85 as information
        _resolution(res, problem, s, vol, rate, steps, base, model, designs, iou)
    _agreement_checks(res, scale, problem, s, iou, c, three_d)
    if three_d:  # a 3D design: the top view says more than the voxels
        res.checks.append(
            info(
                res.name,
                f"{problem} (scale {s:g}): IoU of the two designs seen from above (any solid "
                "along y)",
                iou_top,
                1.0,
                "how far the form agrees where thin members are shifted by a voxel or two",
            )
        )
        _fidelity(
            res,
            problem,
            s,
            model,
            designs,
            c,
            ieso_config(problem, s, vol, rate, steps, "hmps"),
            ARBITER_KS.get(scale, ARBITER_KS_DEFAULT),
            {b: r / "arbiter.npz" for b, r in runs.items()},
        )
    if out is not None:
        # the half block's beside the full one's
        res.figures.append(
            _side_by_side(
                designs,
                model,
                Path(out) / f"topology_{problem}{'_half' if scale == 'half-3d' else ''}.png",
                iou,
            )
        )


def topology_study(
    scale: str = "smoke", out: Path | None = None, resume: bool = False
) -> StudyResult:
    """Run the cases of ``scale`` with both backends and compare the designs (``resume``: reuse run
    folders of the same runs)."""
    t0 = time.perf_counter()
    res = StudyResult("topology")
    base = Path(out) / "topology" if out is not None else Path(tempfile.mkdtemp(prefix="topology-"))
    for case in CASES[scale]:
        _case(res, scale, case, base, out, resume)
    res.seconds = time.perf_counter() - t0
    return res


def _resolution(
    res: StudyResult,
    problem: str,
    s: float,
    vol: float,
    rate: float,
    steps: int,
    base: Path,
    model,
    designs: dict,  # noqa: ANN001
    iou: float,
) -> None:
    """The 3D form check: each backend's design against its own design under each of
    :data:`PERTURBATIONS` (run into ``base``, reused when there), and the hmps / fem-linear IoU
    against the smallest of those IoUs (over the design voxels of both models)."""
    own = {}
    for b, d in designs.items():
        for name in PERTURBATIONS:
            folder = base / f"{problem}-{b}-{name}"
            cfg = perturbed_config(problem, s, vol, rate, steps, b, name)
            run = run_in_folder(cfg, folder, command=["hmps-validate", "topology"], resume=True)
            if not (folder / "best.npz").exists():
                res.checks.append(
                    at_least(
                        res.name,
                        f"{problem} (scale {s:g}): {b} {name}: runs that reached the target",
                        0,
                        1,
                        "no design at the target",
                    )
                )
                continue
            other = io.load_design(folder / "best.npz")
            perturbed = run.model
            both = (model.kind == DESIGN) & (perturbed.kind == DESIGN)
            own[f"{b} {name}"] = design_iou(d.solid & both, other.solid & both)[0]
            res.checks.append(
                info(
                    res.name,
                    f"{problem} (scale {s:g}): IoU of the {b} design with {b}'s under {name} "
                    f"({PERTURBATION_TEXT[name]})",
                    own[f"{b} {name}"],
                    1.0,
                    "a change that should not matter: the method's own resolution",
                )
            )
    res.data[problem]["resolution_iou"] = own
    if own:
        worst = min(own, key=own.get)
        res.checks.append(
            at_least(
                res.name,
                f"{problem} (scale {s:g}): IoU of the hmps and fem-linear designs, against the "
                f"smallest own-perturbation IoU ({worst})",
                iou,
                own[worst],
                "hmps and fem-linear no further apart than one backend under a change that should "
                "not matter",
            )
        )


def _fidelity(
    res: StudyResult,
    problem: str,
    s: float,
    model,
    designs: dict,
    fem_c: dict[str, float],
    hmps_cfg: Config,
    ks: tuple[int, ...],  # noqa: ANN001
    caches: dict[str, Path],
) -> None:
    """The fidelity rows of a 3D case: the designs by HMPS (self-consistency) and by the arbiter
    (levels ``ks``, each design's kept in ``caches[backend]``,
    :func:`validation.arbiter.cached_arbiter`)."""
    hm = backend_from_config(hmps_cfg, "hmps")
    hc = {k: hm.solve(model.with_solid(d.solid)).compliance for k, d in designs.items()}
    arb = {k: cached_arbiter(model.with_solid(d.solid), ks, caches[k]) for k, d in designs.items()}
    ac = {k: a.compliance_inf for k, a in arb.items()}
    res.data[problem] |= {
        "hmps_compliance": hc,
        "arbiter_compliance": ac,
        "arbiter": {k: a.as_dict() for k, a in arb.items()},
    }
    where = f"{problem} (scale {s:g})"
    res.checks += [
        at_most(
            res.name,
            f"{where}: self-consistency: HMPS compliance of the hmps design / of the fem-linear "
            "design",
            hc["hmps"] / hc["fem-linear"],
            1.0 + SELF_TOL,
            "HMPS-driven IESO should end in a design HMPS itself rates no worse than the "
            "fem-linear design (1 %)",
        ),
        info(
            res.name,
            f"{where}: arbiter (refined FEM, k = {', '.join(map(str, ks))}) compliance of the "
            "hmps design / of the fem-linear design",
            ac["hmps"] / ac["fem-linear"],
            1.0,
            "< 1: the hmps design is the stiffer in the converged physics",
        ),
        info(
            res.name,
            f"{where}: hmps's own compliance of its design / the arbiter's",
            hc["hmps"] / ac["hmps"],
            1.0,
            "how close HMPS is to the converged physics on its design",
        ),
        info(
            res.name,
            f"{where}: fem-linear's own compliance of its design / the arbiter's",
            fem_c["fem-linear"] / ac["fem-linear"],
            1.0,
            "how close hexahedra at h = l0 are to the converged physics on their design",
        ),
    ]


def _side_by_side(designs: dict, model, path: Path, iou: float) -> str:  # noqa: ANN001
    from optimize.pictures import plt, save_png  # matplotlib (Agg) only when a figure is drawn

    thin = min(model.shape) <= THIN
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, (name, d) in zip(axes, designs.items()):
        if thin:
            img = d.solid.any(axis=int(np.argmin(model.shape)))
        else:  # seen from above (y): depth to the first solid voxel
            s = d.solid
            first = np.argmax(np.flip(s, axis=1), axis=1).astype(float)
            img = np.where(s.any(axis=1), 1.0 - 0.7 * first / max(s.shape[1] - 1, 1), 0.0)
        ax.imshow(img.T, origin="lower", cmap="Greys", vmin=0, vmax=1, interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{model.name}: IoU {iou:.3f}", fontsize=10)
    fig.tight_layout()
    return save_png(fig, path).name
