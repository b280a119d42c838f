"""Labeling unlabeled marker clouds into traces (dissertation 3.4.1, 3.4.5) and rope structure (3.4).

>>> from nrusd.track import TrackParams, track_markers, infer_rope_structure
>>> result = track_markers(frames, TrackParams(order=2))          # doctest: +SKIP
>>> structure = infer_rope_structure(result.traces, result.stationary_frames, TrackParams())  # doctest: +SKIP

The whole rope chain (track, swaps, gaps, unused data, iterate) is
:func:`nrusd.track.pipeline.reconstruct_ropes`.
"""
from nrusd.track.actor import RopeSelection, SeparatedTracks, track_rope_and_actor
from nrusd.track.clustering import PrefixClusters, cluster_stationary_prefix
from nrusd.track.forward_difference import forward_difference_weights, predict_positions
from nrusd.track.structure import (
    infer_rope_structure,
    rest_positions,
    structure_from_ids,
)
from nrusd.track.tracker import (
    LabelingScores,
    TrackParams,
    TrackResult,
    match_source,
    score_labeling,
    track_markers,
)

__all__ = [
    "LabelingScores",
    "PrefixClusters",
    "RopeSelection",
    "SeparatedTracks",
    "TrackParams",
    "TrackResult",
    "cluster_stationary_prefix",
    "forward_difference_weights",
    "infer_rope_structure",
    "match_source",
    "predict_positions",
    "rest_positions",
    "score_labeling",
    "structure_from_ids",
    "track_markers",
    "track_rope_and_actor",
]
