"""Synthetic capture rigs with ground truth (issue 2, section 5).

Real rope and tree captures with ground truth are scarce, so every later
stage is measured on these scenes: physically plausible motion, a
stationary prefix (3.4.1), optical artifacts (2.3, 2.4.1, 3.3, 4.4), all
deterministic from a seed.

>>> from nrusd.capture.rigs import make_scene, ArtifactParams
>>> scene = make_scene("dangling-ropes", seed=1, duration=3.0, artifacts=ArtifactParams.none())
>>> scene.truth.positions.shape
(300, 25, 3)
"""
import importlib

from nrusd.capture.rigs.artifacts import ArtifactParams, motion_blur_weight, observe_markers, occlusion_mask
from nrusd.capture.rigs.scene import (
    CAPTURE_RATE,
    SCENES,
    RopeScene,
    SyntheticScene,
    capture_truth_and_frames,
    make_scene,
    register_scene,
    scene_streams,
)

# Modules that register scenes when imported; a module not (yet) in the tree is skipped.
SCENE_MODULES = ("rope_scenes", "tree_scenes")

for _module in SCENE_MODULES:
    try:
        importlib.import_module(f"{__name__}.{_module}")
    except ModuleNotFoundError as _error:
        if _error.name != f"{__name__}.{_module}":
            raise

__all__ = [
    "ArtifactParams",
    "CAPTURE_RATE",
    "RopeScene",
    "SCENES",
    "SyntheticScene",
    "capture_truth_and_frames",
    "make_scene",
    "motion_blur_weight",
    "observe_markers",
    "occlusion_mask",
    "register_scene",
    "scene_streams",
]
