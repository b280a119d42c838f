"""Speed and accuracy of the rope tracker and the whole rope chain (issue 3 targets).

Speed (default): a 60 s, 100 Hz scene of five ropes x five markers, a
30-marker actor and ghosts (the generator of tests/test_track.py) is
labeled and repaired by ``reconstruct_ropes``; the same run times a bare
per-frame baseline (cKDTree of the frame + linear_sum_assignment between
the previous frame's labels and the frame's points) and reports frames/s
and the ratio; ``track`` is the plain tracker (3.4.1), ``actor`` the rope
and actor separation with temporary markers (3.4.5) alone, by default the
consensus of three trackers (``TrackParams.consensus``); ``*_single`` is
the same with one tracker (``--no-consensus``). ``chain_midpoint`` is the chain with the printed
midpoint-displacement gap filler (``--gap-method midpoint``) instead of the
default constrained one. Single core: run with OMP_NUM_THREADS=1.

``--accuracy``: labeling accuracy on the rigs' rope scenes (several seeds,
``--seeds``) and on the real ropes of ../shared/data/deform-rope (made
unlabeled as in the tests), with the rope recall: the share of the true
rope markers' locations kept in their own trace (actor markers excluded),
for a single tracker and for the default consensus of three
(``TrackParams.consensus``); ``--adaptive`` compares the same with the
per-trace adaptive order (up to 3).

``--failure``: how forward differencing fails with growing accelerations
(3.6): accuracy and recall against the 99th-percentile acceleration; then,
per second of the jump rope rig (``--seeds``, ``--duration``), the rope
markers' peak speed, their locations seen and the share kept in their own
trace.

    OMP_NUM_THREADS=1 python tools/bench_track.py
    python tools/bench_track.py --accuracy [--seeds 1 2 3] [--duration 10] [--adaptive]
    python tools/bench_track.py --failure
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from nrusd.capture.model import UnlabeledFrames
from nrusd.eval.traces import evaluate_traces
from nrusd.eval.track_scenes import (
    real_rope_capture,
    rig_rope_selection,
    swinging_ropes,
)
from nrusd.repair.gaps import GapParams
from nrusd.track import (
    RopeSelection,
    TrackParams,
    match_source,
    score_labeling,
    track_markers,
    track_rope_and_actor,
)
from nrusd.track.pipeline import RopeParams, reconstruct_ropes

REPO = Path(__file__).resolve().parent.parent


def baseline_labeling(frames, radius: float) -> np.ndarray:
    """(F, M) source: last position of each label matched to the frame's points by Hungarian assignment."""
    first = frames.frame(0)
    last = first.copy()
    source = np.full((frames.n_frames, len(first)), -1, dtype=np.int64)
    source[0] = np.arange(len(first))
    for i in range(1, frames.n_frames):
        points = frames.frame(i)
        if not len(points):
            continue
        tree = cKDTree(points)
        k = min(4, len(points))
        distance, nearest = tree.query(last, k=k, distance_upper_bound=radius)
        distance, nearest = distance.reshape(len(last), k), nearest.reshape(len(last), k)
        cost = np.full((len(last), len(points)), 1e3)
        rows = np.repeat(np.arange(len(last)), k)
        ok = nearest.ravel() < len(points)
        cost[rows[ok], nearest.ravel()[ok]] = distance.ravel()[ok]
        r, c = linear_sum_assignment(cost)
        good = cost[r, c] < radius
        source[i, r[good]] = frames.frame_offsets[i] + c[good]
        last[r[good]] = points[c[good]]
    return source


