"""Fig. 3.8 benchmark: mean error against gap length for our gap filler and its peers.

Cuts N random held-back gaps (5..100 frames; one at a time, into otherwise
complete data) into the real ropes of ../shared/data/deform-rope and into the
synthetic rope rigs (nrusd.capture.rigs, when present), fills each with every
filler, and writes mean error per gap length as CSV and a PNG plot, per data
source and for all together; prints a summary by gap-length band.

    /work/venv/bin/python tools/bench_gapfill.py --gaps 5000 --out /tmp/gapfill
    /work/venv/bin/python tools/bench_gapfill.py --gaps 500 --sources real   # quick look
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# one BLAS thread: the fillers do many small factorisations, which threads only slow down on a shared machine
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import numpy as np  # noqa: E402

from nrusd.deliver.preview import plot_lines  # noqa: E402
from nrusd.eval.gapfill import (  # noqa: E402
    RopeData,
    error_by_length,
    gap_errors,
    random_gaps,
    standard_fillers,
    write_csv,
)
from nrusd.rope.structure import RopeStructure  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
DEFORM_ROPE = REPO.parent / "shared" / "data" / "deform-rope"
RIG_SCENES = ("dangling-ropes", "dropping-rope", "jump-rope", "ribbon")
BANDS = (5, 10, 20, 40, 60, 80, 101)


def real_ropes() -> list[RopeData]:
    """The DEFORM recordings: markers in known order along one rope, no gaps; rest lengths = mean lengths."""
    data = []
    for path in sorted(DEFORM_ROPE.glob("*/eval/*.npz")):
        with np.load(path, allow_pickle=False) as archive:
            positions = np.asarray(archive["positions"], dtype=np.float64)
            rate = float(archive["rate_hz"])
        lengths = np.linalg.norm(np.diff(positions, axis=1), axis=2).mean(axis=0)
        structure = RopeStructure((np.arange(positions.shape[1]),), (lengths,))
        data.append(RopeData(f"{path.parent.parent.name}/{path.stem}", positions, structure, rate))
    return data


def rig_ropes(duration: float, seed: int) -> list[RopeData]:
    """Rope markers of each rig scene (truth without artifacts), actor markers left out."""
    try:
        from nrusd.capture.rigs import ArtifactParams, make_scene
    except ImportError:
        return []
    data = []
    for name in RIG_SCENES:
        try:
            scene = make_scene(name, seed=seed, duration=duration, artifacts=ArtifactParams.none())
        except Exception as error:  # a rig still being built must not stop the benchmark
            print(f"skipping rig {name}: {type(error).__name__}: {error}", file=sys.stderr)
            continue
        columns = np.concatenate(scene.structure.ropes)
        remap = {int(c): i for i, c in enumerate(columns)}
        structure = RopeStructure(tuple(np.array([remap[int(c)] for c in rope]) for rope in scene.structure.ropes),
                                  scene.structure.rest_lengths)
        data.append(RopeData(name, scene.truth.positions[:, columns], structure, scene.truth.rate))
    return data


def summarize(label: str, gaps: np.ndarray, errors: dict[str, np.ndarray]) -> None:
    lengths = gaps[:, 3] - gaps[:, 2]
    names = list(errors)
    print(f"\n{label}: {len(gaps)} gaps, mean error (mm) by gap length")
    print("frames   " + " ".join(f"{name:>10s}" for name in names) + "   ours/linear")
    for lo, hi in zip(BANDS[:-1], BANDS[1:]):
        band = (lengths >= lo) & (lengths < hi)
        if band.any():
            row = [errors[name][band].mean() * 1000 for name in names]
            ratio = errors["linear"][band].mean() / errors["ours"][band].mean()
            print(f"{lo:3d}-{hi - 1:3d}  " + " ".join(f"{v:10.2f}" for v in row) + f"   {ratio:8.1f}x")
    lengths_, counts, means = error_by_length(gaps, errors)
    peers = [name for name in names if name not in ("ours", "midpoint")]
    losing = [int(L) for i, L in enumerate(lengths_) if any(means["ours"][i] >= means[p][i] for p in peers)]
    print(f"gap lengths where a peer's mean error is not above ours: {losing or 'none'}")
    # the margin that matters is per length: ours over the best peer at that length, tightest first
    best = np.stack([means[p] for p in peers]).argmin(axis=0)
    margin = means["ours"] / np.stack([means[p] for p in peers]).min(axis=0)
    tightest = ", ".join(f"{int(lengths_[i])} frames {margin[i]:.3f} ({peers[best[i]]})" for i in np.argsort(margin)[::-1][:3])
    print(f"tightest lengths, ours / best peer: {tightest}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--gaps", type=int, default=5000, help="held-back gaps per source group (default 5000)")
    parser.add_argument("--sources", choices=["all", "real", "rigs"], default="all")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of each rig scene")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("gapfill_bench"), help="output folder for CSV and PNG")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    groups = {}
    if args.sources in ("all", "real"):
        groups["real"] = real_ropes()
    if args.sources in ("all", "rigs"):
        groups["rigs"] = rig_ropes(args.duration, args.seed)
    fillers = standard_fillers()
    for label, data in groups.items():
        if not data:
            print(f"{label}: no data", file=sys.stderr)
            continue
        started = time.perf_counter()
        gaps = random_gaps(data, args.gaps, seed=args.seed)
        errors = gap_errors(data, gaps, fillers)
        lengths, counts, means = error_by_length(gaps, errors)
        write_csv(args.out / f"gapfill_{label}.csv", lengths, counts, means)
        plot_lines(args.out / f"gapfill_{label}.png", lengths, {name: m * 1000 for name, m in means.items()},
                   x_label="gap length (frames)", y_label="mean error (mm)", title=f"Fig. 3.8 protocol, {label} ropes")
        summarize(f"{label} ({', '.join(d.name for d in data)}; {time.perf_counter() - started:.0f} s)", gaps, errors)
    print(f"\nwrote {args.out}/gapfill_*.csv and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
