"""nrusd eval: score nrusd outputs against ground truth (issue 3, Evaluation)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "score outputs against ground truth (eval traces: labeling, swaps, stretching, gap error)"
DESCRIPTION = """Score an nrusd output against ground truth.

eval traces OUTPUT --truth TRUTH
  OUTPUT is a traces layer ('nrusd track', 'nrusd repair' or 'nrusd rope'
  output, /Capture/Traces); TRUTH a traces layer with the true marker paths of
  the same session ('nrusd synth' truth, or 'nrusd ingest --labeled').
  Reports labeling accuracy (share of captured samples on the right marker's
  trace; each trace maps to the true marker its samples lie on most often),
  coverage, swaps left, stretch statistics (eq. 3.4, when OUTPUT carries a
  rope structure) and the error of filled samples by gap length.

examples:
  nrusd eval traces ropes_repaired.usd --truth ropes_truth.usd
  nrusd eval traces ropes.usd --truth ropes_truth.usd --json > scores.json
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.cli.common import OneLineErrorParser

    kinds = parser.add_subparsers(dest="kind", metavar="KIND", required=True, parser_class=OneLineErrorParser)
    traces = kinds.add_parser("traces", help="labeled traces against true marker paths",
                              description="Score a traces layer against a truth traces layer.")
    traces.add_argument("output", type=Path, help="traces layer to score (/Capture/Traces)")
    traces.add_argument("--truth", type=Path, required=True, help="truth traces layer (/Capture/Traces)")
    traces.add_argument("--tolerance", type=float, default=0.01, metavar="M",
                        help="metres: a sample farther than this from every true marker is a ghost (default: 0.01)")
    traces.add_argument("--alpha", type=float, default=0.12, help="eq. 3.4 stretch tolerance (default: 0.12)")
    traces.add_argument("--json", action="store_true", help="print the scores as JSON")


def _print_scores(scores: dict) -> None:
    print(f"labeling accuracy  {scores['labeling_accuracy']:.4%} of {scores['n_captured_samples']} captured samples")
    print(f"coverage           {scores['coverage']:.4%} of true samples")
    print(f"swaps left         {scores['swaps_left']}")
    print(f"traces             {scores['n_traces']} for {scores['n_true_markers']} true markers "
          f"({scores['n_unmapped_traces']} unmapped, {scores['n_fragmented_markers']} markers in several traces)")
    if "stretch" in scores:
        s = scores["stretch"]
        print(f"stretch            {s['stretched_share']:.4%} of segment-frames beyond (1 + {s['alpha']}) x rest, "
              f"{s['stretched_where_truth_is_not']} where the truth is not; max ratio {s['max_ratio']:.3f}")
    for band, row in scores["gap_error"].items():
        print(f"gap {band:>7s} frames  {row['n_gaps']:6d} gaps  mean error {row['mean_error_mm']:8.2f} mm  "
              f"max {row['max_error_mm']:8.2f} mm")


def run(args: argparse.Namespace) -> int:
    from nrusd.errors import ParameterError
    from nrusd.eval.traces import evaluate_traces
    from nrusd.rope.structure import structure_from_per_trace
    from nrusd.usd import TRACES_PATH, open_stage, read_per_trace, read_traces

    output_stage = open_stage(args.output)
    traces = read_traces(output_stage, TRACES_PATH)
    truth = read_traces(open_stage(args.truth), TRACES_PATH)
    try:
        structure = structure_from_per_trace(read_per_trace(output_stage, TRACES_PATH), traces.positions)
    except ParameterError:
        structure = None  # no rope structure in the output: no stretch statistics
    scores = evaluate_traces(traces, truth, structure, tolerance=args.tolerance, alpha=args.alpha)
    if args.json:
        print(json.dumps(scores, indent=2))
    else:
        _print_scores(scores)
    return 0
