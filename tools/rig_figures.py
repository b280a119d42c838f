"""Figures of the synthetic rope rigs: cost, inextensibility, stillness of the prefix, artifacts.

Usage: python tools/rig_figures.py [--seed 1]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from nrusd.capture.rigs import make_scene

ROPE_SCENES = ("dangling-ropes", "dropping-rope", "jump-rope", "ribbon")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    print("scene | seconds | markers | CPU s | max stretch | prefix motion (m) | seen | split duplicates | ghosts")
    for name in ROPE_SCENES:
        started = time.process_time()
        scene = make_scene(name, seed=args.seed)
        cpu = time.process_time() - started
        segments = np.linalg.norm(np.diff(scene.curves, axis=2), axis=-1)
        stretch = (segments / segments[0].mean(axis=-1, keepdims=True)).max() - 1
        prefix = scene.truth.positions[: scene.stationary_frames]
        seen = scene.visible_samples()
        duplicates = int((scene.frames.labels >= 0).sum() - seen.sum())
        print(f"{name} | {scene.n_frames / scene.truth.rate:.0f} | {scene.truth.n_markers} | {cpu:.2f} | {stretch:.1e} | "
              f"{np.abs(prefix - prefix.mean(0)).max():.1e} | {seen[scene.stationary_frames:].mean():.1%} | "
              f"{duplicates} | {(scene.frames.labels == -1).sum()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