def bench_speed(seconds: float, repeats: int) -> None:
    frames, truth, ropes = swinging_ropes(0, seconds, n_ropes=5, n_markers=5, spacing=0.15, rope_gap=0.3,
                                          n_actor=30, gap_rate=0.2, ghost_rate=10.0, jitter=0.0005)
    n_rope = sum(len(r) for r in ropes)
    selection = RopeSelection.around(truth.positions[0, :n_rope])
    labels = frames.labels
    # time labeling and repair only: without labels the chain skips its own scoring
    frames = UnlabeledFrames(frames.positions, frames.frame_offsets, frames.meta)
    print(f"scene: {frames.n_frames} frames, {truth.n_markers} markers ({n_rope} rope, {truth.n_markers - n_rope} actor), "
          f"{int((labels < 0).sum())} ghost locations")
    single = TrackParams(consensus=False)
    midpoint = RopeParams(gaps=GapParams(method="midpoint"))
    runs = {
        "baseline": lambda: baseline_labeling(frames, 0.04),
        "track": lambda: track_markers(frames),
        "actor": lambda: track_rope_and_actor(frames, TrackParams(), selection),
        "actor_single": lambda: track_rope_and_actor(frames, single, selection),
        "chain": lambda: reconstruct_ropes(frames, rope_selection=selection),
        "chain_single": lambda: reconstruct_ropes(frames, RopeParams(track=single), rope_selection=selection),
        "chain_midpoint": lambda: reconstruct_ropes(frames, midpoint, rope_selection=selection),
    }
    timings = {name: [] for name in runs}
    results = {}
    for _ in range(repeats):
        for name, run in runs.items():
            start = time.perf_counter()
            results[name] = run()
            timings[name].append(time.perf_counter() - start)
    base, plain, chain = results["baseline"], results["track"], results["chain"]
    best = {name: min(values) for name, values in timings.items()}
    for name, seconds_taken in best.items():
        print(f"{name:14s} {frames.n_frames / seconds_taken:8.0f} frames/s  ({seconds_taken:.2f} s, "
              f"{seconds_taken / best['baseline']:.2f} x baseline)")
    for name, source in (("baseline", base), ("track", plain.source)):
        scores = score_labeling(source, labels)
        print(f"{name:14s} accuracy {scores.accuracy:.5f} recall {scores.recall:.4f}")
    # the chain's traces are the ropes' alone: its recall counts the rope markers
    accuracy, recall = rope_scores(match_source(chain.traces, frames), labels, np.arange(n_rope))
    print(f"{'chain (rope)':14s} accuracy {accuracy:.5f} rope recall {recall:.4f}")
    print(f"chain rounds {chain.rounds}, converged {chain.report['converged']}")


def kept_in_own_trace(source: np.ndarray, labels: np.ndarray, rope_markers: np.ndarray) -> np.ndarray:
    """(P,) bool per input location: a true rope marker's location kept in that marker's trace."""
    scores = score_labeling(source, labels)
    present = source >= 0
    trace = np.broadcast_to(np.arange(source.shape[1]), source.shape)[present]
    points = source[present]
    kept = np.zeros(len(labels), dtype=bool)
    kept[points[(labels[points] == scores.marker_of_trace[trace]) & np.isin(labels[points], rope_markers)]] = True
    return kept


def rope_scores(source: np.ndarray, labels: np.ndarray, rope_markers: np.ndarray) -> tuple[float, float]:
    """(accuracy, rope recall): recall is the share of the true rope markers' locations kept in their own trace."""
    kept = kept_in_own_trace(source, labels, rope_markers)
    return score_labeling(source, labels).accuracy, float(kept.sum() / max(np.isin(labels, rope_markers).sum(), 1))


# labelings compared by --accuracy: the single tracker of 3.4.1 and the default consensus of three
ACCURACY_VARIANTS = {"single": {"consensus": False}, "consensus": {}}
ADAPTIVE_VARIANTS = {"adaptive": {"consensus": False, "order": 3, "adaptive_order": True},
                     "adaptive+consensus": {"order": 3, "adaptive_order": True}}


ACCURACY_SCENES = ("dangling-ropes", "jump-rope", "dropping-rope", "ribbon", "real")


