"""``hmps-validate [all|cantilever|topology|snapthrough|paper|initial-shapes|calculix] [--scale
smoke|full|full-2d|full-3d|half-3d|full-3d-case1|full-3d-case2] [--keep] [--resume] -o DIR``,
``hmps-validate --merge SRC [SRC ...] -o DIR``.

Runs the studies, writes ``DIR/report.md`` (tables of checks and figures) and
``DIR/results.json``.  Exit statuses as ``hmps-topopt``'s: 0 every check passes, 1 a check
fails, 2 a usage or input error, 5 a solver failure, 6 a file that could not be written or
read, 128 + N stopped by signal N (130 SIGINT, 143 SIGTERM: the run folders hold their last
checkpoints; ``--resume`` goes on from them).  ``--merge`` runs
nothing: it merges the studies of reports written elsewhere into ``DIR``'s.  The smoke scale
runs in minutes; the full scale is the paper's models and takes hours on 2 cores.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from .checks import StudyResult

STUDIES = ("all", "cantilever", "topology", "snapthrough", "paper", "initial-shapes", "calculix")


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    """What to run and where: the studies, the scale, the report folder."""
    p.add_argument(
        "studies",
        nargs="*",
        default=["all"],
        help=f"one or more of {', '.join(STUDIES)} (default: all)",
    )
    p.add_argument(
        "--scale",
        choices=(
            "smoke",
            "full",
            "full-2d",
            "full-3d",
            "half-3d",
            "full-3d-case1",
            "full-3d-case2",
        ),
        default="smoke",
        help="smoke (minutes), full (the paper's models, hours), full-2d (full without the 3D "
        "corner block), full-3d (the 3D corner block only), "
        "half-3d (the 3D block at half scale), full-3d-case1 / full-3d-case2 (the paper study's "
        "full-scale block, Case 1 / Case 2 only); "
        "default: smoke",
    )
    p.add_argument(
        "-o",
        "--output",
        default="validation-report",
        help="report folder (default: validation-report)",
    )


def _add_report_arguments(p: argparse.ArgumentParser) -> None:
    """How a report meets an earlier one: keep, resume, merge."""
    p.add_argument(
        "--keep",
        action="store_true",
        help=(
            "keep the other studies of DIR/results.json and replace only those rerun (e.g. add "
            "full-3d to a full-2d report)"
        ),
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help=(
            "continue the CA-IESO runs of an interrupted report from their checkpoints in DIR "
            "(same configurations only)"
        ),
    )
    p.add_argument(
        "--merge",
        nargs="+",
        metavar="SRC",
        default=None,
        help=(
            "run nothing: merge the studies of SRC/results.json (and their figures) into DIR's "
            "report, replacing those of the same name and scale"
        ),
    )


def _add_cluster_arguments(p: argparse.ArgumentParser) -> None:
    """Where the runs go: a local Dask cluster, its threads, or an existing cluster."""
    p.add_argument(
        "--workers",
        type=int,
        help=(
            "run the studies' independent CA-IESO runs on a local Dask cluster of N workers first "
            "(docs/sweeps.md)"
        ),
    )
    p.add_argument(
        "--threads", type=int, help="numba threads per worker (default: cores / workers)"
    )
    p.add_argument(
        "--scheduler", help="run them on an existing Dask cluster (its scheduler's address)"
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``hmps-validate``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version("hmps-topopt")
    except PackageNotFoundError:  # running from a checkout that is not installed
        ver = "unknown"
    p = argparse.ArgumentParser(
        prog="hmps-validate", description="Validate HMPS against FEM, theory and the paper."
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {ver}")
    _add_run_arguments(p)
    _add_report_arguments(p)
    _add_cluster_arguments(p)
    p.add_argument(
        "-v", "--verbose", action="count", default=0, help="log more (-v info, -vv debug)"
    )
    p.add_argument("--traceback", action="store_true", help="show the full trace of an error")
    return p


def _merge(args: argparse.Namespace, out: Path) -> int:
    """``--merge``: the sources' studies merged into ``out``'s report; the exit status."""
    from .report import merge_folders

    if args.studies != ["all"] or args.keep or args.resume:
        print(
            "error: --merge runs no study: give it only source folders and -o DIR",
            file=sys.stderr,
        )
        return 2
    try:
        return merge_folders(
            [Path(x) for x in args.merge], out, progress=lambda s: print(s, flush=True)
        )
    except (ValueError, KeyError, TypeError, AttributeError, OSError) as exc:
        print(f"error: --merge: {exc}", file=sys.stderr)
        return 2


def _run(
    args: argparse.Namespace,
    argv: list[str] | None,
    out: Path,
    previous: list[StudyResult] | None,
) -> int:
    """The studies run (on a Dask cluster where asked) and reported in ``out``; the exit status
    (an interrupted run says how to continue it)."""
    from optimize.cli import console
    from optimize.faults import EXIT_IO_ERROR, Interrupted, RaiseOnSignal, exit_status

    from .report import main_report

    client = None
    with console(), RaiseOnSignal():
        try:
            executor = None
            if args.workers is not None or args.scheduler is not None:
                from optimize.sweep import check_shared_folder, connect

                out.mkdir(parents=True, exist_ok=True)
                client = connect(args.workers, args.threads, args.scheduler, quiet=args.verbose < 1)
                check_shared_folder(client, out)
                from .executor import Executor

                executor = Executor(client, progress=lambda s: print(s, flush=True))
            return main_report(
                args.studies,
                args.scale,
                out,
                progress=lambda s: print(s, flush=True),
                previous=previous,
                resume=args.resume,
                executor=executor,
            )
        except Interrupted as exc:
            again = " ".join(["hmps-validate", *(argv if argv is not None else sys.argv[1:])])
            again += "" if args.resume else " --resume"
            print(
                f"stopped by {exc}; every file is written atomically, so the run folders under "
                f"{out} hold their last checkpoints; "
                f"continue with: {again}",
                file=sys.stderr,
            )
            return 128 + exc.signum
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130
        except Exception as exc:  # noqa: BLE001  (a user-facing one gets one line, exit 2 / 5 / 6; the rest are bugs: a traceback)
            known = exit_status(exc, io_status=EXIT_IO_ERROR)
            if known is None or args.traceback or args.verbose >= 2:
                raise
            print(f"error: {known[1]}", file=sys.stderr)
            return known[0]
        finally:
            if client is not None:
                from optimize.sweep import disconnect

                disconnect(client)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    bad = [s for s in args.studies if s not in STUDIES]
    if bad:
        print(f"error: unknown study {bad[0]!r}; choose from {', '.join(STUDIES)}", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(levelname)s %(name)s: %(message)s",
    )
    from .report import load_results

    out = Path(args.output)
    if args.merge is not None:
        return _merge(args, out)
    previous = None
    if args.keep:  # read before hours of studies, so a bad file is a one-line error now
        try:
            previous = load_results(out / "results.json")
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            print(f"error: --keep: {exc}", file=sys.stderr)
            return 2
    return _run(args, argv, out, previous)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
