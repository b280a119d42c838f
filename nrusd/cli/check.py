"""nrusd check: validate USD files with USD's validators plus nrusd's rules."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "validate USD files (pxr.UsdValidation plus nrusd rules)"
DESCRIPTION = """Validate USD files with USD's own validators (pxr.UsdValidation) and nrusd's
rules (layer metadata, consistent time-sample counts, known schema types).
Prints each problem as 'file: prim: message (rule)'; exit 1 if any error.

examples:
  nrusd check out/markers.usd
  nrusd check --warnings out/*.usd
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", type=Path, metavar="FILE", help="USD files to check")
    parser.add_argument("--warnings", action="store_true", help="also print warnings")


def run(args: argparse.Namespace) -> int:
    from nrusd.usd import check_file

    n_errors = 0
    for path in args.files:
        for problem in check_file(path):
            if problem.severity == "error":
                n_errors += 1
                print(problem)
            elif args.warnings:
                print(f"warning: {problem}")
    if n_errors:
        sys.stderr.write(f"nrusd check: {n_errors} error(s) in {len(args.files)} file(s)\n")
        return 1
    print(f"nrusd check: {len(args.files)} file(s) ok")
    return 0
