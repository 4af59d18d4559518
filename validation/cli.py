"""``hmps-validate``: runs the validation studies and writes the report.

The studies arrive with the validation issue; until then the command says so and exits 2.
"""

from __future__ import annotations

import argparse
import sys

STUDIES = ("all", "cantilever", "topology", "snapthrough", "paper")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``hmps-validate``."""
    p = argparse.ArgumentParser(prog="hmps-validate", description="Validate HMPS against FEM, theory and the paper.")
    p.add_argument("study", nargs="?", default="all", choices=STUDIES)
    p.add_argument("--scale", choices=("smoke", "full"), default="smoke")
    p.add_argument("-o", "--output", default="validation-report")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = build_parser().parse_args(argv)
    print(f"error: the validation study {args.study!r} is not built yet in this version", file=sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
