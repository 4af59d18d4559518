"""The stability rule across scales and loads: does finite-deformation CA-IESO find a certified
design?

For each scale of the top-loaded clamped beam: the load pad by the pad rule
(:func:`validation.cases.choose_pad`, stretch >= 0.8 at Case 2's 2.324x), its small design and
that design's judged failure load ``F``.  For each ratio ``r``: CA-IESO from the small design
at ``r F`` (lambda = lambda_CA = 0.01, the stability rule) with the ``--long`` budget, read off
at each shorter budget of ``--budgets`` (a run of budget ``B`` analyses exactly steps 0..B of
it: the budget only ends a run); the run stops after the first budget if a stable design at the
target exists by then (the longer budget is not needed).  Each budget's best stable design at
the target is certified (HMPS and FEM-TL); a case *holds* when both margins are >= 1 with the
volume at the target.

With ``[optimizer] second_start = "corridor"`` (the default) a run that ends with no design at
the target carrying the load goes on from the load-to-support corridors for the same budget
(docs/optimize.md): a budget of ``B`` is then ``B`` steps per start, and only the whole run's
budget (``--long``) can be read off it (``--budgets`` shorter than it read the first start only).

    python benchmarks/stability_sweep.py [--scales 0.25,0.3,0.35,0.4] [--ratios 1.2,1.394,1.6,2.0]
        [--budgets 112] [--long 224] [--out runs/bench-sweep] [--rule stability] [--start
        small|corridor]

``--combine FIRST SECOND`` prints the two-start rule's table from the two. ``--start corridor`` runs
each case from :func:`optimize.rules.corridor_start` instead, with no
second start: exactly the second start of a run whose first start missed (the driver resets the
rule's whole state there), to be read beside a first-start sweep.

Resumable: the records already in ``OUT/sweep.jsonl`` are skipped, a run folder with a
checkpoint of the same run is resumed.  ``OUT/sweep.md`` is the table (rewritten after each case).

**The same sweep through** ``hmps-topopt sweep`` (issue 27): ``--write-sweep FILE --pads DIRS``
writes the sweep file of the two-start table (``benchmarks/stability_sweep.toml``): one
``[[point]]`` per case, the case's configuration (:func:`validation.cases.case_text`, ``steps``
= the budget per start, the two-start rule being the driver's default), its pad and load factor
``ratio x F`` (``F`` the small design's judged failure, read from the pad rule's
``choice.json`` in ``DIRS``; the product is computed as this script's own loop computes it,
so the load is the same double), and the small design as ``optimizer.initial`` (copied beside
the sweep file).  ``--from-sweep DIR`` prints the table of the sweep folder ``DIR`` (its
points' run folders: history, checkpoint, certificate), in the layout of ``--combine``::

    python benchmarks/stability_sweep.py --write-sweep benchmarks/stability_sweep.toml --pads
    runs/bench-sweep,runs/bench-sweep-b
    hmps-topopt sweep benchmarks/stability_sweep.toml -o runs/stability-sweep --workers 2
    python benchmarks/stability_sweep.py --from-sweep runs/stability-sweep [--sweep-file
    benchmarks/stability_sweep.toml]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
from _common import machine

from voxel import io
from voxel.config import load_text

from optimize import rules
from optimize.certify import certify
from optimize.driver import run_in_folder

from validation.cases import CASE2, case_text, choose_pad, small_design_of


def stop_after(short: int):  # noqa: ANN201
    """A ``stop_when`` for :func:`optimize.driver.run_in_folder`: end the run after ``short``
    steps when a stable design at the target exists by then (a run of budget ``short`` would
    have ended there with that design as its best)."""

    def stop(opt) -> str:  # noqa: ANN001
        if opt.step > short and any(t["step"] <= short and t.get("stable") for t in opt.targets):
            return f"stopped after {short} steps: a stable design at the target by then"
        return ""

    return stop


def smallest_stable(folder: Path, budget: int, n_design: int) -> dict:
    """The smallest stable design among steps 0..budget of a run (its volume ratio and step)."""
    from optimize import runfolder as rf

    r = rf.smallest_stable(rf.read_history(folder / "history.csv"), budget)
    if r is None:
        return {"smallest_stable_volume": None, "smallest_stable_step": None}
    return {
        "smallest_stable_volume": int(r["design_solid"]) / n_design,
        "smallest_stable_step": int(r["step"]),
    }


def outcome(run, budget: int, alpha: float, out: Path) -> dict:  # noqa: ANN001
    """The best stable design at the target among steps 0..budget of ``run``, certified."""
    whole = budget >= run.opt.steps  # the whole run: both starts
    within = [t for t in run.targets if whole or t["step"] <= budget]
    pool = [t for t in within if t.get("stable") and t["converged"]]
    rec = {
        "budget": budget,
        "designs_at_target": len(within),
        "second_from": run.second_from if whole else None,
        "stable_at_target": len(pool),
        "best_step": None,
        "best_C": None,
        "margin_hmps": None,
        "margin_fem": None,
        "holds": False,
    }
    if not pool:  # the misses: how near the target the stable designs came
        fails = [t["failure_load_factor"] for t in within if t.get("failure_load_factor")]
        rec["best_failure_ratio"] = max(fails) / alpha if fails else None
        rec.update(smallest_stable(run.run, run.step if whole else budget, run.n_design))
        return rec
    best = min(pool, key=lambda t: t["compliance"])
    d = run.model.with_solid(io.load_design(run.run / best["file"]).solid)
    cert = (
        run.certificate
        if run.best is not None and run.best["step"] == best["step"] and run.certificate is not None
        else certify(d, alpha, name=f"step {best['step']}", out=out / f"cert-{budget}")
    )
    rec.update(
        best_step=best["step"],
        best_C=best["compliance"],
        volume=d.design_solid_count / int(np.count_nonzero(d.kind == 0)),
        margin_hmps=cert.margin_hmps,
        margin_fem=cert.margin_fem,
        holds=bool(cert.margin_hmps >= 1.0 and cert.margin_fem >= 1.0),
        cert_s=sum(cert.seconds.values()),
    )
    return rec


def table(records: list[dict], budgets: list[int]) -> str:
    """The markdown table of the sweep."""
    lines = [
        "| scale | pad | small design fails at | ratio | load | "
        + " | ".join(f"{b} steps: best C [J] (step), margins HMPS / FEM" for b in budgets)
        + " | run [s] | judging share |",
        "|---|---|---|---|---|" + "---|" * len(budgets) + "---|---|",
    ]
    for r in records:
        cells = []
        for o in r["outcomes"]:
            if o["best_step"] is None:
                v = o.get("smallest_stable_volume")
                cells.append(
                    "**miss**: no stable design at the target"
                    + (
                        f"; the smallest stable one {v:.3f} (step {o['smallest_stable_step']})"
                        if v
                        else ""
                    )
                )
            else:
                mark = "" if o["holds"] else "**miss** "
                second = o.get("second_from")
                where = (
                    ""
                    if second is None
                    else (
                        f", second start (step {second})"
                        if o["best_step"] >= second
                        else f", first start (second from {second})"
                    )
                )
                cells.append(
                    f"{mark}{o['best_C']:.4g} ({o['best_step']}{where}), {o['margin_hmps']:.3f} / "
                    f"{o['margin_fem']:.3f}"
                )
        timing = (
            f" | {r['wall_s']:.0f} | {r['judging_share']:.2f} |"
            if r["judging_share"] <= 1
            else " | - (resumed) | - |"
        )
        lines.append(
            f"| {r['scale']:g} | {r['pad']} | {r['small_failure']:.5g}x | {r['ratio']:g} | "
            f"{r['load']:.5g}x | " + " | ".join(cells) + timing
        )
    held = {
        b: sum(1 for r in records for o in r["outcomes"] if o["budget"] == b and o["holds"])
        for b in budgets
    }
    lines += [
        "",
        "Certified (margin >= 1 by HMPS and FEM-TL, volume at the target): "
        + ", ".join(f"{held[b]} of {len(records)} within {b} steps" for b in budgets),
    ]
    return "\n".join(lines)


def first_start_time(folder: Path, budget: int) -> tuple[float, float]:
    """A run's time over steps 0..budget from its history (total and judging, s)."""
    from optimize import runfolder as rf

    rows = [r for r in rf.read_history(folder / "history.csv") if int(r["step"]) <= budget]
    judging = sum(float(r["analysis_s"] or 0.0) for r in rows)
    return judging + sum(
        float(r["update_s"] or 0.0) + float(r["output_s"] or 0.0) for r in rows
    ), judging


