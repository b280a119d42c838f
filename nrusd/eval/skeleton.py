"""Skeleton edge accuracy against the truth (dissertation 2.4.1: "66.26% of the resulting connections are correct").

A connection is correct when the estimated skeleton joins the same two
markers as the true tree, whichever end is the parent (undirected).
"""
from __future__ import annotations

import numpy as np

from nrusd.errors import ParameterError, require


def undirected_edges(parent: np.ndarray) -> set[tuple[int, int]]:
    """The (min, max) marker pairs of a parent array (-1 = no parent)."""
    parent = np.asarray(parent, dtype=np.int64)
    child = np.flatnonzero(parent >= 0)
    return {(int(min(a, b)), int(max(a, b))) for a, b in zip(parent[child], child)}


def _parent_pair(estimated_parent: np.ndarray, true_parent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both parent arrays as numpy, refused unless they share one (M,) shape."""
    estimated_parent = np.asarray(estimated_parent)
    true_parent = np.asarray(true_parent)
    require(estimated_parent.shape == true_parent.shape and estimated_parent.ndim == 1, ParameterError,
            f"parent arrays must have the same (M,) shape, got {estimated_parent.shape} and {true_parent.shape}")
    return estimated_parent, true_parent


def edge_accuracy(estimated_parent: np.ndarray, true_parent: np.ndarray) -> float:
    """Share of true parent-child edges that the estimated skeleton recovers (undirected).

    Parameters
    ----------
    estimated_parent, true_parent : (M,) int
        Parent marker of each marker, -1 for a root (the truth may have
        several roots, e.g. leaf markers hanging from nothing marked).

    Returns
    -------
    float in [0, 1]; NaN when the truth has no edges.
    """
    estimated_parent, true_parent = _parent_pair(estimated_parent, true_parent)
    truth = undirected_edges(true_parent)
    if not truth:
        return float("nan")
    return len(truth & undirected_edges(estimated_parent)) / len(truth)


def direction_accuracy(estimated_parent: np.ndarray, true_parent: np.ndarray) -> float:
    """Share of true edges recovered with the right parent (directed); NaN when the truth has no edges.

    Same (M,) int parent arrays as :func:`edge_accuracy`.
    """
    estimated_parent, true_parent = _parent_pair(estimated_parent, true_parent)
    has_parent = true_parent >= 0
    if not has_parent.any():
        return float("nan")
    return float(np.mean(estimated_parent[has_parent] == true_parent[has_parent]))
