"""An articulated rigid-segment actor with about thirty skin markers, posed by forward kinematics.

The jump-rope scene (3.3, 3.5, Fig. 3.7) needs a human whose markers move
rigidly with their bones while the rope markers do not; 3.4.5 separates the
two. The body is a joint tree (pelvis, spine, chest, head, arms, legs) with
adult proportions (about 1.75 m tall); markers sit at fixed offsets in their
segment's frame, in the spirit of the Plug-in-Gait marker set. Units are
metres, Y up; the actor faces +Z, so its left is +X.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

PELVIS_HEIGHT = 0.95  # m: hip height of a 1.75 m adult (Drillis & Contini segment ratios, ~0.53 H)


@dataclass(frozen=True)
class Body:
    """A joint tree with markers.

    Parameters
    ----------
    joint_names : tuple of J str
    parents : (J,) int64
        Parent joint index, -1 for the root (joint 0); parents come first.
    offsets : (J, 3) float64
        Joint position in its parent's frame in the T pose, metres (the root's is its height).
    marker_names : tuple of Mk str
    marker_joints : (Mk,) int64
        Segment (joint) each marker is fixed to.
    marker_offsets : (Mk, 3) float64
        Marker position in its joint's frame, metres.
    """

    joint_names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    marker_names: tuple[str, ...]
    marker_joints: np.ndarray
    marker_offsets: np.ndarray

    def joint(self, name: str) -> int:
        return self.joint_names.index(name)

    @property
    def n_markers(self) -> int:
        return len(self.marker_names)


def _right_side(name: str) -> str:
    """The right-side twin of a left-side name: ``l_knee`` -> ``r_knee``, ``LKNE`` -> ``RKNE``."""
    twin = {"l": "r", "L": "R"}.get(name[:1])
    return name if twin is None else twin + name[1:]


def _mirror(entries: list[tuple[str, str, tuple[float, float, float]]]) -> list:
    """Left-side (name, parent, offset) entries followed by their right-side mirror images (x -> -x)."""
    right = [(_right_side(name), _right_side(parent), (-x, y, z)) for name, parent, (x, y, z) in entries]
    return entries + right


def default_body() -> Body:
    """The actor of the jump-rope scene: 18 joints, 32 markers."""
    joints = [("pelvis", "", (0.0, PELVIS_HEIGHT, 0.0)), ("spine", "pelvis", (0.0, 0.12, 0.0)),
              ("chest", "spine", (0.0, 0.22, 0.0)), ("head", "chest", (0.0, 0.27, 0.0))]
    limbs = _mirror([
        ("l_shoulder", "chest", (0.18, 0.15, 0.0)), ("l_elbow", "l_shoulder", (0.28, 0.0, 0.0)),
        ("l_wrist", "l_elbow", (0.25, 0.0, 0.0)), ("l_hand", "l_wrist", (0.08, 0.0, 0.0)),
        ("l_hip", "pelvis", (0.09, -0.05, 0.0)), ("l_knee", "l_hip", (0.0, -0.42, 0.0)),
        ("l_ankle", "l_knee", (0.0, -0.42, 0.0)),
    ])
    joints += [(name, parent, offset) for name, parent, offset in limbs]
    names = tuple(name for name, _, _ in joints)
    parents = np.array([names.index(parent) if parent else -1 for _, parent, _ in joints], dtype=np.int64)
    offsets = np.array([offset for _, _, offset in joints], dtype=np.float64)
    markers = [
        ("LFHD", "head", (0.07, 0.06, 0.08)), ("RFHD", "head", (-0.07, 0.06, 0.08)),
        ("LBHD", "head", (0.07, 0.06, -0.09)), ("RBHD", "head", (-0.07, 0.06, -0.09)),
        ("C7", "chest", (0.0, 0.22, -0.08)), ("CLAV", "chest", (0.0, 0.17, 0.08)),
        ("STRN", "chest", (0.0, 0.02, 0.12)), ("T10", "spine", (0.0, 0.05, -0.12)),
        ("LASI", "pelvis", (0.12, 0.0, 0.09)), ("RASI", "pelvis", (-0.12, 0.0, 0.09)),
        ("LPSI", "pelvis", (0.05, 0.02, -0.1)), ("RPSI", "pelvis", (-0.05, 0.02, -0.1)),
    ]
    markers += _mirror([
        ("LSHO", "l_shoulder", (0.0, 0.05, 0.0)), ("LELB", "l_elbow", (0.0, 0.0, -0.04)),
        ("LWRA", "l_wrist", (0.0, 0.02, 0.03)), ("LWRB", "l_wrist", (0.0, 0.02, -0.03)),
        ("LFIN", "l_hand", (0.02, 0.0, 0.0)), ("LTHI", "l_hip", (0.07, -0.22, 0.0)),
        ("LKNE", "l_knee", (0.05, 0.0, 0.0)), ("LANK", "l_ankle", (0.04, 0.0, 0.0)),
        ("LHEE", "l_ankle", (0.0, -0.03, -0.06)), ("LTOE", "l_ankle", (0.0, -0.04, 0.14)),
    ])
    return Body(
        joint_names=names,
        parents=parents,
        offsets=offsets,
        marker_names=tuple(name for name, _, _ in markers),
        marker_joints=np.array([names.index(joint) for _, joint, _ in markers], dtype=np.int64),
        marker_offsets=np.array([offset for _, _, offset in markers], dtype=np.float64),
    )


def pose_body(
    body: Body, root_translation: np.ndarray, local_rotations: dict[str, Rotation]
) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics over T time samples.

    Parameters
    ----------
    root_translation : (T, 3) float
        Root joint position in metres (replaces its T-pose offset).
    local_rotations : dict of joint name -> Rotation of length T
        Rotation of each joint's frame relative to its parent's; absent joints keep the T pose.

    Returns
    -------
    joints : (T, J, 3) float64
        Joint positions in metres.
    markers : (T, Mk, 3) float64
        Marker positions in metres.
    """
    n_times = len(root_translation)
    identity = Rotation.identity(n_times)
    world_rotation: list[Rotation] = []
    joints = np.empty((n_times, len(body.joint_names), 3))
    for index, name in enumerate(body.joint_names):
        local = local_rotations.get(name, identity)
        parent = body.parents[index]
        if parent < 0:
            joints[:, index] = root_translation
            world_rotation.append(local)
        else:
            joints[:, index] = joints[:, parent] + world_rotation[parent].apply(body.offsets[index])
            world_rotation.append(world_rotation[parent] * local)
    markers = np.empty((n_times, body.n_markers, 3))
    for column, (joint, offset) in enumerate(zip(body.marker_joints, body.marker_offsets)):
        markers[:, column] = joints[:, joint] + world_rotation[joint].apply(offset)
    return joints, markers