def bench_accuracy(duration: float, seeds: list[int], adaptive: bool, scenes: list[str]) -> None:
    from nrusd.capture.rigs import make_scene

    variants = ADAPTIVE_VARIANTS if adaptive else ACCURACY_VARIANTS
    chains = {}  # (scene, labeling) -> chain accuracy per seed
    print("scene           seed  dur  labeling            tracker acc  chain acc  rope recall  swaps left  "
          "stretched (truth not)  converged")
    stretched = {}  # (scene, labeling) -> segment-frames stretched where the truth is not, per seed
    recalls = {}  # (scene, labeling) -> rope recall per seed
    for name in (scene for scene in ACCURACY_SCENES[:-1] if scene in scenes):
        for seed in seeds:
            scene = make_scene(name, seed=seed, duration=duration)
            rope_markers = np.nonzero(scene.rope_of_trace >= 0)[0]
            selection = rig_rope_selection(scene)
            for label, options in variants.items():
                track = TrackParams(stationary_seconds=scene.stationary_frames / scene.rate, **options)
                result = reconstruct_ropes(scene.frames, RopeParams(track=track, gaps=GapParams(method="midpoint")),
                                           rope_selection=selection)
                tracker = result.report["labeling_tracker"]["accuracy"]
                chain, recall = rope_scores(match_source(result.traces, scene.frames), scene.frames.labels, rope_markers)
                scores = evaluate_traces(result.traces, scene.truth, result.structure)
                chains.setdefault((name, label), []).append(chain)
                recalls.setdefault((name, label), []).append(recall)
                stretched.setdefault((name, label), []).append(scores["stretch"]["stretched_where_truth_is_not"])
                print(f"{name:15s} {seed:4d} {duration:4.0f}  {label:18s}  {tracker:11.5f}  {chain:9.5f}  {recall:11.4f}  "
                      f"{scores['swaps_left']:10d}  {scores['stretch']['stretched_where_truth_is_not']:21d}  "
                      f"{result.report['converged']}")
    files = sorted((REPO.parent / "shared" / "data" / "deform-rope").glob("DLO*/eval/*.npz")) if "real" in scenes else []
    for path in files:
        for seed in seeds:
            frames = real_rope_capture(path, seed)
            for label, options in variants.items():
                params = RopeParams(track=TrackParams(**options), gaps=GapParams(method="midpoint"))
                chain = reconstruct_ropes(frames, params).report["labeling"]
                chains.setdefault(("real ropes", label), []).append(chain["accuracy"])
                recalls.setdefault(("real ropes", label), []).append(chain["recall"])
                print(f"real {path.parent.parent.name}/{path.name:7s} seed {seed} {label:18s}: chain accuracy "
                      f"{chain['accuracy']:.5f} recall {chain['recall']:.4f}")


    for (name, label), values in chains.items():
        target = TARGETS.get(name, 0.99)
        over = stretched.get((name, label), [])
        print(f"summary {name:15s} {label:18s}: chain accuracy mean {np.mean(values):.5f} min {np.min(values):.5f}, "
              f"{sum(v >= target for v in values)} of {len(values)} >= {target:.1%}; "
              f"rope recall mean {np.mean(recalls[name, label]):.4f}"
              + (f"; stretched where the truth is not: {sum(over)} segment-frames, on {sum(v > 0 for v in over)} of "
                 f"{len(over)} seeds" if over else ""))


# issue 3's labeling accuracy targets: dangling ropes 99.9 %, the jump rope with an actor and real ropes 99 %
TARGETS = {"dangling-ropes": 0.999}


