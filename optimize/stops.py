"""Ends of a run beyond its CA-IESO budget: a deadline to reach the target, and a time budget.

Both are ``stop_when`` rules of :meth:`optimize.driver.CAIESO.run_to_end` (asked after each
step; a non-empty answer ends the run there, as its stop reason), and both are configuration
keys (``[optimizer] stop_unreached``, ``time_budget_s``, docs/optimize.md), so that a sweep
point or a user's run can carry what the validation studies gave their runs by code (the
paper study's block from the full domain, the initial-shape study's one-hour full-scale runs).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from .rules import removal_count


class RunProgress(Protocol):
    """What a stop rule reads of a run (:class:`optimize.driver.CAIESO` has it)."""

    #: The next step's number (steps done so far).
    step: int
    #: Seconds the finished steps took, by phase ("analysis", "update", "output"; resumed
    #: steps included).
    times: dict[str, float]
    #: Whether the design has reached the target volume.
    reached_target: bool
    #: Design voxels of the start, and at the target volume.
    n_design: int
    n_target: int
    #: The run's ``[optimizer]`` table (its removal rate and mode).
    opt: Any


Stop = Callable[[RunProgress], str]

#: The stop reason :func:`within` gives a run, as its start (studies and pictures tell such a run by
#: it).
BUDGET_STOP = "the run's time budget spent"


def from_full_budget(steps: int) -> Stop:
    """A ``stop_when`` for a run from the full domain: end it if the target is not reached by the
    step at which plain IESO reaches it plus the CA-IESO budget ``steps`` (the stability rule
    grows designs that fail, and at a load no design at the target carries it would otherwise
    go on to the driver's 2 000-step guard).  Once the target is reached the budget counts as
    usual."""
    plain: dict[str, int] = {}

    def stop(opt: RunProgress) -> str:
        if opt.reached_target:
            return ""
        if "k" not in plain:
            n, k = opt.n_design, 0
            while n > opt.n_target:
                n -= max(
                    1,
                    removal_count(
                        n, opt.n_target, opt.opt.removal_rate, opt.opt.removal_mode, opt.n_design
                    ),
                )
                k += 1
            plain["k"] = k
        if opt.step >= plain["k"] + steps:
            return (
                f"the target not reached in {opt.step} steps (plain IESO reaches it in "
                f"{plain['k']}, then the {steps}-step CA-IESO budget)"
            )
        return ""

    return stop


def within(budget_s: float | None, stop: Stop | None = None) -> Stop | None:
    """``stop`` (or no other rule), and also an end once the run's steps have taken ``budget_s``
    seconds in all (resumed steps included: the checkpoint keeps the times); ``budget_s`` None
    or 0: ``stop`` alone."""
    if not budget_s:
        return stop

    def both(opt: RunProgress) -> str:
        spent = sum(opt.times.values())
        if spent >= budget_s:
            return (
                f"{BUDGET_STOP}: {spent:.0f} s of steps by step {opt.step} (budget {budget_s:.0f} "
                "s)"
            )
        return stop(opt) if stop is not None else ""

    return both


def budget_stopped(run: Any) -> bool:
    """Whether :func:`within` ended ``run`` (a :class:`optimize.driver.CAIESO`)."""
    return run.stop_reason.startswith(BUDGET_STOP)


def from_config(opt: Any, stop_when: Stop | None = None) -> Stop | None:
    """The run's ``stop_when``: ``stop_when`` (a caller's), after the configuration's own ends
    (``opt``: its ``[optimizer]`` table; the time budget first, then the deadline to reach the
    target), as the initial-shape study composed them by code."""
    rules = [
        s
        for s in (from_full_budget(opt.steps) if opt.stop_unreached else None, stop_when)
        if s is not None
    ]
    inner: Stop | None = None
    if rules:

        def inner(run: RunProgress) -> str:
            for s in rules:
                reason = s(run)
                if reason:
                    return reason
            return ""

    return within(opt.time_budget_s, inner)
