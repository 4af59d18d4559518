"""What a validation study returns: checks with their tolerances, figures and raw numbers."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

from optimize import runfolder as rf

if TYPE_CHECKING:  # pragma: no cover
    from optimize.certify import Certificate
    from optimize.driver import CAIESO


@dataclass(frozen=True)
class Check:
    """One comparison.

    Attributes
    ----------
    study, quantity : str
        Where it comes from and what is compared.
    ours, reference : float
        Our number and the independent truth (closed form, the other backend, the paper).
    tolerance : float or None
        Allowed relative difference (``kind = "rel"``), or the minimum (``kind = "min"``);
        None for an informative comparison without a verdict (``kind = "info"``).
    kind : {"rel", "min", "max", "info"}
    why : str
        The justification of the tolerance, or what the comparison means.
    """

    study: str
    quantity: str
    ours: float
    reference: float
    tolerance: float | None
    kind: str
    why: str

    @property
    def rel_diff(self) -> float:
        """``ours / reference - 1`` (nan for a zero reference)."""
        return self.ours / self.reference - 1.0 if self.reference else math.nan

    @property
    def passed(self) -> bool | None:
        """The verdict (None for ``info``)."""
        if self.kind == "rel":
            return bool(abs(self.rel_diff) <= self.tolerance)
        if self.kind == "min":
            return bool(self.ours >= self.tolerance)
        if self.kind == "max":
            return bool(self.ours <= self.tolerance)
        return None

    def record(self) -> dict[str, Any]:
        """As a JSON-ready dict (with the verdict)."""
        return asdict(self) | {"rel_diff": self.rel_diff, "passed": self.passed}


def rel(study: str, quantity: str, ours: float, reference: float, tol: float, why: str) -> Check:
    """A relative-difference check."""
    return Check(study, quantity, float(ours), float(reference), tol, "rel", why)


def at_least(study: str, quantity: str, ours: float, minimum: float, why: str) -> Check:
    """``ours >= minimum``."""
    return Check(study, quantity, float(ours), float(minimum), minimum, "min", why)


def at_most(study: str, quantity: str, ours: float, maximum: float, why: str) -> Check:
    """``ours <= maximum``."""
    return Check(study, quantity, float(ours), float(maximum), maximum, "max", why)


def info(study: str, quantity: str, ours: float, reference: float, why: str) -> Check:
    """A comparison reported without a verdict (e.g. against the paper's own numbers)."""
    return Check(study, quantity, float(ours), float(reference), None, "info", why)


@dataclass
class StudyResult:
    """A study's checks, figures (paths relative to the report folder) and data."""

    name: str
    checks: list[Check] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    scale: str = ""  # the scale it ran at (set by the report runner)
    date: str = ""  # when it finished, ISO format (set by the report runner)
    # markdown lines the report prints after the checks (tables)
    text: list[str] = field(default_factory=list)

    @classmethod
    def from_record(cls, rec: dict[str, Any]) -> StudyResult:
        """Rebuild a study from its ``results.json`` entry."""
        keys = ("study", "quantity", "ours", "reference", "tolerance", "kind", "why")
        nan = lambda v: math.nan if v is None else v  # noqa: E731 (results.json writes NaN as null)
        checks = [
            Check(**{k: (nan(c[k]) if k in ("ours", "reference") else c[k]) for k in keys})
            for c in rec["checks"]
        ]
        return cls(
            rec["name"],
            checks,
            list(rec.get("figures", [])),
            dict(rec.get("data", {})),
            float(rec.get("seconds", 0.0)),
            rec.get("scale", ""),
            rec.get("date", ""),
            list(rec.get("text", [])),
        )

    @property
    def failed(self) -> list[Check]:
        """Checks that did not pass."""
        return [c for c in self.checks if c.passed is False]


# -- the checks of a finite-deformation run -----------------------------------------------------
def _uncertified(
    res: StudyResult,
    what: str,
    run: CAIESO,
    alpha: float,
    key: str,
    cut_short: str,
    times: dict[str, Any],
) -> None:
    """The checks of a run with no certificate (no design at the target carried the load): the
    failing row (or, with ``cut_short``, an info row), how near it came, its time."""
    if cut_short and run.best is None:
        res.checks.append(
            info(
                res.name,
                f"{what}: a design at the target that carries the load within its time budget",
                0.0,
                1.0,
                cut_short,
            )
        )
    else:
        res.checks.append(
            at_least(
                res.name,
                f"{what}: a design at the target that carries the load",
                0.0,
                1.0,
                "the run judged every design on its loading path; none at the target carried "
                "the load",
            )
        )
    fails = [t["failure_load_factor"] for t in run.targets if t.get("failure_load_factor")]
    stable = [r for r in rf.read_history(run.run / "history.csv") if r.get("stable") == "True"]
    small_row = rf.smallest_stable(stable)
    smallest = None if small_row is None else int(small_row["design_solid"])
    res.data[key] = {
        "load_factor": alpha,
        "best_step": None,
        "designs_at_target": len(run.targets),
        "stable_at_target": 0,
        "best_failure_ratio": max(fails) / alpha if fails else None,
        "stable_designs": len(stable),
        "first_stable_step": int(stable[0]["step"]) if stable else None,
        "smallest_stable_volume": None if smallest is None else smallest / run.n_design,
        "smallest_stable_step": None if small_row is None else int(small_row["step"]),
        "target_volume": run.n_target / run.n_design,
    } | times
    if stable:
        res.checks.append(
            info(
                res.name,
                f"{what}: smallest stable design's volume (step "
                f"{res.data[key]['smallest_stable_step']}; the target "
                f"{run.n_target / run.n_design:.3f})",
                smallest / run.n_design,
                run.n_target / run.n_design,
                "the rule grows a failing design until it carries the load, then removes; the "
                "budget ended above the target",
            )
        )
    run_time_row(res, what, run)


def _second_start(res: StudyResult, what: str, run: CAIESO, key: str) -> None:
    """A run whose first start missed (``run.second_from`` set): say how near it came."""
    row = rf.smallest_stable(rf.read_history(run.run / "history.csv"), run.second_from - 1)
    res.data[key] |= {
        "second_from": run.second_from,
        "first_stop": run.first_stop,
        "target_volume": run.n_target / run.n_design,
        "first_smallest_stable_volume": None
        if row is None
        else int(row["design_solid"]) / run.n_design,
        "first_smallest_stable_step": None if row is None else int(row["step"]),
    }
    if row is not None:
        res.checks.append(
            info(
                res.name,
                f"{what}: first start (steps 0-{run.second_from - 1}), no design at the "
                f"target carried it; its smallest stable design's volume (step {row['step']}); "
                "the best is the second start's (load-to-support corridors, from step "
                f"{run.second_from})",
                int(row["design_solid"]) / run.n_design,
                run.n_target / run.n_design,
                "docs/optimize.md, the second start",
            )
        )


def _margin_checks(res: StudyResult, what: str, cert: Certificate) -> None:
    """The certificate's margins by HMPS and by FEM-TL, each at least 1."""

    # a margin equal to the search's top is a lower bound: no failure was found below it
    def bound(m: float) -> str:
        return (
            f"; none up to {cert.max_ratio:g}x the load: a lower bound"
            if abs(m - cert.max_ratio) < 1e-9
            else ""
        )

    res.checks.append(
        at_least(
            res.name,
            f"{what}: certified margin by HMPS (snap, imperfect model; bifurcation, perfect "
            f"model{bound(cert.margin_hmps)})",
            cert.margin_hmps,
            1.0,
            "the paper: a design evolved at a load does not snap at it (Fig. 6, 11)",
        )
    )
    res.checks.append(
        at_least(
            res.name,
            f"{what}: certified margin by FEM-TL (bifurcation, limit of the branch "
            f"taken{bound(cert.margin_fem)})",
            cert.margin_fem,
            1.0,
            "the independent check of the same design",
        )
    )


def certified_run(
    res: StudyResult, what: str, run: CAIESO, alpha: float, key: str, cut_short: str = ""
) -> None:
    """The checks of one finite-deformation CA-IESO run: its best design carries its load by HMPS
    and by FEM.

    ``cut_short``: why the run was stopped before its budget of steps (a study's time budget); a
    run so stopped with no best design gets an info row with that reason instead of a failing
    check."""
    cert = run.certificate
    times = {
        "run_s": sum(run.times.values()),
        "judgement_s": run.times["analysis"],
        "steps": run.step,
    }
    if cert is None:
        _uncertified(res, what, run, alpha, key, cut_short, times)
        return
    res.data[key] = {
        "load_factor": alpha,
        "best_step": run.best["step"],
        "compliance": run.best["compliance"],
        "designs_at_target": len(run.targets),
        "stable_at_target": sum(1 for t in run.targets if t.get("stable")),
        "certificate": cert.verdict,
        "margin": cert.margin,
        "margin_hmps": cert.margin_hmps,
        "margin_fem": cert.margin_fem,
        "hmps_snap": cert.hmps_snap_factor,
        "hmps_failure": cert.hmps_failure_factor,
        "fem_bifurcation": cert.fem_bifurcation_factor,
        "fem_limit": cert.fem_limit_factor,
        "certificate_s": sum(cert.seconds.values()),
    } | times
    if run.second_from is not None:  # the first start missed: say how near it came
        _second_start(res, what, run, key)
    _margin_checks(res, what, cert)
    run_time_row(res, what, run)


def run_time_row(res: StudyResult, what: str, run: CAIESO) -> None:
    """The info row of a run's time and its judging share (each committed run has one)."""
    total = sum(run.times.values())
    res.checks.append(
        info(
            res.name,
            f"{what}: run time [s] (judging share "
            f"{run.times['analysis'] / max(total, 1e-9):.2f}), {run.step} analyses",
            total,
            total,
            "benchmarks/RESULTS.md",
        )
    )
