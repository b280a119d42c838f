"""Rope structure (3.4): traces assigned to ropes, ordered along each rope, with rest segment lengths."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nrusd.errors import ParameterError, require


@dataclass(frozen=True)
class RopeStructure:
    """Ropes as ordered lists of trace columns.

    Parameters
    ----------
    ropes : tuple of (K_r,) int64
        For rope ``r``, the trace columns (indices into ``LabeledTraces``'
        marker axis) in order along the rope, from its anchored or first end.
    rest_lengths : tuple of (K_r - 1,) float64
        Rest length in metres of each segment between consecutive markers
        (from the stationary prefix, 3.4.1, or given by the user); the
        stretch test of eq. 3.4 compares against these.
    """

    ropes: tuple[np.ndarray, ...]
    rest_lengths: tuple[np.ndarray, ...]

    def __post_init__(self) -> None:
        ropes = tuple(np.asarray(r, dtype=np.int64) for r in self.ropes)
        rest = tuple(np.asarray(l, dtype=np.float64) for l in self.rest_lengths)
        require(len(ropes) == len(rest), ParameterError, "need one rest-length array per rope")
        for index, (rope, lengths) in enumerate(zip(ropes, rest)):
            require(rope.ndim == 1 and len(rope) >= 1, ParameterError, f"rope {index} has no markers")
            require(lengths.shape == (len(rope) - 1,), ParameterError,
                    f"rope {index}: {len(rope)} markers need {len(rope) - 1} rest lengths, got {lengths.shape}")
            require(bool(np.all(np.isfinite(lengths) & (lengths > 0))), ParameterError,
                    f"rope {index}: rest lengths must be positive")
        columns = np.concatenate(ropes) if ropes else np.zeros(0, np.int64)
        require(len(np.unique(columns)) == len(columns), ParameterError, "a trace belongs to at most one rope")
        object.__setattr__(self, "ropes", ropes)
        object.__setattr__(self, "rest_lengths", rest)

    @property
    def n_ropes(self) -> int:
        return len(self.ropes)

    def rope_of_trace(self, n_markers: int) -> np.ndarray:
        """(M,) int64 rope index of every trace column, -1 for traces on no rope (actor, noise)."""
        rope_of = np.full(n_markers, -1, dtype=np.int64)
        for index, rope in enumerate(self.ropes):
            rope_of[rope] = index
        return rope_of

    def segments(self) -> tuple[np.ndarray, np.ndarray]:
        """((S, 2) int64 trace-column pairs of consecutive markers, (S,) float64 rest lengths)."""
        pairs = [np.stack([rope[:-1], rope[1:]], axis=1) for rope in self.ropes if len(rope) > 1]
        if not pairs:
            return np.zeros((0, 2), np.int64), np.zeros(0)
        return np.concatenate(pairs), np.concatenate([l for l in self.rest_lengths if len(l)])

    @classmethod
    def from_positions(cls, ropes: list[np.ndarray], rest_positions: np.ndarray) -> RopeStructure:
        """Rest lengths from ``rest_positions (M, 3)``, e.g. stationary-prefix means (3.4.2, m-bar)."""
        lengths = [np.linalg.norm(np.diff(rest_positions[np.asarray(r)], axis=0), axis=1) for r in ropes]
        return cls(ropes=tuple(ropes), rest_lengths=tuple(lengths))
