"""What a validation study returns: checks with their tolerances, figures and raw numbers."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any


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
    text: list[str] = field(default_factory=list)  # markdown lines the report prints after the checks (tables)

    @classmethod
    def from_record(cls, rec: dict[str, Any]) -> "StudyResult":
        """Rebuild a study from its ``results.json`` entry."""
        keys = ("study", "quantity", "ours", "reference", "tolerance", "kind", "why")
        nan = lambda v: math.nan if v is None else v  # noqa: E731 (results.json writes NaN as null)
        checks = [Check(**{k: (nan(c[k]) if k in ("ours", "reference") else c[k]) for k in keys}) for c in rec["checks"]]
        return cls(rec["name"], checks, list(rec.get("figures", [])), dict(rec.get("data", {})), float(rec.get("seconds", 0.0)), rec.get("scale", ""), rec.get("date", ""),
                   list(rec.get("text", [])))

    @property
    def failed(self) -> list[Check]:
        """Checks that did not pass."""
        return [c for c in self.checks if c.passed is False]
