"""Ingest benchmark (issue 2, section 8): throughput against a bare ezc3d read, and a one-hour session in bounded memory.

(a) For a few real C3D files from ../shared/data and a large synthetic C3D
    (written with nrusd.capture.c3d.write_c3d), time in the same run:
    a bare ``ezc3d.c3d(path)`` read; nrusd's reader alone; and the whole
    ingest (read + convert + write the markers layer). Goal: ingest within
    3x of the bare read. Best of ``--repeats`` runs each.
(b) A one-hour, 100 Hz, 70-marker synthetic session (360,000 frames of
    smooth random marker paths with gaps) is streamed chunk by chunk into a
    TRC file, then ingested by ``nrusd ingest`` in a subprocess (value clips,
    streamed reading). Peak memory is the child's ru_maxrss. Goal: < 2 GB.
    The peak of a bare ezc3d read and of an ingest of the large C3D are
    measured the same way, to show what a whole-file C3D read costs.

Usage::

    python tools/bench_ingest.py                 # the full run (a few minutes)
    python tools/bench_ingest.py --hours 0.05    # a quick smoke run
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO.parent / "shared" / "data"
REAL_C3D = ["ezc3d-testFiles/Vicon.c3d", "cmu-mocap/01_01.c3d", "kineticstoolkit/kinematics_basket_sprint.c3d",
            "numediart-mocaprecovery/03_rolling.c3d"]
# ingest run as a bare subcommand, independent of the other subcommands being importable
INGEST_MAIN = ("import sys; from nrusd.cli import common, ingest; "
               "p = common.OneLineErrorParser(prog='nrusd ingest'); ingest.add_arguments(p); "
               "sys.exit(ingest.run(p.parse_args(sys.argv[1:])))")
PEAK_OF = ("import resource, subprocess, sys; code = subprocess.call(sys.argv[1:]); "
           "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(code)")


def smooth_session(n_frames: int, n_markers: int, rate: float, chunk: int, seed: int = 0):
    """Chunks of (F, M, 3) LabeledTraces: each marker a sum of three slow sines in a 3 m volume, 2 % gaps."""
    from nrusd.capture.model import CaptureMeta, LabeledTraces

    rng = np.random.default_rng(seed)
    centre = rng.uniform(-1.5, 1.5, (1, n_markers, 3)) + [0, 1.5, 0]
    amplitude = rng.uniform(0.02, 0.3, (3, 1, n_markers, 3))
    frequency = rng.uniform(0.05, 2.0, (3, 1, n_markers, 3))
    phase = rng.uniform(0, 2 * np.pi, (3, 1, n_markers, 3))
    names = tuple(f"marker_{k:02d}" for k in range(n_markers))
    for start in range(0, n_frames, chunk):
        t = np.arange(start, min(start + chunk, n_frames))[None, :, None, None] / rate
        positions = centre + (amplitude * np.sin(2 * np.pi * frequency * t + phase)).sum(axis=0)
        positions[rng.random(positions.shape[:2]) < 0.02] = np.nan
        yield LabeledTraces.from_positions(positions, CaptureMeta(rate=rate), names=names)


def best_time(function, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def throughput_rows(paths: list[Path], repeats: int, scratch: Path) -> list[tuple]:
    import ezc3d

    from nrusd.capture.readers import read_capture
    from nrusd.usd import LayerProvenance, write_markers_layer

    rows = []
    provenance = LayerProvenance(tool="bench_ingest")
    for path in paths:
        out = scratch / "bench.usdc"
        bare = best_time(lambda: ezc3d.c3d(str(path)), repeats)
        read = best_time(lambda: read_capture(path), repeats)
        ingest = best_time(lambda: write_markers_layer(out, read_capture(path), provenance), repeats)
        frames = read_capture(path)
        rows.append((path.name, frames.n_frames, frames.n_points, bare, read, ingest))
    return rows


def peak_rss_mb(command: list[str]) -> tuple[float, float]:
    """(peak resident memory in MB, wall seconds) of ``command`` run as a child of a small watcher."""
    start = time.perf_counter()
    result = subprocess.run([sys.executable, "-c", PEAK_OF, *command], capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"benchmark command failed: {' '.join(command)}\n{result.stderr}")
    return int(result.stdout.strip().splitlines()[-1]) / 1024, time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hours", type=float, default=1.0, help="length of the synthetic session (default 1)")
    parser.add_argument("--markers", type=int, default=70)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--c3d-frames", type=int, default=60_000, help="frames of the large synthetic C3D")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--keep", type=Path, help="folder to keep the generated files in (default: a temp folder)")
    args = parser.parse_args(argv)

    from nrusd.capture.c3d import write_c3d
    from nrusd.capture.model import LabeledTraces
    from nrusd.capture.trc import write_trc

    scratch = args.keep or Path(tempfile.mkdtemp(prefix="nrusd-bench-"))
    scratch.mkdir(parents=True, exist_ok=True)
    big_c3d = scratch / "synthetic_large.c3d"
    chunks = list(smooth_session(args.c3d_frames, args.markers, args.rate, chunk=10_000, seed=1))
    write_c3d(big_c3d, LabeledTraces.from_positions(np.concatenate([c.positions for c in chunks]), chunks[0].meta,
                                                    names=chunks[0].names))
    del chunks
    paths = [SHARED_DATA / name for name in REAL_C3D if (SHARED_DATA / name).is_file()] + [big_c3d]

    print("(a) ingest throughput against a bare ezc3d read (best of %d, seconds)" % args.repeats)
    print(f"{'file':<34}{'frames':>8}{'samples':>10}{'ezc3d':>9}{'read':>9}{'ingest':>9}{'read/ez':>9}{'ingest/ez':>10}"
          f"{'Msample/s':>10}")
    for name, n_frames, n_points, bare, read, ingest in throughput_rows(paths, args.repeats, scratch):
        print(f"{name[:33]:<34}{n_frames:>8}{n_points:>10}{bare:>9.3f}{read:>9.3f}{ingest:>9.3f}"
              f"{read / bare:>9.2f}{ingest / bare:>10.2f}{n_points / ingest / 1e6:>10.2f}")

    n_frames = int(round(args.hours * 3600 * args.rate))
    session = scratch / "session.trc"
    start = time.perf_counter()
    write_trc(session, smooth_session(n_frames, args.markers, args.rate, chunk=10_000), n_frames=n_frames)
    generate = time.perf_counter() - start
    print(f"\n(b) {args.hours:g} h session: {n_frames} frames x {args.markers} markers at {args.rate:g} Hz, "
          f"TRC {session.stat().st_size / 2**20:.0f} MiB written in {generate:.0f} s (chunk by chunk)")
    out = scratch / "session.usd"
    ingest_cmd = [sys.executable, "-c", INGEST_MAIN, str(session), "-o", str(out), "-q", "--chunk-frames", "10000"]
    peak, wall = peak_rss_mb(ingest_cmd)
    clips = sorted((scratch / "session_clips").glob("markers.*.usdc"))
    clip_mb = sum(p.stat().st_size for p in clips) / 2**20
    print(f"{'run':<44}{'peak RSS MB':>12}{'wall s':>9}")
    print(f"{'nrusd ingest session.trc (value clips)':<44}{peak:>12.0f}{wall:>9.1f}   "
          f"{len(clips)} clips, {clip_mb:.0f} MiB; goal < 2048 MB: {'ok' if peak < 2048 else 'MISSED'}")
    bare_peak, bare_wall = peak_rss_mb([sys.executable, "-c", f"import ezc3d; ezc3d.c3d({str(big_c3d)!r})"])
    print(f"{'bare ezc3d read of synthetic_large.c3d':<44}{bare_peak:>12.0f}{bare_wall:>9.1f}")
    c3d_peak, c3d_wall = peak_rss_mb([sys.executable, "-c", INGEST_MAIN, str(big_c3d), "-o", str(scratch / "c3d.usd"),
                                      "-q", "--chunk-frames", "10000"])
    print(f"{'nrusd ingest synthetic_large.c3d (clips)':<44}{c3d_peak:>12.0f}{c3d_wall:>9.1f}   "
          f"(ezc3d reads a C3D whole: memory grows with the file)")
    if args.keep is None:
        import shutil

        shutil.rmtree(scratch, ignore_errors=True)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    sys.exit(main())
