"""Crown similarity of a grown tree to its capture or to the true tree (issue 4, section 5).

* Convex-hull IoU by Monte Carlo: points uniform in the union of the two
  hulls' bounding box, inside tests against the facet planes of
  ``scipy.spatial.ConvexHull`` (exact for a convex hull and, at 10^5
  samples, far faster than a Delaunay point location).
* Chamfer distance between tip sets (mean nearest-neighbour distance, both ways).
* Branch statistics: tips, branch points (nodes with two or more children)
  and branching depth (most branch points on a root-to-tip path); the mean
  turning angle between consecutive segments.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from nrusd.errors import CaptureContentError, require
from nrusd.tree.model import TreeStructure


def _hull(points: np.ndarray, what: str) -> ConvexHull:
    points = np.asarray(points, dtype=np.float64)
    require(points.ndim == 2 and points.shape[1] == 3 and len(points) >= 4, CaptureContentError,
            f"{what}: a crown hull needs at least four (K, 3) points")
    try:
        return ConvexHull(points)
    except QhullError:
        raise CaptureContentError(f"{what}: the points are flat, they span no volume") from None


def _inside(hull: ConvexHull, samples: np.ndarray) -> np.ndarray:
    """(M,) bool: on the inner side of every facet plane (normal . x + offset <= 0)."""
    inside = np.ones(len(samples), dtype=bool)
    scale = float(np.ptp(hull.points, axis=0).max())
    for chunk in range(0, len(samples), 20_000):
        part = samples[chunk:chunk + 20_000]
        inside[chunk:chunk + 20_000] = np.all(part @ hull.equations[:, :3].T + hull.equations[:, 3] <= 1e-12 * scale,
                                              axis=1)
    return inside


def hull_iou(a: np.ndarray, b: np.ndarray, *, n_samples: int = 200_000, seed: int = 0) -> float:
    """Intersection over union of the convex hulls of point sets ``a`` (K, 3) and ``b`` (J, 3).

    Monte Carlo with ``n_samples`` uniform points in the union of their
    bounding boxes; the standard error is about ``sqrt(IoU (1 - IoU) / n_inside)``.
    """
    hull_a, hull_b = _hull(a, "first crown"), _hull(b, "second crown")
    low = np.minimum(hull_a.points.min(axis=0), hull_b.points.min(axis=0))
    high = np.maximum(hull_a.points.max(axis=0), hull_b.points.max(axis=0))
    samples = np.random.default_rng(seed).uniform(low, high, size=(n_samples, 3))
    in_a, in_b = _inside(hull_a, samples), _inside(hull_b, samples)
    union = np.count_nonzero(in_a | in_b)
    return float(np.count_nonzero(in_a & in_b) / union) if union else 0.0


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance in metres: the mean of both directions' mean nearest-neighbour distance."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    require(len(a) > 0 and len(b) > 0, CaptureContentError, "Chamfer distance needs two non-empty point sets")
    return float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2)


def tip_nodes(tree: TreeStructure) -> np.ndarray:
    """Indices of the nodes without children (the branch tips)."""
    return np.flatnonzero(tree.n_children() == 0)


@dataclass(frozen=True)
class BranchStatistics:
    """Counts of a tree's branching: ``n_tips``, ``n_branch_points``, ``max_branch_depth``, ``mean_branch_depth`` (over tips)."""

    n_tips: int
    n_branch_points: int
    max_branch_depth: int
    mean_branch_depth: float


def branch_statistics(tree: TreeStructure) -> BranchStatistics:
    """Tips, branch points and the branching depth (branch points passed from the root to each tip)."""
    n_children = tree.n_children()
    is_branch_point = n_children >= 2
    depth = tree.depth()
    order = np.argsort(depth, kind="stable")
    junctions = np.zeros(tree.n_nodes, dtype=np.int64)
    # a node passes on its own branch-point count plus one if it is a branch point itself
    for node in order[1:]:
        parent = tree.parent[node]
        junctions[node] = junctions[parent] + int(is_branch_point[parent])
    tips = tip_nodes(tree)
    return BranchStatistics(
        n_tips=len(tips),
        n_branch_points=int(is_branch_point.sum()),
        max_branch_depth=int(junctions[tips].max()) if len(tips) else 0,
        mean_branch_depth=float(junctions[tips].mean()) if len(tips) else 0.0,
    )


def mean_turning_angle(tree: TreeStructure) -> float:
    """Mean angle in degrees between each segment and its parent segment (how curved branches run, Fig. 5.12)."""
    child = np.flatnonzero(tree.parent > 0)
    parent = tree.parent[child]
    incoming = tree.nodes[parent] - tree.nodes[tree.parent[parent]]
    outgoing = tree.nodes[child] - tree.nodes[parent]
    norms = np.linalg.norm(incoming, axis=1) * np.linalg.norm(outgoing, axis=1)
    valid = norms > 0
    if not valid.any():
        return 0.0
    cosine = np.sum(incoming[valid] * outgoing[valid], axis=1) / norms[valid]
    return float(np.degrees(np.arccos(np.clip(cosine, -1, 1))).mean())


@dataclass(frozen=True)
class CrownSimilarity:
    """How a grown crown compares with a reference crown.

    ``hull_iou`` of the tip hulls; ``chamfer`` (m) between the tip sets;
    ``recorded_tip_error`` (m): mean distance of each reference tip to the
    grown tree's nearest node (0 when every recorded tip is a grown node).
    With a reference tree also ``node_hull_iou`` (hulls of all nodes, the
    envelope of the branches, not only of the tips) and ``node_chamfer`` (m)
    between all nodes (how close the branch skeletons run), else NaN; branch
    statistics of both trees (``reference`` None without a reference tree).
    """

    hull_iou: float
    chamfer: float
    recorded_tip_error: float
    node_hull_iou: float
    node_chamfer: float
    grown: BranchStatistics
    reference: BranchStatistics | None

    def as_dict(self) -> dict:
        return asdict(self)


def compare_crowns(grown: TreeStructure, reference_tips: np.ndarray, reference: TreeStructure | None = None,
                   *, n_samples: int = 200_000, seed: int = 0) -> CrownSimilarity:
    """Crown similarity of a ``grown`` tree to reference tips (a capture) or to a true tree.

    Parameters
    ----------
    grown : TreeStructure
    reference_tips : (K, 3) float
        Recorded tips, or the true tree's tips, in metres.
    reference : TreeStructure, optional
        The true tree, for the node metrics and its branch statistics.
    """
    reference_tips = np.asarray(reference_tips, dtype=np.float64)
    grown_tips = grown.nodes[tip_nodes(grown)]
    return CrownSimilarity(
        hull_iou=hull_iou(grown_tips, reference_tips, n_samples=n_samples, seed=seed),
        chamfer=chamfer_distance(grown_tips, reference_tips),
        recorded_tip_error=float(cKDTree(grown.nodes).query(reference_tips)[0].mean()),
        node_hull_iou=np.nan if reference is None else hull_iou(grown.nodes, reference.nodes, n_samples=n_samples,
                                                                seed=seed),
        node_chamfer=np.nan if reference is None else chamfer_distance(grown.nodes, reference.nodes),
        grown=branch_statistics(grown),
        reference=None if reference is None else branch_statistics(reference),
    )
