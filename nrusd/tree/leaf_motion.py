"""Leaf motion from a few captured leaves (dissertation 2.5.4).

Leaves are captured separately with three markers each -- near the stem, at
the middle and at the end (2.3). Each captured leaf gives a rigid frame per
frame; its motion relative to the rest pose (a rotation and a stem offset) is
the library. Every leaf of a tree model replays one library leaf, scaled and
offset in time "to simulate a greater variety and randomness of leaf motion",
and scaled with the motion of the branch it hangs on so leaves and branches
look driven by the same wind (a coupling of 0 decouples them, as 2.5.4 lets an
artist do).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from nrusd.errors import CaptureContentError, ParameterError, require


@dataclass(frozen=True)
class LeafMotionParams:
    """How synthesized leaves vary the captured ones (2.5.4)."""

    amplitude_range: tuple[float, float] = field(default=(0.6, 1.4), metadata={"help": "random amplitude scale per leaf"})  # 2.5.4 "scaled"
    max_time_offset: float = field(default=2.0, metadata={"help": "largest random time offset per leaf, seconds"})  # 2.5.4 "offset"
    branch_coupling: float = field(default=1.0, metadata={"help": "0: ignore branch motion; 1: scale leaves with it"})  # 2.5.4

    def __post_init__(self) -> None:
        lo, hi = self.amplitude_range
        require(0 <= lo <= hi, ParameterError, f"amplitude_range must be 0 <= low <= high, got {self.amplitude_range}")
        require(self.max_time_offset >= 0, ParameterError, f"max_time_offset must be >= 0, got {self.max_time_offset}")
        require(0 <= self.branch_coupling <= 1, ParameterError,
                f"branch_coupling must be in [0, 1], got {self.branch_coupling}")


@dataclass(frozen=True)
class LeafMotion:
    """Rigid leaf motion relative to each leaf's rest pose.

    Parameters
    ----------
    rotations : (F, L, 3) float64
        Rotation vectors (axis x angle, radians) of each leaf's frame relative
        to its rest frame, in world axes.
    offsets : (F, L, 3) float64
        Stem displacement from its rest position, metres.
    """

    rotations: np.ndarray
    offsets: np.ndarray

    @property
    def n_frames(self) -> int:
        return self.rotations.shape[0]

    @property
    def n_leaves(self) -> int:
        return self.rotations.shape[1]

    def quaternions(self) -> np.ndarray:
        """(F, L, 4) unit quaternions (x, y, z, w) of :attr:`rotations`."""
        flat = Rotation.from_rotvec(self.rotations.reshape(-1, 3)).as_quat()
        return flat.reshape(self.n_frames, self.n_leaves, 4)


def leaf_frames(leaf_markers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid frames of three-marker leaves.

    Parameters
    ----------
    leaf_markers : (..., 3, 3) float
        Stem, middle and end marker positions of each leaf.

    Returns
    -------
    rotations : (..., 3, 3) float64
        Columns: x from stem to end, z normal to the leaf plane, y = z x x.
    origins : (..., 3) float64
        The stem markers.
    """
    stem, middle, end = leaf_markers[..., 0, :], leaf_markers[..., 1, :], leaf_markers[..., 2, :]
    x = end - stem
    z = np.cross(x, middle - stem)
    x_norm, z_norm = np.linalg.norm(x, axis=-1, keepdims=True), np.linalg.norm(z, axis=-1, keepdims=True)
    require(bool(np.all(x_norm > 1e-6) and np.all(z_norm > 1e-9)), CaptureContentError,
            "a leaf's three markers are coincident or collinear; its frame is undefined")
    x, z = x / x_norm, z / z_norm
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1), stem


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-12)