def smoothstep(x: np.ndarray) -> np.ndarray:
    """0 below 0, 1 above 1, C1-smooth in between (for blending poses and ramping motions)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True)
class JumpRopeMotion:
    """Timing and amplitudes of the jump-rope performance (3.5, Fig. 3.7)."""

    stationary_seconds: float = 1.5  # T pose (3.3), >= 1 s (3.4.1)
    pose_seconds: float = 1.0  # T pose to jumping stance
    ramp_seconds: float = 1.5  # turning and hopping grow to full amplitude
    turn_frequency: float = 1.6  # Hz, one hop per turn: a relaxed skipping pace
    hop_height: float = 0.07  # m feet off the ground at the top of a hop
    knee_crouch: float = 0.04  # m the pelvis drops on landing
    shoulder_swing: float = 0.35  # rad forward/back arm swing that, with the elbow, draws the hand circles
    elbow_swing: float = 0.45  # rad elbow flexion swing, a quarter turn out of phase
    phase: float = 0.0  # rad phase of the turning


def jump_rope_pose(body: Body, times: np.ndarray, motion: JumpRopeMotion) -> tuple[np.ndarray, dict[str, Rotation]]:
    """Root translation (T, 3) and local joint rotations of the actor at ``times`` seconds.

    T pose until ``motion.stationary_seconds``, then a blend into the
    stance (arms down, elbows bent forward, knees slightly bent) and hops
    with the hands circling in the sagittal plane at the turn frequency.
    """
    t = np.asarray(times, dtype=np.float64)
    stance = smoothstep((t - motion.stationary_seconds) / motion.pose_seconds)
    amplitude = smoothstep((t - motion.stationary_seconds - motion.pose_seconds) / motion.ramp_seconds)
    angle = 2 * np.pi * motion.turn_frequency * t + motion.phase
    airborne = motion.hop_height * amplitude * np.maximum(0.0, np.sin(angle))
    crouch = stance * 0.02 + motion.knee_crouch * amplitude * np.maximum(0.0, -np.sin(angle))
    shin = body.offsets[body.joint("l_ankle"), 1]
    # a knee bend that drops the pelvis by `crouch` with the feet flat: hip -b, knee +2b, ankle -b
    bend = np.arccos(np.clip(1.0 - crouch / (2 * abs(shin)), -1.0, 1.0))
    root = np.zeros((len(t), 3))
    root[:, 1] = PELVIS_HEIGHT - crouch + airborne
    arm_down = np.deg2rad(78.0) * stance
    elbow = np.deg2rad(70.0) * stance + motion.elbow_swing * amplitude * np.cos(angle)
    swing = motion.shoulder_swing * amplitude * np.sin(angle)
    zeros = np.zeros_like(t)

    def rot(axis: str, values: np.ndarray) -> Rotation:
        return Rotation.from_euler(axis, np.asarray(values)[:, None])

    rotations = {
        "spine": rot("x", 0.06 * stance + 0.03 * amplitude * np.sin(2 * angle)),
        "head": rot("x", -0.05 * stance + zeros),
    }
    for side, sign in (("l", 1.0), ("r", -1.0)):
        # rotate the arm down first, then swing it forward (-x rotation takes -y to +z)
        rotations[f"{side}_shoulder"] = rot("x", -swing) * rot("z", -sign * arm_down)
        # flex the forearm forward about the upper arm's y axis (+x -> +z needs -y rotation on the left)
        rotations[f"{side}_elbow"] = rot("y", -sign * elbow)
        rotations[f"{side}_hip"] = rot("x", -bend)
        rotations[f"{side}_knee"] = rot("x", 2 * bend)
        rotations[f"{side}_ankle"] = rot("x", -bend)
    return root, rotations
