"""The fast judgement against the full one, design by design, and where a judged step's time goes
(issue 39).

A judged CA-IESO run, with one of three judgements:

* ``--judgement fast`` / ``full``: the run as a user runs it (``[optimizer] judgement``); the
  wall time, the judging share and the judgement's cost by part (set-up, linear response,
  static solves, rates, eigensolves; Newton and Krylov iterations, tangent products) summed
  over the run and at the fills asked for (``--fills``), from the history and a JSON line per
  design in ``OUT/judgements.jsonl``.
* ``--judgement shadow``: each design is judged both ways: the fast verdict drives the run,
  the full one (every ramp point from the one below, nothing inherited) is computed beside it
  on the same design.  Each design's two verdicts (stable, kind, failure load factor, lowest
  eigenvalue, compliance at the state returned) go to ``OUT/judgements.jsonl``, and every
  difference is listed.  A difference is allowed only on the safe side (the fast judgement
  fails a design the full one passes).

The run: ``--config FILE`` (with ``--from DESIGN``), or ``--case PROBLEM,SCALE,PAD,ALPHA,STEPS``
(:func:`validation.cases.case_text`) with ``--from small`` for the case's small design
(:func:`validation.cases.small_design`, run in ``OUT/small``) or ``--from full``.

    python benchmarks/judge_fast.py --case corner_block,1.0,6,10000,50 --judgement fast -o
    runs/jf-block
    python benchmarks/judge_fast.py --config benchmarks/box_cantilever.toml --judgement shadow -o
    runs/jf-box
    python benchmarks/judge_fast.py --split runs/jf-block/run --fills 1.0,0.5,0.2,0.05
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
from _common import machine

from voxel import io
from voxel.config import load_text

from optimize import driver, stability
from optimize import runfolder as rf

from validation.cases import case_text, small_design

PARTS = ("setup", "linear", "static", "rates", "eigen")
WORK = ("newton", "krylov", "products")


def record(v: stability.PathVerdict) -> dict:
    """The verdict and its cost as a JSON-able dict."""
    return {
        "stable": v.stable,
        "kind": v.kind,
        "failure": v.failure_factor,
        "mu": v.lowest_eigenvalue,
        "C": v.response.compliance,
        "state_load": v.response.load_factor,
        "solves": v.solves,
        "n_rates": v.rate_solves,
        "eigensolves": v.eigensolves,
        "s": v.seconds,
        "parent_points": v.parent_points,
        "fallbacks": v.fallbacks,
        "lends": v.path is not None,
        "defect": v.cost.get("defect"),
        "straightness": v.cost.get("straightness"),
        "short": v.cost.get("short"),
    } | {k: v.cost.get(k, 0.0) for k in PARTS + WORK}


def split(run: Path, fills: list[float]) -> int:
    """Deliverable 1 of issue 39: at each fill, the design of the run nearest it judged in full,
    fast (its parent, the step before, judged first to lend its path) and unjudged (one solve
    from the parent's state at the design load, as a run with stability = "off" analyses),
    each timed by its parts, in one process."""
    from voxel.config import load

    from optimize.registry import backend_from_config

    cfg = load(run / "config.resolved.toml")
    model = cfg.build_model()
    alpha, margin = cfg.solver.load_factor, cfg.optimizer.stability_margin
    hist = rf.read_history(run / "history.csv")
    print(
        f"# {machine()}, {time.strftime('%Y-%m-%d %H:%M')}: the designs of {run}, {alpha:g}x, "
        f"margin {margin:g}"
    )
    print(
        "| fill (step) | judgement | total [s] | "
        + " | ".join(PARTS)
        + " | Newton / CG its | tangent products | verdict |"
    )
    print("|---|---|---|" + "---|" * len(PARTS) + "---|---|---|")
    for f in fills:
        row = min(hist[1:], key=lambda r: abs(float(r["volume_ratio"]) - f))
        k = int(row["step"])
        parent_m = model.with_solid(rf.design_of_step(run, k - 1, model))
        m = model.with_solid(rf.design_of_step(run, k, model))
        pv = stability.judge_path(backend_from_config(cfg), parent_m, alpha, margin=margin)
        out = {}
        for how in ("full", "fast"):
            # a fresh backend each: no set-up cached from another judgement
            bb = backend_from_config(cfg)
            # the run's backend has solved the parent
            bb.solve(parent_m, load_factor=alpha, initial=pv.response)
            out[how] = stability.judge_path(
                bb,
                m,
                alpha,
                start_mode=pv.mode_grid,
                margin=margin,
                parent=pv.path if how == "fast" else None,
                predict=how == "fast",
            )
        bb = backend_from_config(cfg)
        bb.solve(parent_m, load_factor=alpha, initial=pv.response)
        t = time.perf_counter()
        r = bb.solve(m, load_factor=alpha, initial=pv.response)
        unjudged = time.perf_counter() - t
        fill = m.design_solid_count / m.design_count
        for how, v in out.items():
            c = v.cost
            short = (
                " (short ramp)"
                if c.get("short")
                else (" (full ramp: parent not straight)" if how == "fast" else "")
            )
            print(
                f"| {fill:.3f} ({k}) | {how}{short} | {v.seconds:.2f} | "
                + " | ".join(f"{c[p]:.2f}" for p in PARTS)
                + (
                    f" | {c['newton']:.0f} / {c['krylov']:.0f} | {c['products']:.0f} | "
                    f"{v.summary()} |"
                )
            )
        print(
            f"| {fill:.3f} ({k}) | unjudged (one solve from the parent's state) | {unjudged:.2f} "
            f"| - | - | {unjudged:.2f} | - | - | "
            f"{r.info.get('newton_iterations', 0)} / {r.info.get('krylov_iterations', 0)} | - | C "
            f"= {r.compliance:.6g} J |"
        )
    return 0


def ties(run: Path, steps: list[int]) -> int:
    """Why a fast-judged run parts from a fully judged one: at each of ``steps`` of the run, the
    design judged in full and fast (its parent, the step before, judged first), the IESO removal
    each verdict's state ranks (the run's filter and rate), and how many voxels the two removals
    differ by."""
    from voxel.config import load

    from optimize import rules
    from optimize.registry import backend_from_config

    cfg = load(run / "config.resolved.toml")
    model = cfg.build_model()
    opt = cfg.optimizer
    alpha, margin = cfg.solver.load_factor, opt.stability_margin
    orbits = rules.orbit_labels(model.shape, model.symmetry)
    print(f"# {machine()}, {time.strftime('%Y-%m-%d %H:%M')}: the designs of {run}")
    print(
        "| step (fill) | C fast / full - 1 | energies: largest relative difference | removal of "
        "ceil(rate N) voxels: voxels that differ |"
    )
    print("|---|---|---|---|")
    for k in steps:
        b = backend_from_config(cfg)
        parent_m = model.with_solid(rf.design_of_step(run, k - 1, model))
        m = model.with_solid(rf.design_of_step(run, k, model))
        pv = stability.judge_path(b, parent_m, alpha, margin=margin)
        out = {}
        for how in ("full", "fast"):
            v = stability.judge_path(
                b,
                m,
                alpha,
                start_mode=pv.mode_grid,
                margin=margin,
                parent=pv.path if how == "fast" else None,
                predict=how == "fast",
            )
            e = b.design_energies(m, v.response)
            out[how] = (v, e, rules.sensitivity(e, opt.filter_radius, m.symmetry))
        (vf, ef, af), (vg, eg, ag) = out["fast"], out["full"]
        solid = m.solid
        n = rules.removal_count(
            int((solid & (m.kind == 0)).sum()),
            0,
            opt.removal_rate,
            opt.removal_mode,
            m.design_count,
        )
        sf, _ = rules.remove_lowest(af, solid, m.kind, n, orbits)
        sg, _ = rules.remove_lowest(ag, solid, m.kind, n, orbits)
        de = float(np.max(np.abs(ef - eg)[solid]) / np.max(np.abs(eg)[solid]))
        print(
            f"| {k} ({m.design_solid_count / m.design_count:.3f}) | "
            f"{vf.response.compliance / vg.response.compliance - 1:.2e} | {de:.2e} "
            f"| {int((sf != sg).sum())} of {n} "
            f"({'short ramp' if vf.cost.get('short') else 'full ramp'}) |"
        )
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=None)
    p.add_argument("--case", default=None, help="PROBLEM,SCALE,PAD,ALPHA,STEPS")
    p.add_argument(
        "--from",
        dest="start",
        default=None,
        help="a design file, 'small' (the case's small design) or 'full'",
    )
    p.add_argument(
        "--judgement",
        choices=("fast", "full", "shadow", "off"),
        default="shadow",
        help="off: stability = 'off' (the unjudged run, the baseline)",
    )
    p.add_argument("--load-factor", type=float, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument(
        "--budget",
        type=float,
        default=None,
        help="[optimizer] time_budget_s: end the run after this many seconds of steps",
    )
    p.add_argument("--fills", default="1.0,0.5,0.2,0.05")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an [optimizer] key, e.g. second_start=none (a TOML value)",
    )
    p.add_argument("-o", "--out", default=None)
    p.add_argument(
        "--split",
        default=None,
        help="a run folder: judge its designs at --fills in full, fast and unjudged, timed by part",
    )
    p.add_argument(
        "--ties",
        default=None,
        metavar="RUN",
        help=(
            "a run folder: at --steps, how many voxels the removals after the fast and the full "
            "verdicts differ by"
        ),
    )
    p.add_argument("--at", default="5,20,40", help="--ties: the steps")
    args = p.parse_args()
    if args.ties:
        return ties(Path(args.ties), [int(x) for x in args.at.split(",")])
    if args.split:
        return split(Path(args.split), [float(x) for x in args.fills.split(",") if x])
    if args.out is None:
        p.error("-o/--out is required")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.case:
        prob, scale, pad, alpha, steps = args.case.split(",")
        text = case_text(prob, float(scale), int(pad), float(alpha), int(steps))
    else:
        text = Path(args.config).read_text()
    cfg = load_text(text, args.config or "<case>")
    over = {"judgement": "full" if args.judgement == "full" else "fast"} | (
        {"stability": "off"} if args.judgement == "off" else {}
    )
    if args.load_factor is not None:
        cfg = dataclasses.replace(
            cfg, solver=dataclasses.replace(cfg.solver, load_factor=args.load_factor)
        )
    if args.steps is not None:
        over["steps"] = args.steps
    if args.budget is not None:
        over["time_budget_s"] = args.budget
    for kv in args.set:
        k, _, v = kv.partition("=")
        over[k] = tomllib.loads(f"x = {v}")["x"] if v[:1] in '0123456789-tf["' else v
    cfg = dataclasses.replace(cfg, optimizer=dataclasses.replace(cfg.optimizer, **over))
    initial = None
    if args.start == "small":
        prob, scale, pad = args.case.split(",")[:3]
        initial = small_design(prob, float(scale), int(pad), out / "small").solid
    elif args.start not in (None, "full"):
        initial = io.load_design(args.start).solid
    log = out / "judgements.jsonl"
    log.write_text("")
    full_judge = stability.judge_path
    step = [0]

    def judge(backend, model, alpha, start_mode=None, margin=1.0, parent=None, **kw):  # noqa: ANN001, ANN202
        v = full_judge(
            backend, model, alpha, start_mode=start_mode, margin=margin, parent=parent, **kw
        )
        row = {
            "step": step[0],
            "fill": model.design_solid_count / max(model.design_count, 1),
            "solid": int(model.solid_count),
            "fast" if parent is not None or args.judgement != "full" else "full": record(v),
        }
        if args.judgement == "shadow":
            w = full_judge(
                backend,
                model,
                alpha,
                start_mode=start_mode,
                margin=margin,
                parent=None,
                **(kw | {"predict": False}),
            )
            row["full"] = record(w)
            same = v.stable == w.stable and (
                v.stable
                or abs(v.failure_factor - w.failure_factor)
                <= stability.FAILURE_TOL * w.failure_factor
            )
            row["same"] = bool(same)
            row["safe"] = bool(same or (not v.stable and w.stable))
        with log.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
        step[0] += 1
        return v

    driver.judge_path = judge
    t0 = time.perf_counter()
    run = driver.run_in_folder(
        cfg, out / "run", initial_solid=initial, command=["benchmarks/judge_fast.py"]
    )
    wall = time.perf_counter() - t0
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    hist = rf.read_history(out / "run" / "history.csv")
    if args.judgement == "off":
        print(
            f"# {machine()}, {time.strftime('%Y-%m-%d %H:%M')}: {args.case or args.config}, "
            "stability off"
        )
        print(
            f"{len(hist)} designs, run {wall:.1f} s (steps' analyses "
            f"{sum(float(r['analysis_s']) for r in hist):.2f} s), "
            f"best step {run.best['step'] if run.best else None}, C "
            f"{run.best['compliance'] if run.best else float('nan'):.6g} J"
        )
        return 0
    judging = sum(float(r.get("judge_s") or 0.0) for r in hist)
    key = "fast" if args.judgement != "full" else "full"
    print(
        f"# {machine()}, {time.strftime('%Y-%m-%d %H:%M')}: {args.case or args.config}, judgement "
        f"{args.judgement}"
    )
    print(
        f"{len(rows)} designs, run {wall:.1f} s (steps' analyses "
        f"{sum(float(r['analysis_s']) for r in hist):.1f} s, judging {judging:.1f} s), "
        f"best step {run.best['step'] if run.best else None}, C "
        f"{run.best['compliance'] if run.best else float('nan'):.6g} J"
    )
    tot = {k: sum(r[key][k] for r in rows) for k in PARTS + WORK + ("s",)}
    print(
        "judgement total [s]: "
        + ", ".join(f"{k} {tot[k]:.1f}" for k in PARTS)
        + (
            f"; Newton its {tot['newton']:.0f}, CG its {tot['krylov']:.0f}, tangent products "
            f"{tot['products']:.0f}"
        )
    )
    lent = sum(r[key]["parent_points"] for r in rows)
    print(
        f"ramp points from the parent's state: {lent}, fallbacks: "
        f"{sum(r[key]['fallbacks'] for r in rows)}, designs lending: "
        f"{sum(r[key]['lends'] for r in rows)}"
    )
    for f in [float(x) for x in args.fills.split(",") if x]:
        r = min(rows, key=lambda r: abs(r["fill"] - f))
        c = r[key]
        print(
            f"fill {r['fill']:.3f} (step {r['step']}): {c['s']:.2f} s = "
            + " + ".join(f"{k} {c[k]:.2f}" for k in PARTS)
            + f"; {c['solves']} solves ({c['newton']:.0f} Newton / {c['krylov']:.0f} CG its), "
            f"{c['n_rates']} rates, {c['eigensolves']} eigen, {c['products']:.0f} products; "
            f"{c['parent_points']} points from the parent"
        )
    if args.judgement == "shadow":
        diff = [r for r in rows if not r["same"]]
        unsafe = [r for r in rows if not r["safe"]]
        print(
            f"verdicts: {len(rows) - len(diff)} of {len(rows)} the same; differences {len(diff)}, "
            f"on the unsafe side {len(unsafe)}"
        )
        for r in diff:
            print(
                f"  step {r['step']}: fast {r['fast']['stable']} {r['fast']['kind']} "
                f"{r['fast']['failure']}, full {r['full']['stable']} {r['full']['kind']} "
                f"{r['full']['failure']}"
            )
        dc = [
            abs(r["fast"]["C"] - r["full"]["C"]) / abs(r["full"]["C"])
            for r in rows
            if r["fast"]["stable"] and r["full"]["stable"]
        ]
        dm = [
            abs(r["fast"]["mu"] - r["full"]["mu"])
            for r in rows
            if r["fast"]["mu"] is not None and r["full"]["mu"] is not None
        ]
        if dc:
            print(
                f"stable both ways: C at the design load differs by at most {max(dc):.2e} "
                f"(relative); lowest eigenvalue by at most {max(dm) if dm else 0:.2e}"
            )
        fs = sum(r["fast"]["s"] for r in rows)
        ws = sum(r["full"]["s"] for r in rows)
        print(
            f"judging in the same run: fast {fs:.1f} s, full {ws:.1f} s "
            f"({ws / max(fs, 1e-9):.2f}x; the full one's set-up is cached by then)"
        )
        return 1 if unsafe else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