def bench_failure() -> None:
    """Accuracy as the swing gets faster (3.6: forward differencing fails at large accelerations)."""
    print("tempo  p99 speed m/s  p99 accel m/s^2  tracker accuracy  recall  chain accuracy  recall")
    for tempo in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0):
        frames, truth, _ = swinging_ropes(3, 6.0, n_ropes=5, n_markers=5, spacing=0.15, rope_gap=0.3, amplitude=0.8,
                                          tempo=tempo, gap_rate=0.2, ghost_rate=5.0, jitter=0.0005)
        speed = np.linalg.norm(np.diff(truth.positions, axis=0), axis=2) * truth.rate
        acceleration = np.linalg.norm(np.diff(truth.positions, 2, axis=0), axis=2) * truth.rate ** 2
        scores = score_labeling(track_markers(frames).source, frames.labels)
        chain = reconstruct_ropes(frames, RopeParams(gaps=GapParams(method="midpoint"))).report["labeling"]
        print(f"{tempo:5.1f}  {np.percentile(speed, 99):13.2f}  {np.percentile(acceleration, 99):15.1f}  "
              f"{scores.accuracy:16.5f}  {scores.recall:.4f}  {chain['accuracy']:14.5f}  {chain['recall']:.4f}")


def bench_jump_rope_failure(seeds: list[int], duration: float) -> None:
    """Where the jump rope rig is lost: per second, the rope markers' peak speed, locations seen and share kept."""
    from nrusd.capture.rigs import make_scene

    print("\njump rope rig: per second of the take, the rope markers' peak speed (m/s, 99th percentile over the "
          "markers), their locations per marker and frame (split duplicates count) and the share of those kept in "
          "their own trace")
    for seed in seeds:
        scene = make_scene("jump-rope", seed=seed, duration=duration)
        rope_markers = np.nonzero(scene.rope_of_trace >= 0)[0]
        track = TrackParams(stationary_seconds=scene.stationary_frames / scene.rate)
        result = reconstruct_ropes(scene.frames, RopeParams(track=track, gaps=GapParams(method="midpoint")),
                                   rope_selection=rig_rope_selection(scene))
        labels = scene.frames.labels
        kept = kept_in_own_trace(match_source(result.traces, scene.frames), labels, rope_markers)
        per_second = round(scene.rate)
        second = scene.frames.frame_of_point() // per_second
        is_rope = np.isin(labels, rope_markers)
        truth = scene.truth.positions[:, rope_markers]
        speed = np.r_[0.0, np.percentile(np.linalg.norm(np.diff(truth, axis=0), axis=2) * scene.rate, 99, axis=1)]
        rows = []
        for s in range(int(second.max()) + 1):
            frames = slice(s * per_second, (s + 1) * per_second)
            visible = is_rope[second == s].sum() / (len(rope_markers) * len(speed[frames]))
            share = kept[(second == s) & is_rope].sum() / max(is_rope[second == s].sum(), 1)
            rows.append(f"{s}s {speed[frames].max():5.1f} {visible:4.2f} {share:4.2f}")
        print(f"seed {seed:3d}: " + " | ".join(rows))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0, help="scene length for the speed run")
    parser.add_argument("--repeats", type=int, default=2, help="timing repeats (the best counts)")
    parser.add_argument("--accuracy", action="store_true", help="accuracy on rigs scenes and real ropes")
    parser.add_argument("--duration", type=float, default=10.0, help="rigs scene length for --accuracy")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3], help="rig and real-rope seeds for --accuracy")
    parser.add_argument("--adaptive", action="store_true", help="--accuracy with the adaptive order (up to 3)")
    parser.add_argument("--scenes", nargs="+", choices=ACCURACY_SCENES, default=list(ACCURACY_SCENES),
                        help="--accuracy on these rigs scenes ('real': the real ropes)")
    parser.add_argument("--failure", action="store_true", help="accuracy against acceleration")
    args = parser.parse_args()
    if args.accuracy:
        bench_accuracy(args.duration, args.seeds, args.adaptive, args.scenes)
    elif args.failure:
        bench_failure()
        bench_jump_rope_failure(args.seeds, args.duration)
    else:
        bench_speed(args.seconds, args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
