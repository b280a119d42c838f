"""The ``nrusd`` command: subcommands, exit codes and one-line errors.

Exit codes: 0 ok, 1 failure (e.g. ``nrusd check`` found errors, or an
internal error), 2 bad usage or bad input (one line on stderr, no traceback).
Set ``NRUSD_DEBUG=1`` to see tracebacks of internal errors.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

import nrusd
from nrusd.cli.common import OneLineErrorParser
from nrusd.errors import NrusdError

# One module per subcommand in nrusd/cli; each defines HELP, DESCRIPTION,
# add_arguments(parser) and run(args) -> int. Order is the pipeline's order.
SUBCOMMANDS = ["demo", "synth", "ingest", "track", "repair", "rope", "skeleton", "grow", "wind", "animate", "eval", "preview", "batch", "bake", "assemble", "check"]


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(
        prog="nrusd",
        description="Motion capture of non-rigid bodies (ropes, ribbons, trees in wind) into layered USD.",
        epilog="Run 'nrusd COMMAND --help' for a command's options and examples.",
    )
    parser.add_argument("--version", action="version", version=f"nrusd {nrusd.__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineErrorParser)
    for name in SUBCOMMANDS:
        module = importlib.import_module(f"nrusd.cli.{name.replace('-', '_')}")
        sub = subparsers.add_parser(
            name, help=module.HELP, description=module.DESCRIPTION,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(sub)
        sub.set_defaults(run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    prog = f"nrusd {args.command}"
    try:
        return int(args.run(args) or 0)
    except NrusdError as error:
        sys.stderr.write(f"{prog}: error: {error}\n")
        return 2
    except OSError as error:
        where = f"{error.filename}: " if error.filename else ""
        sys.stderr.write(f"{prog}: error: {where}{error.strerror or error}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted\n")
        return 130
    except Exception as error:  # an internal error: still one line unless debugging
        if os.environ.get("NRUSD_DEBUG"):
            raise
        sys.stderr.write(f"{prog}: internal error: {type(error).__name__}: {error} (set NRUSD_DEBUG=1 for a traceback)\n")
        return 1


def entry_point() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entry_point()
