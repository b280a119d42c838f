"""Skeleton edge accuracy: the ablation of Fig. 2.3 and the improved cost (dissertation 2.4.1).

Rows: variance only, position only, all three paper terms, improved cost.
Columns: synthetic ``tree-branches`` rigs (about 100 markers, several seeds,
default artifacts: gaps, ghosts, jitter, split duplicates; traces from the
rig's labels, duplicates merged by 2.4.1 step 1), and the real branched wires
of ../shared/data/deft-branched-wire against their true topology; and the
rig built on the real QSM structures of ../shared/data/treeqsm and rtwig.

    /work/venv/bin/python tools/eval_skeleton.py [--seeds 5] [--data ../shared/data]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from nrusd.capture.model import CaptureMeta, LabeledTraces, traces_from_labeled_frames
from nrusd.capture.rigs import make_scene
from nrusd.eval.skeleton import edge_accuracy
from nrusd.tree.skeleton import SkeletonParams, deduplicate_frames, estimate_skeleton

ABLATION = {
    "variance only (Fig. 2.3 left)": SkeletonParams(alpha=0, beta=0, gamma=1),
    "position only (Fig. 2.3 middle)": SkeletonParams(alpha=1, beta=0, gamma=0),
    "all three terms (paper, 2.4.1)": SkeletonParams(),
    "improved (directed Prim)": SkeletonParams(cost="improved"),
    # wires have no growth direction: the same cost without the forward-growth (turn) prior
    "improved, turn = 0": SkeletonParams(cost="improved", turn=0.0),
}


def rig_traces(scene) -> tuple[LabeledTraces, int]:
    """Traces of a tree-branches rig from its labels, split duplicates merged (2.4.1 step 1), and its trunk-base column."""
    frames = deduplicate_frames(scene.frames, SkeletonParams().duplicate_distance)
    return traces_from_labeled_frames(frames, scene.n_markers), int(np.flatnonzero(scene.marker_parent < 0)[0])


def deft_parent(topology: dict) -> np.ndarray:
    """(N,) true parent vertex of a DEFT branched wire, rooted at vertex 0 (an end of the main branch)."""
    n_parent, n_child1 = topology["n_parent"], topology["n_child1"]
    parent = np.arange(-1, topology["n_vertices"] - 1)
    first1, first2 = n_parent, n_parent + n_child1 - 1
    parent[first1] = topology["coupling"][0]
    if topology["child2_on_child1"]:
        # branch-local index k of child 1 is column n_parent + k - 1 (local 0 is the junction on the parent)
        local = topology["coupling"][1]
        parent[first2] = topology["coupling"][0] if local == 0 else n_parent + local - 1
    else:
        parent[first2] = topology["coupling"][1]
    return parent


def deft_cases(data: Path):
    """(name, traces, true parent) of every DEFT recording."""
    root = data / "deft-branched-wire"
    topologies = json.loads((root / "topology_from_DEFT_train.json").read_text())
    for path in sorted(root.glob("BDLO*/eval/*.npz")):
        wire = path.parts[-3]
        record = np.load(path, allow_pickle=False)
        traces = LabeledTraces.from_positions(record["positions"], CaptureMeta(rate=float(record["rate_hz"])))
        yield f"{wire} {path.stem.split('_')[-2]}", traces, deft_parent(topologies[wire])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    args = parser.parse_args()

    columns: dict[str, dict[str, float]] = {name: {} for name in ABLATION}
    timings: dict[str, list[float]] = {name: [] for name in ABLATION}
    n_markers = []
    for seed in range(args.seeds):
        scene = make_scene("tree-branches", seed=seed)
        traces, root = rig_traces(scene)
        n_markers.append(scene.n_markers)
        for name, params in ABLATION.items():
            start = time.perf_counter()
            skeleton = estimate_skeleton(traces, params, root=root)
            timings[name].append(time.perf_counter() - start)
            columns[name][f"rig seed {seed}"] = edge_accuracy(skeleton.parent, scene.marker_parent)
    for label, qsm in (("qsm treeqsm", args.data / "treeqsm" / "qsm.mat"), ("qsm rtwig", args.data / "rtwig" / "QSM.csv")):
        if not qsm.is_file():
            continue
        # the same rig on a real branching structure scaled to 2.2 m (more markers: the QSMs branch more)
        scene = make_scene("tree-branches", seed=0, qsm=str(qsm))
        traces, root = rig_traces(scene)
        for name, params in ABLATION.items():
            skeleton = estimate_skeleton(traces, params, root=root)
            columns[name][f"{label} ({scene.n_markers})"] = edge_accuracy(skeleton.parent, scene.marker_parent)
    if (args.data / "deft-branched-wire").is_dir():
        for case, traces, parent in deft_cases(args.data):
            for name, params in ABLATION.items():
                skeleton = estimate_skeleton(traces, params, root=0)
                columns[name][case] = edge_accuracy(skeleton.parent, parent)
    case_names = list(next(iter(columns.values())))
    print(f"tree-branches rigs: {args.seeds} seeds, {min(n_markers)}-{max(n_markers)} markers, 1800 frames each")
    header = f"{'cost':34s} {'rigs mean':>9s} " + " ".join(f"{c[-17:]:>17s}" for c in case_names) + f" {'ms/rig':>7s}"
    print(header)
    for name, values in columns.items():
        rig = [v for c, v in values.items() if c.startswith("rig")]
        cells = " ".join(f"{100 * values[c]:16.1f}%" for c in case_names)
        print(f"{name:34s} {100 * np.mean(rig):8.1f}% {cells} {1000 * np.mean(timings[name]):7.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
