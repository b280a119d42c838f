"""Metrics against ground truth: trace labeling and repair (ch. 3), the Fig. 3.8 gap-filling protocol."""
from nrusd.eval.traces import evaluate_traces

__all__ = ["evaluate_traces"]
