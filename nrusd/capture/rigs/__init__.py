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

# the scene modules register their scenes when imported
from nrusd.capture.rigs import rope_scenes, tree_scenes  # noqa: E402,F401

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
