"""Tree motion repair (2.5) on the tree-branches rig, against the rig's truth.

Three protocols on complete true traces of a swaying tree (stationary, low
wind, high wind phases):

1. spikes (2.5.1): pops of 2-5 cm injected at random samples; detection
   precision / recall and the error left after the Bezier bridges;
2. small gaps (2.5.2): random gaps of 10-100 frames; mean error of the
   neighbour fill against linear interpolation on the very same gaps;
3. large gaps (2.5.3): the fastest markers (tips) lost for the whole
   high-wind phase; SVR from the skeleton neighbour, trained on low wind,
   against holding the low-wind mean position.

Usage: python tools/eval_tree_repair.py [--seeds 3] [--duration 30]
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from nrusd.capture.model import LabeledTraces
from nrusd.capture.rigs import ArtifactParams, make_scene
from nrusd.repair.tree_motion import TreeRepairParams, detect_spikes, fill_large_gaps, fill_small_gaps, replace_spikes


def spike_protocol(truth: LabeledTraces, rng) -> tuple[float, float, float]:
    positions = truth.positions.copy()
    n = 200
    frames = rng.integers(5, truth.n_frames - 5, n)
    columns = rng.integers(0, truth.n_markers, n)
    positions[frames, columns] += rng.normal(size=(n, 3)) * rng.uniform(0.02, 0.05, (n, 1)) / np.sqrt(3)
    traces = truth.replace(positions=positions)
    found = detect_spikes(traces)
    injected = np.zeros_like(found)
    injected[frames, columns] = True
    hit = found & injected
    bridged = replace_spikes(traces, found)
    error = np.linalg.norm(bridged.positions[hit] - truth.positions[hit], axis=1).mean()
    return hit.sum() / injected.sum(), hit.sum() / max(found.sum(), 1), error


def small_gap_protocol(truth: LabeledTraces, rng) -> tuple[float, float]:
    positions = truth.positions.copy()
    holes = []
    for _ in range(60):
        length = int(rng.integers(10, 101))
        column = int(rng.integers(0, truth.n_markers))
        start = int(rng.integers(1, truth.n_frames - length - 1))
        if np.isnan(positions[start - 1:start + length + 1, column]).any():
            continue
        positions[start:start + length, column] = np.nan
        holes.append((column, start, length))
    filled = fill_small_gaps(truth.replace(positions=positions, provenance=LabeledTraces.from_positions(
        positions, truth.meta).provenance))
    ours, linear = [], []
    for column, start, length in holes:
        span = slice(start, start + length)
        true = truth.positions[span, column]
        ours.append(np.linalg.norm(filled.positions[span, column] - true, axis=1).mean())
        u = (np.arange(1, length + 1) / (length + 1))[:, None]
        line = (1 - u) * truth.positions[start - 1, column] + u * truth.positions[start + length, column]
        linear.append(np.linalg.norm(line - true, axis=1).mean())
    return float(np.mean(ours)), float(np.mean(linear))


def large_gap_protocol(scene, truth: LabeledTraces, sort_by_displacement: bool) -> tuple[float, float]:
    high, low = scene.phase == 2, scene.phase == 1
    sway = np.nanstd(truth.positions[high], axis=0).sum(axis=1)
    lost = np.argsort(sway)[-5:]  # the five fastest markers
    positions = truth.positions.copy()
    positions[np.ix_(high, lost)] = np.nan
    holed = LabeledTraces.from_positions(positions, truth.meta)
    filled = fill_large_gaps(holed, scene.marker_parent, low, TreeRepairParams(sort_by_displacement=sort_by_displacement))
    true = truth.positions[np.ix_(high, lost)]
    error = np.nanmean(np.linalg.norm(filled.positions[np.ix_(high, lost)] - true, axis=2))
    hold = np.linalg.norm(truth.positions[np.ix_(low, lost)].mean(axis=0) - true, axis=2).mean()
    return float(error), float(hold)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=30.0)
    args = parser.parse_args()
    print("seed | spike recall | precision | error after bridge (mm) | small gaps: ours / linear (mm) | "
          "large gaps SVR sorted / time-aligned / hold (mm)")
    for seed in range(args.seeds):
        scene = make_scene("tree-branches", seed, duration=args.duration, artifacts=ArtifactParams.none())
        truth = scene.truth
        rng = np.random.default_rng(seed)
        recall, precision, bridge_error = spike_protocol(truth, rng)
        ours, linear = small_gap_protocol(truth, rng)
        sorted_error, hold = large_gap_protocol(scene, truth, True)
        aligned_error, _ = large_gap_protocol(scene, truth, False)
        print(f"{seed} | {recall:.3f} | {precision:.3f} | {bridge_error * 1e3:.2f} | {ours * 1e3:.2f} / {linear * 1e3:.2f}"
              f" | {sorted_error * 1e3:.1f} / {aligned_error * 1e3:.1f} / {hold * 1e3:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