def _records(dirs: list[Path]) -> dict:
    """The ``sweep.jsonl`` records of the folders ``dirs`` by (scale, ratio), each with its folder
    (``dir``)."""
    out = {}
    for d in dirs:
        for line in (d / "sweep.jsonl").read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                out[(r["scale"], r["ratio"])] = r | {"dir": d}
    return out


def _miss_cell(near: dict) -> str:
    """A first start that missed: its smallest stable design (:func:`smallest_stable`), where it has
    one."""
    v = near["smallest_stable_volume"]
    return "miss" + (
        f": smallest stable {v:.3f} (step {near['smallest_stable_step']})" if v else ""
    )


def _best_cell(best: dict, holds: bool) -> str:
    """The rule's best: C [J] (step), margins HMPS / FEM, marked where it does not hold."""
    return ("" if holds else "**miss** ") + (
        f"{best['best_C']:.4g} ({best['best_step']}), {best['margin_hmps']:.3f} / "
        f"{best['margin_fem']:.3f}"
    )


def combine(first: list[Path], second: list[Path], budget: int) -> str:
    """The two-start rule's table from a first-start sweep (read at ``budget``) and a
    ``--start corridor`` sweep (the second start alone, which the driver's second start equals
    design for design: docs/optimize.md): a case holds at the first start's ``budget`` or, where
    it missed, by the second start's run."""

    a, b = _records(first), _records(second)
    lines = [
        "| scale | pad | small design fails at | ratio | load | first start, "
        + f"{budget} steps | second start (corridors), {budget} steps | "
        "the rule: best C [J] (step), margins HMPS / FEM | run [s] (judging share) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    held = 0
    for key in sorted(a):
        r = a[key]
        o = next(o for o in r["outcomes"] if o["budget"] == budget)
        folder = r["dir"] / f"ca-{r['scale']:g}-{r['ratio']:g}-{r['rule']}-{r['long']}"
        t1, j1 = first_start_time(folder, budget)
        if o["holds"]:
            first, second, best, t, j = (
                f"{o['best_C']:.4g} ({o['best_step']}), {o['margin_hmps']:.3f} / "
                f"{o['margin_fem']:.3f}",
                "not needed",
                o,
                t1,
                j1,
            )
        else:
            n_design = json.loads((folder / "meta.json").read_text())["design_voxels"]
            # from the history: older records lack it
            near = smallest_stable(folder, budget, n_design)
            first = _miss_cell(near)
            c = b.get(key)
            if c is None:
                second, best, t, j = "not run", None, t1, j1
            else:
                best = dict(c["outcomes"][-1])
                best["best_step"] = (
                    None if best["best_step"] is None else best["best_step"] + budget + 1
                )
                second = "holds" if best["holds"] else "miss"
                t, j = t1 + c["wall_s"], j1 + c["judging_share"] * c["wall_s"]
        if best is None or best["best_step"] is None:
            cell = "**miss**"
        else:
            held += bool(best["holds"])
            cell = _best_cell(best, bool(best["holds"]))
        lines.append(
            f"| {r['scale']:g} | {r['pad']} | {r['small_failure']:.5g}x | {r['ratio']:g} | "
            f"{r['load']:.5g}x | {first} | {second} | {cell} | {t:.0f} ({j / max(t, 1e-9):.2f}) |"
        )
    lines += [
        "",
        f"Certified (margin >= 1 by HMPS and FEM-TL, volume at the target): {held} of {len(a)} "
        f"within {budget} steps per start",
    ]
    return "\n".join(lines)


#: The expected run time of each case, s (the two-start table of benchmarks/RESULTS.md, one
#: thread): the sweep file lists the cases longest first, so that the workers of a Dask sweep,
#: which take the points in the file's order, end together (longest-processing-time-first).
TABLE_RUN_S = {
    (0.25, 1.2): 108,
    (0.25, 1.394): 68,
    (0.25, 1.6): 327,
    (0.25, 2.0): 290,
    (0.3, 1.2): 179,
    (0.3, 1.394): 451,
    (0.3, 1.6): 383,
    (0.3, 2.0): 366,
    (0.35, 1.2): 246,
    (0.35, 1.394): 528,
    (0.35, 1.6): 614,
    (0.35, 2.0): 612,
    (0.4, 1.2): 212,
    (0.4, 1.394): 566,
    (0.4, 1.6): 729,
    (0.4, 2.0): 615,
}


def write_sweep(
    path: Path,
    pads: list[Path],
    scales: list[float],
    ratios: list[float],
    budget: int,
    rule: str = "stability",
) -> list[dict]:
    """Write the sweep file of the two-start sweep (``hmps-topopt sweep``) and copy the small
    designs beside it.

    Parameters
    ----------
    path : Path
        The sweep file to write; the small designs go to ``path.with_suffix('')/small-S.npz``.
    pads : list of Path
        Folders holding ``pad-S/choice.json`` (the pad rule's choice: the pad and the small
        design's failure load factor ``F``) and ``pad-S/small-padW/best.npz`` for each scale ``S``.
    scales, ratios : list of float
        The cases: every scale with every ratio (load factor ``ratio x F``, dimensionless: a
        multiple of the problem's 15 N reference load).
    budget : int
        CA-IESO steps per start (``[optimizer] steps``).

    Returns
    -------
    list of dict
        The points written: scale, pad, F, ratio, load.
    """
    import shutil

    starts = path.with_suffix("")
    starts.mkdir(parents=True, exist_ok=True)
    points = []
    for scale in scales:
        found = [
            d / f"pad-{scale:g}" for d in pads if (d / f"pad-{scale:g}" / "choice.json").exists()
        ]
        if not found:
            raise SystemExit(f"no pad-{scale:g}/choice.json in {', '.join(map(str, pads))}")
        choice = json.loads((found[0] / "choice.json").read_text())["choice"]
        width, failure = int(choice["width"]), float(choice["small_failure"])
        design = starts / f"small-{scale:g}.npz"
        shutil.copyfile(found[0] / f"small-pad{width}" / "best.npz", design)
        for ratio in ratios:
            points.append(
                {
                    "scale": scale,
                    "pad": width,
                    "small_failure": failure,
                    "ratio": ratio,
                    "load": ratio * failure,  # as main()'s alpha
                    "initial": f"{starts.name}/{design.name}",
                    "source": str(found[0]),
                }
            )
    points.sort(key=lambda q: -TABLE_RUN_S.get((q["scale"], q["ratio"]), 0))
    # the configuration of every case but its model's scale and pad, its load and its start
    base = load_text(case_text("clamped_beam", 0.25, 0, 1.0, budget, rule))
    lines = [
        "# The stability sweep with the two-start rule (benchmarks/RESULTS.md), as a sweep file of",
        "# hmps-topopt sweep; written by: python benchmarks/stability_sweep.py --write-sweep "
        + str(path)
        + " --pads "
        + ",".join(map(str, pads)),
        "#",
        "# Each case: the top-loaded clamped beam at `scale`, its load pad (`load_width`, the pad "
        "rule's",
        "# choice at Case 2's 2.324x), CA-IESO with the stability rule (lambda = lambda_CA = "
        "0.01) from",
        f"# the small design (optimizer.initial, copied from the pad folders) for {budget} steps "
        "per start (the",
        "# second start from the corridors where the first ends with no design at the target "
        "carrying",
        "# its load: the driver's default), judged, the best certified.  The load factor is",
        "# ratio x F, F the small design's judged failure (choice.json), the product in double",
        "# precision as stability_sweep.py computes it:",
        "#",
    ]
    for q in sorted(points, key=lambda q: (q["scale"], q["ratio"])):
        lines.append(
            f"#   scale {q['scale']:g}, pad {q['pad']}: {q['ratio']:g} x {q['small_failure']!r} = "
            f"{q['load']!r}"
        )
    lines += [
        "#",
        "# The points are listed longest first (the run times of the committed table), so that two",
        "# workers end together.",
        "",
        "[base.model]",
        'problem = "clamped_beam"',
        'load_edge = "top"',
        "",
        "[base.solver]",
        f'backend = "{base.solver.backend}"',
        "",
        "[base.optimizer]",
        f'preset = "{base.optimizer.preset}"',
        f"volume_ratio = {base.optimizer.volume_ratio!r}",
        f"removal_rate = {base.optimizer.removal_rate!r}",
        f"ca_rate = {base.optimizer.ca_rate!r}",
        f"filter_radius = {base.optimizer.filter_radius!r}",
        f"history_average = {str(base.optimizer.history_average).lower()}",
        f"steps = {budget}",
        "stop_on_repeat = false",
        f'update_rule = "{rule}"',
        'second_start = "corridor"',
        "",
    ]
    for q in points:
        lines += [
            "[[point]]",
            f'"model.scale" = {q["scale"]!r}',
            f'"model.load_width" = {q["pad"]}',
            f'"solver.load_factor" = {q["load"]!r}',
            f'"optimizer.initial" = "{q["initial"]}"',
            "",
        ]
    path.write_text("\n".join(lines))
    return points


def case_of(values: dict, starts: dict[float, float]) -> tuple[float, float]:
    """A sweep point's (scale, ratio): the ratio is its load over the small design's failure at its
    scale, rounded to 4 digits."""
    scale = float(values["model.scale"])
    return scale, round(float(values["solver.load_factor"]) / starts[scale], 4)


def from_sweep(out: Path, sweep_file: Path, budget: int | None = None) -> tuple[str, list[dict]]:
    """The two-start table of a finished (or partial) ``hmps-topopt sweep`` of :func:`write_sweep`'s
    file.

    Each point's run folder gives: the first start's best over steps ``0..budget`` (from
    ``history.csv``; or its smallest stable design where none at the target was stable), where
    the second start began (``checkpoint.npz``'s ``second_from``), the run's best and its
    certificate (``certificate.json``: margins by HMPS and FEM-TL), and the run's own time
    (``checkpoint.npz``'s times summed: analysis, update, output, s) with the judging share.

    Parameters
    ----------
    out : Path
        The sweep folder (``-o`` of ``hmps-topopt sweep``).
    sweep_file : Path
        The sweep file it ran (its points, in order; the small designs' failure loads are read
        from its header comment lines ``scale S, pad W: R x F = L``).
    budget : int, optional
        Steps per start (default: the points' ``[optimizer] steps``).

    Returns
    -------
    text : str
        The markdown table (rows by scale, then ratio) and the certified count.
    records : list of dict
        One per point: scale, ratio, status, best_step, best_C, margins, second_from, wall_s.
    """
    from optimize import runfolder as rf
    from optimize.sweep import load_sweep

    sw = load_sweep(sweep_file)
    failure = {}
    for line in sweep_file.read_text().splitlines():
        if line.startswith("#   scale "):
            head, rest = line[len("#   scale ") :].split(":", 1)
            failure[float(head.split(",")[0])] = (
                int(head.split("pad")[1]),
                float(rest.split("x")[1].split("=")[0]),
            )
    recs = []
    for p in sw.points:
        folder = out / "points" / p.name
        scale = float(p.values["model.scale"])
        pad, f = failure[scale]
        load = float(p.values["solver.load_factor"])
        b = budget or p.config.optimizer.steps
        rec = {
            "scale": scale,
            "pad": pad,
            "small_failure": f,
            "ratio": round(load / f, 4),
            "load": load,
            "point": p.name,
            "status": "pending",
        }
        recs.append(rec)
        if (folder / "failed.json").exists():
            rec |= {
                "status": "failed",
                "error": json.loads((folder / "failed.json").read_text()).get("error", ""),
            }
            continue
        if not (folder / rf.CHECKPOINT).exists():
            continue
        state, _, _ = rf.load_checkpoint(folder / rf.CHECKPOINT)
        times = state.get("times", {})
        run_s = sum(float(times.get(k, 0.0)) for k in ("analysis", "update", "output"))
        hist = rf.read_history(folder / "history.csv")
        second = state.get("second_from")
        rec |= {
            "status": "done" if state.get("finished") else "running or stopped",
            "steps": len(hist),
            "second_from": second,
            "wall_s": run_s,
            "judging_share": float(times.get("analysis", 0.0)) / max(run_s, 1e-9),
        }
        n_design = json.loads((folder / "meta.json").read_text())["design_voxels"]
        if second is None or not state.get("finished"):
            rec["smallest_first"] = smallest_stable(folder, b, n_design)
        else:
            rec["smallest_first"] = smallest_stable(folder, second - 1, n_design)
        best = state.get("best")
        if best is not None:
            rec |= {"best_step": int(best["step"]), "best_C": float(best["compliance"])}
        cert = folder / "certificate.json"
        if cert.exists() and state.get("finished"):
            c = json.loads(cert.read_text())
            rec |= {
                "margin_hmps": float(c["margin_hmps"]),
                "margin_fem": float(c["margin_fem"]),
                "holds": bool(c["margin_hmps"] >= 1.0 and c["margin_fem"] >= 1.0),
            }
        # the steps are done, the certificate not yet
        elif best is not None and state.get("finished"):
            rec["status"] = "certifying"
    lines = [
        "| scale | pad | small design fails at | ratio | load | first start, "
        f"{budget or 'budget'} steps | second start (corridors) | "
        "the rule: best C [J] (step), margins HMPS / FEM | run [s] (judging share) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    held = 0
    for r in sorted(recs, key=lambda r: (r["scale"], r["ratio"])):
        head = (
            f"| {r['scale']:g} | {r['pad']} | {r['small_failure']:.5g}x | {r['ratio']:g} | "
            f"{r['load']:.5g}x | "
        )
        if r["status"] != "done":
            lines.append(
                head + f"{r['status']} | | | |"
                if r["status"] != "failed"
                else head + f"failed: {r['error']} | | | |"
            )
            continue
        cell = "**miss**" if r.get("best_step") is None else _best_cell(r, bool(r.get("holds")))
        held += bool(r.get("holds"))
        if r["second_from"] is None:
            first, second = cell, "not needed"
        else:
            near = r["smallest_first"]
            first = _miss_cell(near)
            second = f"from step {r['second_from']}: " + ("holds" if r.get("holds") else "miss")
        lines.append(
            head + f"{first} | {second} | {cell} | {r['wall_s']:.0f} ({r['judging_share']:.2f}) |"
        )
    done = sum(r["status"] == "done" for r in recs)
    lines += [
        "",
        f"Certified (margin >= 1 by HMPS and FEM-TL, volume at the target): {held} of {len(recs)}"
        + (f" ({done} of {len(recs)} points done)" if done < len(recs) else "")
        + f" within {budget or 'the budget'} steps per start",
    ]
    return "\n".join(lines), recs


def against(recs: list[dict], first: list[Path], second: list[Path], budget: int) -> str:
    """Each case of :func:`from_sweep`'s ``recs`` beside the committed two-start table's source
    records (``first``: the first-start sweep folders read at ``budget``; ``second``: the
    ``--start corridor`` folders, steps renumbered from ``budget + 1``): best C [J] and its step,
    both margins, and whether they are the same numbers (the same doubles)."""

    a, b = _records(first), _records(second)
    lines = [
        "| scale | ratio | committed: best C [J] (step), margins HMPS / FEM | sweep: best C [J] "
        "(step), margins | same C | same step | C: sweep / committed - 1 |",
        "|---|---|---|---|---|---|---|",
    ]
    same = 0
    for r in sorted(recs, key=lambda r: (r["scale"], r["ratio"])):
        key = (r["scale"], r["ratio"])
        o = next(o for o in a[key]["outcomes"] if o["budget"] == budget)
        if not o["holds"] and key in b:
            o = dict(b[key]["outcomes"][-1])
            o["best_step"] = None if o["best_step"] is None else o["best_step"] + budget + 1
        old = (
            "-"
            if o.get("best_step") is None
            else (
                f"{o['best_C']!r} ({o['best_step']}), {o['margin_hmps']:.4f} / "
                f"{o['margin_fem']:.4f}"
            )
        )
        if r["status"] != "done" or r.get("best_step") is None:
            lines.append(f"| {r['scale']:g} | {r['ratio']:g} | {old} | {r['status']} | | | |")
            continue
        new = f"{r['best_C']!r} ({r['best_step']}), {r['margin_hmps']:.4f} / {r['margin_fem']:.4f}"
        c_same, s_same = o.get("best_C") == r["best_C"], o.get("best_step") == r["best_step"]
        same += c_same and s_same
        ratio = f"{r['best_C'] / o['best_C'] - 1.0:+.1e}" if o.get("best_C") else "-"
        lines.append(
            f"| {r['scale']:g} | {r['ratio']:g} | {old} | {new} | {'yes' if c_same else 'no'} | "
            f"{'yes' if s_same else 'no'} | {ratio} |"
        )
    lines += [
        "",
        f"The same best C (to the bit) and step: {same} of "
        f"{sum(r['status'] == 'done' for r in recs)} finished cases",
    ]
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scales", default="0.25,0.3,0.35,0.4")
    p.add_argument("--ratios", default="1.2,1.394,1.6,2.0")
    p.add_argument("--budgets", default="112", help="shorter budgets read off each long run")
    p.add_argument("--long", type=int, default=224, help="the runs' step budget")
    p.add_argument("--rule", default="stability", choices=("stability", "paper"))
    p.add_argument("--out", default="runs/bench-sweep")
    p.add_argument(
        "--start",
        default="small",
        choices=("small", "corridor"),
        help="the start of each run (corridor: the second start alone)",
    )
    p.add_argument(
        "--combine",
        nargs=2,
        metavar=("FIRST", "SECOND"),
        help="print the two-start table from first-start sweep folders and "
        "--start corridor sweep folders (comma-separated lists) at the first budget, and exit",
    )
    p.add_argument(
        "--write-sweep",
        type=Path,
        metavar="FILE",
        help="write the sweep file of the two-start sweep (hmps-topopt sweep) at --budgets' "
        "first budget per start, its loads from the pad folders --pads, and exit",
    )
    p.add_argument(
        "--pads",
        default="runs/bench-sweep,runs/bench-sweep-b",
        help="folders with pad-S/choice.json (comma-separated; --write-sweep)",
    )
    p.add_argument(
        "--from-sweep",
        type=Path,
        metavar="DIR",
        help=(
            "print the two-start table of the sweep folder DIR (hmps-topopt sweep -o DIR), and exit"
        ),
    )
    p.add_argument(
        "--sweep-file",
        type=Path,
        default=Path(__file__).with_name("stability_sweep.toml"),
        help="the sweep file DIR ran (--from-sweep)",
    )
    p.add_argument("--json", type=Path, help="also write --from-sweep's records as JSON")
    p.add_argument(
        "--against",
        nargs=2,
        metavar=("FIRST", "SECOND"),
        help="with --from-sweep: compare each case with the committed table's "
        "first-start and --start corridor sweep folders (comma-separated lists, as --combine)",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args()
    if args.write_sweep:
        pts = write_sweep(
            args.write_sweep,
            [Path(x) for x in args.pads.split(",")],
            [float(x) for x in args.scales.split(",")],
            [float(x) for x in args.ratios.split(",")],
            int(args.budgets.split(",")[0]),
            args.rule,
        )
        print(f"{args.write_sweep}: {len(pts)} points")
        return 0
    if args.from_sweep:
        text, recs = from_sweep(args.from_sweep, args.sweep_file, int(args.budgets.split(",")[0]))
        print(text)
        if args.against:
            print(
                "\n"
                + against(
                    recs,
                    [Path(x) for x in args.against[0].split(",")],
                    [Path(x) for x in args.against[1].split(",")],
                    int(args.budgets.split(",")[0]),
                )
            )
        if args.json:
            args.json.write_text(json.dumps(recs, indent=1))
        return 0
    if args.combine:
        print(
            combine(
                [Path(x) for x in args.combine[0].split(",")],
                [Path(x) for x in args.combine[1].split(",")],
                int(args.budgets.split(",")[0]),
            )
        )
        return 0
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s: %(message)s",
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    budgets = sorted({int(b) for b in args.budgets.split(",") if b} | {args.long})
    jl = out / "sweep.jsonl"
    records = (
        [json.loads(x) for x in jl.read_text().splitlines() if x.strip()] if jl.exists() else []
    )
    done = {
        (r["scale"], r["ratio"], r["rule"], r["long"], r.get("start", "small")) for r in records
    }
    for scale in (float(x) for x in args.scales.split(",")):
        pad = None
        for ratio in (float(x) for x in args.ratios.split(",")):
            if (scale, ratio, args.rule, args.long, args.start) in done:
                continue
            if pad is None:
                pad = choose_pad("clamped_beam", scale, out / f"pad-{scale:g}", ratio=CASE2)
                print(
                    f"scale {scale:g}: pad {pad.width}, small design fails at "
                    f"{pad.small_failure:.6g}x ({pad.small_failure_kind}), stretch "
                    f"{pad.stretch:.3f} at {pad.load:.6g}x",
                    flush=True,
                )
                small = small_design_of(pad, out / f"pad-{scale:g}")
            alpha = ratio * pad.small_failure
            t = time.perf_counter()
            text = case_text("clamped_beam", scale, pad.width, alpha, args.long, args.rule)
            start, tail = small.solid, ""
            if args.start == "corridor":
                text, tail = text + 'second_start = "none"\n', "-corridor"
                # the driver's
                n_target = int(
                    np.ceil(load_text(text).optimizer.volume_ratio * small.design_count - 1e-9)
                )
                start = rules.corridor_start(
                    small.kind,
                    small.loads,
                    small.fixed,
                    n_target,
                    rules.orbit_labels(small.shape, small.symmetry),
                )
            cfg = load_text(text, f"<sweep {scale:g} {ratio:g}>")
            run = run_in_folder(
                cfg,
                out / f"ca-{scale:g}-{ratio:g}-{args.rule}-{args.long}{tail}",
                start,
                sys.argv,
                resume=True,
                stop_when=stop_after(budgets[0]),
            )
            wall = time.perf_counter() - t
            run_s = sum(run.times.values())
            outcomes = []
            for b in budgets:
                # the run stopped at the first budget that holds
                if outcomes and outcomes[-1]["holds"]:
                    outcomes.append(dict(outcomes[-1], budget=b, not_needed=True))
                else:
                    outcomes.append(outcome(run, b, alpha, run.run))
            rec = {
                "machine": machine(),
                "date": time.strftime("%Y-%m-%d %H:%M"),
                "scale": scale,
                "ratio": ratio,
                "rule": args.rule,
                "long": args.long,
                "start": args.start,
                "pad": pad.width,
                "small_failure": pad.small_failure,
                "stretch": pad.stretch,
                "load": alpha,
                "steps_run": run.step,
                "stop": run.stop_reason,
                # the run's own time, summed over its resumes (checkpointed), and this process's
                "wall_s": run_s,
                "process_s": wall,
                "judging_share": run.times["analysis"] / max(run_s, 1e-9),
                "outcomes": outcomes,
            }
            records.append(rec)
            with jl.open("a") as f:
                f.write(json.dumps(rec) + "\n")
            print(json.dumps(rec), flush=True)
            (out / "sweep.md").write_text(table(records, budgets) + "\n")
    print(table(records, budgets))
    return 0


if __name__ == "__main__":
    sys.exit(main())
