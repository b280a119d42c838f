"""Regenerate the embedded demo inputs in assets/ from the synthetic capture rigs.

The assets are written in a real capture format (C3D, millimetres, Z up, as
most optical systems export) so that ``nrusd demo`` exercises the reader and
its unit and axis conversions. Unlabeled scenes are stored as C3D does for
unlabeled trajectories: frame by frame, point k of a frame in slot ``*k``.

Usage: python tools/make_assets.py
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from nrusd.capture.c3d import write_c3d
from nrusd.capture.model import LabeledTraces, UnlabeledFrames, traces_from_labeled_frames
from nrusd.capture.rigs import make_scene

ASSETS = Path(__file__).resolve().parent.parent / "assets"

# (file name, scene, seed, duration in s, keep labels): small enough to keep in the repository
ASSET_SCENES = [
    ("dangling_ropes.c3d", "dangling-ropes", 3, 6.0, False),
    ("tree_tips.c3d", "tree-tips", 5, 6.0, False),
    ("tree_branches.c3d", "tree-branches", 5, 6.0, True),
]


def unlabeled_slots(frames: UnlabeledFrames) -> LabeledTraces:
    """An unlabeled cloud as C3D slots ``*0 .. *K-1``: point k of each frame in slot k, NaN-padded."""
    n_slots = int(frames.counts.max())
    slots = np.full((frames.n_frames, n_slots, 3), np.nan)
    slot_of_point = np.arange(frames.n_points) - np.repeat(frames.frame_offsets[:-1], frames.counts)
    slots[frames.frame_of_point(), slot_of_point] = frames.positions
    return LabeledTraces.from_positions(slots, frames.meta, names=tuple(f"*{k}" for k in range(n_slots)))


def main() -> int:
    for file_name, scene_name, seed, duration, keep_labels in ASSET_SCENES:
        scene = make_scene(scene_name, seed, duration=duration)
        if keep_labels:  # the observed cloud with its true labels (ghosts and split duplicates left out)
            traces = traces_from_labeled_frames(scene.frames, n_markers=scene.truth.n_markers)
        else:
            traces = unlabeled_slots(scene.frames)
        path = write_c3d(ASSETS / file_name, traces, units="mm", up_axis="Z")
        print(f"{path}: {scene_name} seed {seed}, {traces.n_frames} frames, {traces.n_markers} slots, "
              f"{path.stat().st_size / 1e3:.0f} kB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