def _shortest_arc(rest: np.ndarray, moved: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of the smallest rotations taking unit ``rest`` onto unit ``moved``."""
    axis = np.cross(rest, moved)
    angle = np.arctan2(np.linalg.norm(axis, axis=-1), np.sum(rest * moved, axis=-1))
    return _unit(axis) * angle[..., None]


PLANAR_SHARE = 0.05  # the middle marker must be this share of the leaf length off the stem-end axis to fix a twist


def captured_leaf_motion(leaf_markers: np.ndarray, rest_frames: slice | np.ndarray = slice(0, 1)) -> LeafMotion:
    """The library: motion of captured leaves relative to their rest pose.

    Parameters
    ----------
    leaf_markers : (F, L, 3, 3) float
        Stem, middle, end markers of L captured leaves, complete (fill gaps first).
    rest_frames : slice or (F,) bool
        Frames averaged into the rest pose (the stationary prefix).

    The three markers of 2.3 run along the leaf. Where the middle marker sits
    off the stem-end axis at rest (a curved or tilted leaf), the full rigid
    rotation is recovered; where they are (nearly) collinear the twist about
    the axis cannot be seen, and the rotation is the swing of the axis alone.
    """
    leaf_markers = np.asarray(leaf_markers, dtype=np.float64)
    require(leaf_markers.ndim == 4 and leaf_markers.shape[2:] == (3, 3), CaptureContentError,
            f"leaf markers must have shape (F, L, 3, 3), got {leaf_markers.shape}")
    require(bool(np.isfinite(leaf_markers).all()), CaptureContentError, "leaf markers contain gaps; fill them first")
    rest = leaf_markers[rest_frames].mean(axis=0)  # (L, 3, 3)
    axis_rest = rest[:, 2] - rest[:, 0]
    length = np.linalg.norm(axis_rest, axis=-1)
    require(bool(np.all(length > 1e-6)), CaptureContentError, "a leaf's stem and end markers coincide")
    off_axis = np.linalg.norm(np.cross(_unit(axis_rest), rest[:, 1] - rest[:, 0]), axis=-1)
    planar = off_axis > PLANAR_SHARE * length
    rotvec = _shortest_arc(_unit(axis_rest)[None], _unit(leaf_markers[:, :, 2] - leaf_markers[:, :, 0]))
    if planar.any():
        rotations, _ = leaf_frames(leaf_markers[:, planar])
        rest_rotation, _ = leaf_frames(rest[planar])
        relative = rotations @ np.swapaxes(rest_rotation, -1, -2)[None]  # R_t R_rest^T, world axes
        rotvec[:, planar] = Rotation.from_matrix(relative.reshape(-1, 3, 3)).as_rotvec().reshape(-1, int(planar.sum()), 3)
    return LeafMotion(rotations=rotvec, offsets=leaf_markers[:, :, 0] - rest[None, :, 0])


def synthesize_leaf_motion(
    library: LeafMotion,
    n_leaves: int,
    rate: float,
    *,
    branch_scale: np.ndarray | None = None,
    params: LeafMotionParams = LeafMotionParams(),
    seed: int = 0,
) -> tuple[LeafMotion, np.ndarray]:
    """Motion for ``n_leaves`` model leaves, each a scaled, time-offset library leaf (2.5.4).

    Parameters
    ----------
    library : LeafMotion
        From :func:`captured_leaf_motion`.
    rate : float
        Frames per second, to turn ``max_time_offset`` into frames.
    branch_scale : (n_leaves,) float, optional
        Motion of each leaf's branch relative to the branches the library
        leaves hung on (1 = the same); blended in by ``branch_coupling``.

    Returns
    -------
    motion : LeafMotion with L = n_leaves
    source : (n_leaves,) int64 library leaf each model leaf replays
    """
    require(n_leaves >= 0, ParameterError, f"n_leaves must be >= 0, got {n_leaves}")
    require(library.n_leaves >= 1, ParameterError, "the leaf motion library holds no leaf")
    branch_scale = np.ones(n_leaves) if branch_scale is None else np.asarray(branch_scale, dtype=np.float64)
    require(branch_scale.shape == (n_leaves,), ParameterError, f"branch_scale must have shape ({n_leaves},)")
    rng = np.random.default_rng(seed)
    source = rng.integers(0, library.n_leaves, n_leaves)
    shift = rng.integers(0, int(round(params.max_time_offset * rate)) + 1, n_leaves)
    amplitude = rng.uniform(*params.amplitude_range, n_leaves)
    amplitude *= (1 - params.branch_coupling) + params.branch_coupling * branch_scale
    frames = (np.arange(library.n_frames)[:, None] + shift[None]) % library.n_frames  # loop the capture
    rotations = library.rotations[frames, source[None]] * amplitude[None, :, None]
    offsets = library.offsets[frames, source[None]] * amplitude[None, :, None]
    return LeafMotion(rotations=rotations, offsets=offsets), source
