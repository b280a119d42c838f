"""First round of clustering on the stationary prefix (dissertation 3.4.1).

During the prefix (the rope hangs still, the actor holds a T pose, for
about one second) each provisional marker location is appended to the
trace whose running mean position is nearest, provided it moved no more
than ``gamma`` along any axis; a location no trace takes starts a new
trace. Traces with fewer than ``minPoints`` locations are discarded and
their locations become unused data.

A marker reconstructed twice a few millimetres apart (a split duplicate,
2.4.1) starts a second trace beside the first. Two markers cannot lie
closer than a marker's diameter, so of two prefix traces whose means are
closer than ``duplicate_distance`` only the one with more locations is
kept; the other's locations become unused data too.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from nrusd.capture.model import UnlabeledFrames
from nrusd.errors import CaptureContentError, ParameterError, require
from nrusd.track.frame_loop import keep_closest


@dataclass(frozen=True)
class PrefixClusters:
    """Result of the first round of clustering.

    Parameters
    ----------
    source : (n_prefix, K) int64
        Index into ``frames.positions`` of trace ``k``'s location in prefix
        frame ``i``; -1 for a gap.
    means : (K, 3) float64
        Mean position of every kept trace over the prefix, metres (m-bar of 3.4.2).
    unused : (U,) int64
        Indices of prefix locations in no kept trace (noise, or traces below minPoints).
    """

    source: np.ndarray
    means: np.ndarray
    unused: np.ndarray

    @property
    def n_traces(self) -> int:
        return self.means.shape[0]


def _without_split_duplicates(kept: np.ndarray, means: np.ndarray, counts: np.ndarray, distance: float) -> np.ndarray:
    """``kept (K,)`` trace numbers without the smaller of any two whose ``means (K, 3)`` are within ``distance``."""
    pairs = cKDTree(means).query_pairs(distance, output_type="ndarray")
    if not len(pairs):
        return kept
    # the fuller trace of each close pair stays; look at the fullest first so a chain of duplicates keeps one
    drop = np.zeros(len(kept), dtype=bool)
    for a, b in sorted(pairs.tolist(), key=lambda pair: -max(counts[pair[0]], counts[pair[1]])):
        if not (drop[a] or drop[b]):
            drop[b if (counts[a], -a) >= (counts[b], -b) else a] = True
    return kept[~drop]


def cluster_stationary_prefix(
    frames: UnlabeledFrames, n_prefix: int, gamma: np.ndarray, min_points: int, duplicate_distance: float = 0.0
) -> PrefixClusters:
    """Group the prefix frames' locations into stationary traces (3.4.1, first round).

    Parameters
    ----------
    frames : UnlabeledFrames
        The capture; only frames ``0 .. n_prefix - 1`` are read.
    n_prefix : int
        Number of stationary prefix frames.
    gamma : (3,) float
        Maximum allowed movement along x, y and z from a trace's running mean, metres.
    min_points : int
        A trace needs at least this many locations to be kept (minPoints).
    duplicate_distance : float
        Of two traces whose means are closer than this (metres), only the
        one with more locations is kept (split duplicates, 2.4.1); 0 keeps both.

    Returns
    -------
    PrefixClusters
    """
    gamma = np.asarray(gamma, dtype=np.float64)
    require(gamma.shape == (3,) and bool(np.all(gamma > 0)), ParameterError, "gamma must be three positive lengths")
    require(1 <= n_prefix <= frames.n_frames, ParameterError,
            f"the stationary prefix must span 1..{frames.n_frames} frames, got {n_prefix}")
    require(min_points >= 1, ParameterError, f"min_points must be at least 1, got {min_points}")
    reach = float(np.linalg.norm(gamma))
    capacity = 64
    sums = np.zeros((capacity, 3))
    counts = np.zeros(capacity, dtype=np.int64)
    n_traces = 0
    rows, cols, points = [], [], []
    offsets = frames.frame_offsets
    for i in range(n_prefix):
        lo, hi = offsets[i], offsets[i + 1]
        locations = frames.positions[lo:hi]
        taken = np.zeros(hi - lo, dtype=bool)
        if n_traces and hi > lo:
            means = sums[:n_traces] / counts[:n_traces, None]
            distance, nearest = cKDTree(locations).query(means, distance_upper_bound=reach)
            trace_index = np.nonzero(nearest < hi - lo)[0]
            point_index = nearest[trace_index]
            within = np.all(np.abs(locations[point_index] - means[trace_index]) <= gamma, axis=1)
            trace_index, point_index = trace_index[within], point_index[within]
            keep = keep_closest(point_index, distance[trace_index])
            trace_index, point_index = trace_index[keep], point_index[keep]
            sums[trace_index] += locations[point_index]
            counts[trace_index] += 1
            taken[point_index] = True
            rows.append(np.full(len(trace_index), i))
            cols.append(trace_index)
            points.append(lo + point_index)
        fresh = np.nonzero(~taken)[0]
        if len(fresh):
            while n_traces + len(fresh) > capacity:
                capacity *= 2
                sums = np.concatenate([sums, np.zeros_like(sums)])
                counts = np.concatenate([counts, np.zeros_like(counts)])
            new = np.arange(n_traces, n_traces + len(fresh))
            sums[new] = locations[fresh]
            counts[new] = 1
            rows.append(np.full(len(fresh), i))
            cols.append(new)
            points.append(lo + fresh)
            n_traces += len(fresh)
    require(n_traces > 0, CaptureContentError, f"the stationary prefix ({n_prefix} frames) holds no marker locations")
    rows, cols, points = (np.concatenate(a).astype(np.int64) for a in (rows, cols, points))
    kept = np.nonzero(counts[:n_traces] >= min_points)[0]
    require(len(kept) > 0, CaptureContentError,
            f"no trace in the stationary prefix has min_points={min_points} locations; "
            "is the prefix really stationary (gamma) and long enough?")
    if duplicate_distance > 0:
        kept = _without_split_duplicates(kept, sums[kept] / counts[kept, None], counts[kept], duplicate_distance)
    column_of = np.full(n_traces, -1, dtype=np.int64)
    column_of[kept] = np.arange(len(kept))
    source = np.full((n_prefix, len(kept)), -1, dtype=np.int64)
    in_kept = column_of[cols] >= 0
    source[rows[in_kept], column_of[cols[in_kept]]] = points[in_kept]
    means = sums[kept] / counts[kept, None]
    return PrefixClusters(source=source, means=means, unused=np.sort(points[~in_kept]))
