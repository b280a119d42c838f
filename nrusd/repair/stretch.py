"""The stretch test of eq. 3.4: a rope segment longer than (1 + alpha) times its rest length.

The printed eq. 3.4 reads ``||m_x - m_y|| > alpha ||m̄_x - m̄_y||`` with alpha in
[0.1, 0.15], which would call almost every segment stretched; the intent
(DESIGN.md) is a length error tolerance, so a segment is stretched when it is
longer than ``(1 + alpha)`` times its rest length.
"""
from __future__ import annotations

import numpy as np

from nrusd.errors import ParameterError, require
from nrusd.rope.structure import RopeStructure


def check_alpha(alpha: float, name: str = "alpha") -> None:
    """Raise ParameterError unless ``alpha`` is a usable stretch tolerance (eq. 3.4, [0.1, 0.15] typical)."""
    require(np.isfinite(alpha) and 0 < alpha < 1, ParameterError,
            f"{name} must be a stretch tolerance in (0, 1) (eq. 3.4 uses 0.1-0.15), got {alpha!r}")


def segment_lengths(positions: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Lengths of rope segments.

    Parameters
    ----------
    positions : (..., M, 3) float
        Marker positions in metres; NaN for a gap.
    pairs : (S, 2) int
        Trace columns of the two markers of each segment (``RopeStructure.segments``).

    Returns
    -------
    (..., S) float
        Segment lengths in metres; NaN where either marker is missing.
    """
    return np.linalg.norm(positions[..., pairs[:, 0], :] - positions[..., pairs[:, 1], :], axis=-1)


def stretch_ratios(positions: np.ndarray, structure: RopeStructure) -> np.ndarray:
    """(..., S) float: segment length over rest length (NaN where a marker is missing)."""
    pairs, rest = structure.segments()
    return segment_lengths(positions, pairs) / rest


def is_stretched(positions: np.ndarray, structure: RopeStructure, alpha: float) -> np.ndarray:
    """(..., S) bool: eq. 3.4 (corrected): segment longer than (1 + alpha) x rest length.

    A segment with a missing marker is not stretched.
    """
    return are_segments_stretched(positions, *structure.segments(), alpha)


def are_segments_stretched(positions: np.ndarray, pairs: np.ndarray, rest: np.ndarray, alpha: float) -> np.ndarray:
    """:func:`is_stretched` for segments already listed by ``RopeStructure.segments``.

    Parameters
    ----------
    positions : (..., M, 3) float
        Marker positions in metres; NaN for a gap.
    pairs : (S, 2) int
        Trace columns of each segment's two markers.
    rest : (S,) float
        Rest lengths in metres.
    alpha : float
        Stretch tolerance of eq. 3.4.

    Returns
    -------
    (..., S) bool
        Longer than ``(1 + alpha)`` x rest length; False where a marker is missing
        (a NaN ratio compares False).
    """
    return segment_lengths(positions, pairs) / rest > 1.0 + alpha


def segments_of_traces(structure: RopeStructure, n_markers: int) -> list[np.ndarray]:
    """For each trace column, the (k,) int64 indices of the segments it belongs to (0, 1 or 2)."""
    pairs, _ = structure.segments()
    incident: list[list[int]] = [[] for _ in range(n_markers)]
    for index, (a, b) in enumerate(pairs):
        incident[a].append(index)
        incident[b].append(index)
    return [np.asarray(s, dtype=np.int64) for s in incident]
