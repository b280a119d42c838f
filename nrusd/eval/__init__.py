"""Metrics against ground truth: trace labeling and repair (ch. 3), the Fig. 3.8 gap-filling protocol.

``nrusd.eval.track_scenes`` holds the synthetic rope captures with known truth that the tracking tests
and ``tools/bench_track.py`` score against.
"""
from nrusd.eval.traces import evaluate_traces

__all__ = ["evaluate_traces"]
