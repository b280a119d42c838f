"""Speed of ``nrusd batch``: many takes on a Dask LocalCluster against a plain loop in the same run.

Writes ``--takes`` synthetic TRC takes (``--frames`` x ``--markers``, labeled,
seeded) into a scratch folder, then times the same stage over all of them
three ways: a plain loop of single ``nrusd STAGE`` processes (the baseline),
``nrusd batch`` with one worker and with ``--workers`` workers. Prints the
seconds of each, the speedup of the workers over one worker, and Dask's own
cost per take (one worker against the loop). The best of ``--repeats`` counts.

    python tools/bench_batch.py                        # 6 takes, ingest, 2 workers
    python tools/bench_batch.py --stage ingest --takes 8 --frames 2000 --markers 40
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nrusd.capture.model import CaptureMeta, LabeledTraces
from nrusd.capture.trc import write_trc
from nrusd.deliver import batch


def write_takes(folder: Path, n_takes: int, n_frames: int, n_markers: int) -> None:
    """``n_takes`` TRC files of markers swaying around 1.2 m height at 100 Hz (seed = take number)."""
    names = tuple(f"m{j}" for j in range(n_markers))
    t = np.arange(n_frames)[:, None, None] / 100.0
    for k in range(n_takes):
        rng = np.random.default_rng(k)
        positions = (rng.uniform(-1, 1, (1, n_markers, 3)) + [0.0, 1.2, 0.0]
                     + 0.1 * np.sin(7 * t + rng.uniform(0, 6, (1, n_markers, 3))))
        write_trc(folder / f"take{k}.trc", LabeledTraces.from_positions(positions, CaptureMeta(rate=100.0), names=names))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stage", default="ingest", help="stage run on every take (default: ingest)")
    parser.add_argument("--takes", type=int, default=6, help="number of takes (default: 6)")
    parser.add_argument("--frames", type=int, default=600, help="frames per take (default: 600)")
    parser.add_argument("--markers", type=int, default=20, help="markers per take (default: 20)")
    parser.add_argument("--workers", type=int, default=2, help="workers of the parallel run (default: 2)")
    parser.add_argument("--repeats", type=int, default=2, help="timing repeats, the best counts (default: 2)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        inputs, out = Path(scratch) / "takes", Path(scratch) / "out"
        inputs.mkdir()
        out.mkdir()
        write_takes(inputs, args.takes, args.frames, args.markers)
        takes = batch.plan_takes(args.stage, batch.find_inputs(args.stage, [str(inputs)]), out, ["-q"])
        runs = {
            "loop": lambda: [batch.run_take(take) for take in takes],
            "batch_1": lambda: batch.run_batch(takes, n_workers=1, overwrite=True),
            f"batch_{args.workers}": lambda: batch.run_batch(takes, n_workers=args.workers, overwrite=True),
        }
        best = {}
        for _ in range(args.repeats):
            for name, run in runs.items():
                start = time.perf_counter()
                run()
                best[name] = min(best.get(name, np.inf), time.perf_counter() - start)
    print(f"{args.takes} takes of {args.frames} frames x {args.markers} markers, nrusd {args.stage}")
    for name, seconds in best.items():
        print(f"{name:10s} {seconds:7.2f} s  ({seconds / best['loop']:.2f} x loop)")
    print(f"{args.workers} workers vs 1: {best['batch_1'] / best[f'batch_{args.workers}']:.2f}x faster; "
          f"Dask's cost per take (1 worker vs loop, cluster start included): "
          f"{(best['batch_1'] - best['loop']) / args.takes * 1000:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
