"""Faults during an analysis or a run: what counts as a solver failure, its remedy, signals,
and the exit status a command ends with (:func:`exit_status`, the one table of them).

A *solver failure* is an analysis that ends without a result: HMPS's explicit dynamics blew
up (:class:`hmps.HMPSDivergence`), the FEM system is singular (:class:`fem_reference.FEMError`),
a factorisation or an eigen-solve broke down (``LinAlgError``, ``ArithmeticError``).  A solve
that *returns* unconverged (a step cap, a Newton that gave up) is a result, flagged
``converged=False``; ``analyze`` exits 1 on it with an ``error:`` line, and a run carries it
in its history.

Exit statuses of the CLI (``hmps-topopt``): 0 success; 1 a result that did not converge;
2 a usage or input error; 3 a judged run none of whose designs carries the design load;
4 a certificate that fails; :data:`EXIT_SOLVER_FAILURE` (5) a solver failure;
:data:`EXIT_IO_ERROR` (6) a file that could not be written or read during a run (a full
disk, a permission); 128 + the signal number (130 for SIGINT, 143 for SIGTERM) a run stopped
by a signal.
"""

from __future__ import annotations

import logging
import signal
import types
from typing import Any

import numpy as np

from voxel.config import ConfigError

from .registry import BackendError
from .runfolder import RunFolderError

log = logging.getLogger(__name__)

#: A usage or input error: a bad option, configuration, design file or run folder.
EXIT_USER_ERROR = 2
#: ``run``/``resume``: the run judged every design and none at the target carries the design load.
EXIT_NO_STABLE_DESIGN = 3
#: ``run``/``resume``/``certify``: the certificate says the design fails before its design load.
EXIT_NOT_CERTIFIED = 4
#: An analysis without a result (:func:`solver_failure_types`), or out of memory.
EXIT_SOLVER_FAILURE = 5
#: A run's file that could not be written or read.
EXIT_IO_ERROR = 6


class RunIOError(RuntimeError):
    """A file of a run could not be written or read (a full disk, a permission)."""


def solver_failure_types() -> tuple[type[BaseException], ...]:
    """The exception classes that mean "this analysis has no result" (imported lazily)."""
    from hmps import HMPSDivergence

    from fem_reference import FEMError

    return (HMPSDivergence, FEMError, np.linalg.LinAlgError, ArithmeticError)


def resumable(exc: BaseException) -> bool:
    """Whether the remedy of ``exc`` is a setting a resume may change (docs/optimize.md,
    "Resuming a run"): HMPS's relaxation settings, for a divergence that is no mechanism."""
    from hmps import HMPSDivergence

    return isinstance(exc, HMPSDivergence) and "mechanism" not in str(exc)


def remedy(exc: BaseException) -> str:
    """What a user can change after the solver failure ``exc``, one sentence."""
    from hmps import HMPSDivergence

    from fem_reference import FEMError

    if isinstance(exc, HMPSDivergence):
        text = str(exc)
        if "mechanism" in text:
            return "the design is a mechanism: check the supports and loads of the model"
        return 'lower [solver.hmps] courant, or use relaxation = "newton" (the default) or "fire"'
    if isinstance(exc, FEMError):
        return (
            "the FEM system is singular: a part the supports do not hold, or a load on supported "
            "nodes only; check [model]"
        )
    if isinstance(exc, MemoryError):
        return "the analysis ran out of memory: lower [model] scale or use the hmps backend"
    return "try the other backend (--backend hmps / fem-tl) or a smaller load factor"


class RunFailure(RuntimeError):
    """A run stopped by a solver failure at ``step``; its folder keeps the checkpoint before it."""

    def __init__(self, step: int, cause: BaseException, run: Any) -> None:
        self.step = step
        self.cause = cause
        self.run = run
        text = " ".join(str(cause).split())
        if resumable(cause):
            then = (
                f"The run folder keeps its checkpoint before step {step}: change the setting in "
                f"{run}/config.resolved.toml "
                f"and continue with 'hmps-topopt resume {run}'"
            )
        else:
            then = (
                "That is no setting a resume may change (docs/optimize.md, 'Faults during a "
                "run'): fix the configuration and "
                f"start a new run (hmps-topopt run CONFIG -o {run} --force)"
            )
        super().__init__(
            f"step {step}: the analysis failed ({type(cause).__name__}: {text}); {remedy(cause)}. "
            f"{then}"
        )


