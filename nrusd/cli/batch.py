"""nrusd batch: one stage over many takes in parallel, on this machine or a Dask cluster."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from nrusd.cli.common import OneLineErrorParser

HELP = "run one stage over many takes in parallel (Dask: local worker processes or a cluster)"
DESCRIPTION = """Run STAGE (ingest, track, repair, rope, skeleton, grow, wind, animate or check)
on every take: INPUTS are files, folders (their capture files for ingest --
.c3d, .trc, .csv -- or their USD layers for the other stages) or glob patterns
('**' recurses). Each take is the command 'nrusd STAGE INPUT -o OUTDIR/<stem>.usd
FLAGS...' run as a process of its own, so its output, exit code and
provenance are those of a single run; FLAGS after '--' go to every take
unchanged. One take failing does not stop the others.

The takes run on a Dask LocalCluster of --workers processes (default: min(2,
CPU count)) or, with --scheduler, on an existing cluster (its workers need
nrusd installed and the files on a shared filesystem; paths are sent absolute).
A take whose output exists is skipped unless --overwrite, so a batch
re-run after a failure only does what is left. Each finished take is a line on
stderr; the summary table (or --json: the per-take records and totals) goes to
stdout. Exit 0 when every take succeeded or was skipped, 1 when any failed.
Needs the 'distributed' extra: pip install 'nrusd[distributed]'.

examples:
  nrusd batch ingest session/ -o layers/
  nrusd batch ingest 'session/**/*.c3d' -o layers/ --workers 2 -- --labeled --up-axis Z
  nrusd batch track layers/ -o traces/ --json -- --order 3 > traces.json
  nrusd batch rope layers/ -o ropes/ --scheduler tcp://farm:8786 --overwrite
  nrusd batch check ropes/
"""


class StageFlagsParser(OneLineErrorParser):
    """Keeps everything after the first ``--`` as ``stage_args``, untouched.

    Plain argparse would drop the ``--`` and add the stage's flags to INPUTS.
    """

    def parse_known_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        split = args.index("--") if "--" in args else len(args)
        namespace, extras = super().parse_known_args(args[:split], namespace)
        if extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}; put the stage's own flags after --")
        namespace.stage_args = args[split + 1:]
        return namespace, extras


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.cli.common import add_progress_arg
    from nrusd.deliver.batch import STAGES, USD_SUFFIXES

    # main.py builds every subparser alike; only this one needs '--' kept for the stage
    parser.__class__ = StageFlagsParser
    parser.usage = "nrusd batch STAGE INPUT [INPUT ...] [-o OUTDIR] [options] [-- STAGE FLAGS ...]"
    parser.add_argument("stage", choices=list(STAGES), metavar="STAGE", help=f"one of {', '.join(STAGES)}")
    parser.add_argument("inputs", nargs="+", metavar="INPUT", help="input files, folders or glob patterns")
    parser.add_argument("-o", "--output-dir", type=Path, metavar="OUTDIR",
                        help="folder for the takes' layers, created if needed (not for check)")
    parser.add_argument("--suffix", choices=USD_SUFFIXES, default=".usd",
                        help="suffix of the output layers (default: .usd)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="worker processes of the local cluster (default: min(2, CPU count))")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on an existing Dask cluster, e.g. tcp://host:8786, instead of a local one")
    parser.add_argument("--overwrite", action="store_true", help="also run takes whose output exists")
    parser.add_argument("--json", action="store_true", help="print the per-take records and totals as JSON")
    add_progress_arg(parser)


def report_take(bar, quiet: bool):
    """The run_batch callback: a line on stderr per finished take, and the bar's count."""
    def report(result, n_done: int, n_total: int) -> None:
        bar.update(1)
        if quiet:
            return
        if result.status == "ok":
            written = f" -> {result.output}" if result.output else ""
            line = f"ok      {result.input}{written} ({result.seconds:.1f} s)"
        elif result.status == "skipped":
            line = f"skipped {result.input}: {result.output} exists (--overwrite to redo)"
        else:
            line = f"FAILED  {result.input} (exit {result.exit_code}, {result.seconds:.1f} s): {result.error}"
        bar.write(f"nrusd batch: [{n_done}/{n_total}] {line}", file=sys.stderr)
    return report


def format_table(results) -> str:
    """One row per take: status, exit code, seconds, input, and the output or the error."""
    rows = [("status", "exit", "seconds", "input", "output / error")]
    for result in results:
        rows.append((result.status, "" if result.exit_code is None else str(result.exit_code),
                     f"{result.seconds:.1f}", result.input,
                     result.error if result.status == "failed" else (result.output or "")))
    widths = [max(len(row[column]) for row in rows) for column in range(4)]
    return "\n".join("  ".join(cell.ljust(width) for cell, width in zip(row[:4], widths)) + "  " + row[4]
                     for row in rows)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from nrusd.deliver.batch import (
        STAGES,
        check_workers,
        default_workers,
        find_inputs,
        import_distributed,
        plan_takes,
        run_batch,
        summarize,
    )
    from nrusd.errors import ParameterError, require

    check_workers(args.workers)
    require(args.workers is None or args.scheduler is None, ParameterError,
            "--workers sizes the local cluster; an existing cluster (--scheduler) has its own workers")
    output_dir = args.output_dir if STAGES[args.stage].writes_output else None
    require(output_dir is None or not output_dir.exists() or output_dir.is_dir(), ParameterError,
            f"{output_dir}: is a file, not an output folder")
    import_distributed()  # a missing extra is said before any work
    inputs = find_inputs(args.stage, args.inputs)
    takes = plan_takes(args.stage, inputs, output_dir, args.stage_args, suffix=args.suffix,
                       absolute=args.scheduler is not None)
    if output_dir is not None:
        output_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with tqdm(total=len(takes), desc=f"batch {args.stage}", unit="take", file=sys.stderr,
              disable=True if args.quiet else None, leave=False) as bar:
        results = run_batch(takes, n_workers=args.workers, scheduler=args.scheduler, overwrite=args.overwrite,
                            on_result=report_take(bar, args.quiet))
    totals = summarize(results, time.perf_counter() - start)
    totals["workers"] = args.scheduler or (args.workers or default_workers())
    if args.json:
        print(json.dumps({"takes": [result.as_record() for result in results], "totals": totals}, indent=2))
    else:
        print(format_table(results))
        print(f"nrusd batch: {totals['takes']} takes: {totals['ok']} ok, {totals['failed']} failed, "
              f"{totals['skipped']} skipped in {totals['seconds']:.1f} s")
    return 1 if totals["failed"] else 0