class Interrupted(BaseException):
    """SIGINT or SIGTERM under :class:`RaiseOnSignal` (a ``BaseException``, as
    ``KeyboardInterrupt``: no ``except Exception`` of a study swallows it)."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


class _SignalHandlers:
    """SIGINT and SIGTERM routed to :meth:`_handle` while active; the previous handlers are
    restored on exit (outside the main thread the handlers are left alone)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self._old: dict[int, Any] = {}

    def _handle(
        self, signum: int, frame: types.FrameType | None
    ) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def __enter__(self):  # noqa: ANN204
        for s in self.SIGNALS:
            try:
                self._old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread: leave the handlers alone
                pass
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


class RaiseOnSignal(_SignalHandlers):
    """While active, SIGINT and SIGTERM raise :class:`Interrupted` at once (``hmps-validate``: its
    studies run many runs, each writing atomically, so the folders hold their last checkpoints
    and ``--resume`` goes on from them).  The previous handlers are restored on exit."""

    def _handle(self, signum: int, frame: types.FrameType | None) -> None:  # noqa: ARG002
        raise Interrupted(signum)


class StopOnSignal(_SignalHandlers):
    """While active, SIGINT and SIGTERM ask ``target.stop_requested`` to stop after the current
    analysis; a second one raises :class:`KeyboardInterrupt` at once.

    ``target`` is any object with a ``stop_requested`` attribute (the CA-IESO driver).  The
    previous handlers are restored on exit; :attr:`signum` is the first signal received.
    """

    def __init__(self, target: Any) -> None:
        super().__init__()
        self.target = target
        self.signum: int | None = None

    def _handle(self, signum: int, frame: types.FrameType | None) -> None:  # noqa: ARG002
        if self.signum is not None:
            raise KeyboardInterrupt(signal.Signals(signum).name)
        self.signum = signum
        self.target.stop_requested = signal.Signals(signum).name
        log.warning(
            "%s received: the run stops after the current analysis (send it again to stop at once)",
            signal.Signals(signum).name,
        )


def exit_status(exc: BaseException, io_status: int = EXIT_USER_ERROR) -> tuple[int, str] | None:
    """The exit status and the one-line ``error:`` text of an exception a command ends with,
    shared by ``hmps-topopt`` and ``hmps-validate``; None for an unexpected one (a bug: its
    traceback is shown).

    2 a usage or input error; 5 a solver failure (a run's :class:`~optimize.faults.RunFailure`,
    or an analysis without a result), or out of memory; 6 a run's file that could not be
    written; ``io_status`` an ``OSError`` elsewhere (``hmps-topopt``: a file the user named, 2;
    ``hmps-validate``: a study's own files, 6)."""
    if isinstance(exc, RunFailure):
        status, text = EXIT_SOLVER_FAILURE, str(exc)
    elif isinstance(exc, RunIOError):
        status, text = EXIT_IO_ERROR, str(exc)
    elif isinstance(exc, solver_failure_types()):  # before ValueError (FEMError is one)
        status, text = (
            EXIT_SOLVER_FAILURE,
            f"the analysis failed ({type(exc).__name__}: {exc}); {remedy(exc)}",
        )
    elif isinstance(exc, MemoryError):
        status, text = EXIT_SOLVER_FAILURE, f"out of memory; {remedy(exc)}"
    elif isinstance(exc, (ConfigError, BackendError, RunFolderError, ValueError)):
        status, text = EXIT_USER_ERROR, str(exc)
    elif isinstance(exc, OSError):
        status, text = io_status, str(exc)
    else:
        return None
    return status, " ".join(text.split())  # one line, whatever the exception text holds


__all__ = [
    "EXIT_IO_ERROR",
    "EXIT_NOT_CERTIFIED",
    "EXIT_NO_STABLE_DESIGN",
    "EXIT_SOLVER_FAILURE",
    "EXIT_USER_ERROR",
    "RunFailure",
    "RunIOError",
    "StopOnSignal",
    "exit_status",
    "remedy",
    "resumable",
    "solver_failure_types",
]
