"""Tree skeleton from dense branch markers: duplicates, representatives, cost, MST (dissertation 2.4.1).

Three steps, as in Fig. 2.2:

1. Split duplicates -- "replicated recorded markers in each frame" -- are
   merged by single-linkage clustering with Euclidean distance
   (``scipy.cluster.hierarchy``): :func:`merge_split_duplicates` for a raw
   cloud, :func:`merge_duplicate_traces` for traces a tracker split in two.
2. Every marker gets a representative position (its rest pose or its time
   average) and a connection cost to every other marker.
3. A minimum spanning tree over the costs, started at the trunk base.

The paper's cost (2.4.1, the unnumbered equation after sigma^2):

``w = alpha |p_a - p_b| + beta |mean_a - mean_b| + gamma |sigma_a - sigma_b|``

with ``p`` the rest position, ``mean`` the average position and ``sigma`` the
per-axis standard deviation of position over time. For symmetric costs
Prim's tree from the trunk base *is* the minimum spanning tree (unique for
distinct costs), so :func:`minimum_spanning_skeleton` uses
``scipy.sparse.csgraph.minimum_spanning_tree`` and orients it from the root.

The improved cost adds what the paper's three terms miss:

* rigidity: neighbours on a branch keep their distance (2.3 places markers
  so that "a flexible branch [is] a series of rigid linkages"), so the
  standard deviation over time of ``|p_a(t) - p_b(t)|`` is small for a true
  edge and large across branches that sway apart;
* motion correlation: neighbours move together, so one minus the
  correlation of their displacement series is small;
* inward: a parent is nearer the trunk base than its child;
* forward growth (``turn``): a branch leaves its parent forwards, so an edge
  that turns back from its parent's own edge is expensive. This fixes the
  paper's main error, "connecting markers in the correct branch segments but
  at the wrong junction points": a child branch hooked onto the marker above
  its junction instead of the one below.

These terms depend on which end is the parent (the turn term even on the
parent's own parent), so the improved skeleton is grown by Prim's algorithm
from the root with directed costs (:func:`prim_skeleton`); scipy's MST has no
notion of a root. On the tree-branches rigs the forward-growth term carries
most of the gain; on branched wires, which have no growth direction, it hurts
and ``turn = 0`` is the right setting (tools/eval_skeleton.py).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.cluster.hierarchy
import scipy.sparse
import scipy.sparse.csgraph

from nrusd.capture.model import LabeledTraces, Provenance, UnlabeledFrames
from nrusd.errors import CaptureContentError, LayerContentError, ParameterError, require
from nrusd.tree.model import TreeStructure

COSTS = ("paper", "improved")
REPRESENTATIVES = ("rest", "mean")


@dataclass(frozen=True)
class SkeletonParams:
    """Parameters of the skeleton estimation (2.4.1)."""

    cost: str = field(default="paper", metadata={"help": "connection cost: paper (2.4.1) or improved"})
    alpha: float = field(default=1.0, metadata={"help": "weight of the rest-position distance"})  # 2.4.1 alpha (not printed)
    beta: float = field(default=1.0, metadata={"help": "weight of the mean-position distance"})  # 2.4.1 beta (not printed)
    gamma: float = field(default=1.0, metadata={"help": "weight of the standard-deviation difference"})  # 2.4.1 gamma
    # the improved cost's weights are not in the dissertation: chosen on tree-branches rigs (tools/eval_skeleton.py)
    rigidity: float = field(default=100.0, metadata={"help": "improved: weight of the std of the pair distance"})
    correlation: float = field(default=0.05, metadata={"help": "improved: weight (m) of 1 - motion correlation"})
    inward: float = field(default=1.0, metadata={"help": "improved: weight of a child nearer the root than its parent"})
    turn: float = field(default=0.7, metadata={"help": "improved: weight (m) of 1 - cos of an edge's turn from its parent's; 0 for wires"})
    representative: str = field(default="rest", metadata={"help": "representative position: rest or mean (2.4.1)"})
    rest_frames: int = field(default=0, metadata={"help": "frames of the still rest pose; 0 = detect"})
    still_tolerance: float = field(default=0.002, metadata={"help": "m a marker may move and still be at rest"})
    duplicate_distance: float = field(default=0.01, metadata={"help": "m below which two points are one marker"})
    # split duplicates lie "slightly" apart (2.4.1): a few mm, while markers are >= 8 cm apart (2.3)

    def __post_init__(self) -> None:
        require(self.cost in COSTS, ParameterError, f"cost must be one of {', '.join(COSTS)}, got {self.cost!r}")
        require(self.representative in REPRESENTATIVES, ParameterError,
                f"representative must be one of {', '.join(REPRESENTATIVES)}, got {self.representative!r}")
        for name in ("alpha", "beta", "gamma", "rigidity", "correlation", "inward", "turn"):
            value = getattr(self, name)
            require(np.isfinite(value) and value >= 0, ParameterError, f"{name} must be >= 0, got {value!r}")
        require(self.alpha + self.beta + self.gamma > 0, ParameterError, "alpha, beta and gamma cannot all be 0")
        require(self.rest_frames >= 0, ParameterError, f"rest_frames must be >= 0, got {self.rest_frames}")
        for name in ("still_tolerance", "duplicate_distance"):
            value = getattr(self, name)
            require(np.isfinite(value) and value > 0, ParameterError, f"{name} must be > 0, got {value!r}")


@dataclass(frozen=True)
class Skeleton:
    """A marker skeleton: a rooted tree over trace columns.

    Parameters
    ----------
    parent : (M,) int64
        Parent marker column of each marker, -1 for the root only.
    root : int
        Column of the trunk-base marker.
    rest : (M, 3) float64
        Representative position of each marker, metres (the bind pose).
    cost : (M, M) float64
        Connection cost used; ``cost[a, b]`` is the cost of ``a`` as the parent of
        ``b`` (without the turn term, which depends on the grown tree).
    """

    parent: np.ndarray
    root: int
    rest: np.ndarray
    cost: np.ndarray

    def edges(self) -> np.ndarray:
        """(M - 1, 2) int64 (parent, child) pairs."""
        child = np.flatnonzero(self.parent >= 0)
        return np.stack([self.parent[child], child], axis=1)

    def joint_tree(self) -> TreeStructure:
        """The skeleton re-indexed in joint order (:func:`joint_order`), for sweeping skinned tubes.

        Node ``j`` of the result is joint ``j`` at its rest position (metres), so
        the joint indices of tubes swept along it are the UsdSkel joint indices
        :func:`nrusd.usd.skel.define_skeleton` expects.
        """
        order = joint_order(self.parent, self.root)
        joint_of = np.empty_like(order)
        joint_of[order] = np.arange(len(order))
        parent = self.parent[order]
        parent_joint = np.where(parent >= 0, joint_of[np.maximum(parent, 0)], -1)
        return TreeStructure(nodes=self.rest[order], parent=parent_joint)


def joint_order(parent: np.ndarray, root: int) -> np.ndarray:
    """(M,) marker columns in breadth-first order from ``root``: every parent before its children."""
    children: list[list[int]] = [[] for _ in range(len(parent))]
    for child, par in enumerate(parent):
        if par >= 0:
            children[par].append(child)
    order = [root]
    for node in order:
        order.extend(children[node])
    if len(order) != len(parent):
        raise LayerContentError(f"skeleton parents do not form one tree from marker {root}")
    return np.array(order, dtype=np.int64)


def merge_split_duplicates(points: np.ndarray, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge the points of one frame that lie within ``distance`` of each other (single linkage).

    Parameters
    ----------
    points : (n, 3) float
        One frame's marker locations, metres.
    distance : float
        Single-linkage cut in metres.

    Returns
    -------
    representatives : (k, 3) float64
        Mean of each cluster.
    cluster : (n,) int64
        Cluster index (0..k-1) of every input point.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) < 2:
        return points.copy(), np.zeros(len(points), np.int64)
    links = scipy.cluster.hierarchy.linkage(points, method="single", metric="euclidean")
    cluster = scipy.cluster.hierarchy.fcluster(links, t=distance, criterion="distance").astype(np.int64) - 1
    counts = np.bincount(cluster)
    sums = np.stack([np.bincount(cluster, weights=points[:, k]) for k in range(3)], axis=1)
    return sums / counts[:, None], cluster


def deduplicate_frames(frames: UnlabeledFrames, distance: float) -> UnlabeledFrames:
    """Every frame with its split duplicates merged (2.4.1, step 1).

    A merged point keeps the label of the cluster's first point (the truth
    a rig carries), so labels stay meaningful.
    """
    chunks, labels, counts = [], [], []
    for index in range(frames.n_frames):
        start, stop = frames.frame_offsets[index], frames.frame_offsets[index + 1]
        representatives, cluster = merge_split_duplicates(frames.positions[start:stop], distance)
        chunks.append(representatives)
        counts.append(len(representatives))
        if frames.labels is not None:
            first = np.full(len(representatives), -1, np.int64)
            first[cluster[::-1]] = frames.labels[start:stop][::-1]  # reversed: the first point wins
            labels.append(first)
    return UnlabeledFrames(
        positions=np.concatenate(chunks) if chunks else np.zeros((0, 3)),
        frame_offsets=np.concatenate([[0], np.cumsum(counts)]),
        meta=frames.meta,
        labels=np.concatenate(labels) if frames.labels is not None and labels else None,
    )


def merge_duplicate_traces(traces: LabeledTraces, distance: float) -> tuple[LabeledTraces, np.ndarray]:
    """Merge traces that are one physical marker split in two (2.4.1, step 1 on traces).

    Two traces are linked when, over the frames where both are present,
    their median distance is under ``distance``; single-linkage clusters
    of linked traces become one trace, the mean of its members per frame.

    Returns
    -------
    merged : LabeledTraces
        One trace per cluster, named after its longest-lived member.
    cluster : (M,) int64
        Merged column of every input trace.
    """
    positions = traces.positions
    n_markers = traces.n_markers
    if n_markers < 2:
        return traces, np.zeros(n_markers, np.int64)
    present = ~np.isnan(positions[..., 0])
    median_gap = np.full(n_markers * (n_markers - 1) // 2, np.inf)
    pair = 0
    for a in range(n_markers - 1):
        both = present[:, a, None] & present[:, a + 1 :]
        gaps = np.linalg.norm(positions[:, a, None] - positions[:, a + 1 :], axis=-1)
        seen = both.any(axis=0)
        median = np.full(n_markers - a - 1, np.inf)
        median[seen] = np.nanmedian(np.where(both, gaps, np.nan)[:, seen], axis=0)
        median_gap[pair : pair + len(median)] = median
        pair += len(median)
    # linkage needs finite distances; a pair never seen together is simply far
    links = scipy.cluster.hierarchy.linkage(np.minimum(median_gap, 1e6), method="single")
    cluster = scipy.cluster.hierarchy.fcluster(links, t=distance, criterion="distance").astype(np.int64) - 1
    if cluster.max() + 1 == n_markers:
        return traces, np.arange(n_markers, dtype=np.int64)
    n_clusters = int(cluster.max()) + 1
    merged = np.full((traces.n_frames, n_clusters, 3), np.nan)
    codes = np.zeros((traces.n_frames, n_clusters), np.uint8)
    keep = []
    for index in range(n_clusters):
        members = np.flatnonzero(cluster == index)
        with np.errstate(all="ignore"):
            merged[:, index] = np.nanmean(positions[:, members], axis=1) if len(members) > 1 else positions[:, members[0]]
        longest = members[np.argmax(present[:, members].sum(axis=0))]
        keep.append(longest)
        # a mean with a synthesized member is synthesized: nothing synthesized may pass for measured
        member_codes = traces.provenance[:, members]
        is_synthesized = np.isin(member_codes, [int(code) for code in Provenance.synthesized()])
        codes[:, index] = np.where(is_synthesized.any(axis=1), np.max(np.where(is_synthesized, member_codes, 0), axis=1),
                                   np.max(member_codes, axis=1))
    keep = np.array(keep)
    result = LabeledTraces(positions=merged, provenance=codes, meta=traces.meta, ids=traces.ids[keep],
                           names=tuple(traces.names[k] for k in keep))
    return result, cluster


def detect_rest_frames(positions: np.ndarray, tolerance: float) -> int:
    """Length of the leading still stretch: frames where every present marker is within ``tolerance`` of frame 0.

    Parameters
    ----------
    positions : (F, M, 3) float, NaN gaps
    tolerance : float
        Metres.

    Returns
    -------
    int >= 1.
    """
    moved = np.linalg.norm(positions - positions[:1], axis=-1)
    is_still = np.all(np.isnan(moved) | (moved <= tolerance), axis=1)
    moving = np.flatnonzero(~is_still)
    return int(moving[0]) if len(moving) and moving[0] > 0 else (len(positions) if not len(moving) else 1)


def marker_features(traces: LabeledTraces, params: SkeletonParams) -> dict[str, np.ndarray]:
    """Per-marker statistics of 2.4.1: rest position, mean position, standard deviation.

    Returns
    -------
    dict with ``rest`` (M, 3), ``mean`` (M, 3), ``sigma`` (M, 3) in metres and
    ``rest_frames`` (int). A marker never seen in the rest frames takes its
    first seen position as its rest position.
    """
    positions = traces.positions
    present = ~np.isnan(positions[..., 0])
    require(bool(present.any(axis=0).all()), CaptureContentError,
            f"traces {', '.join(np.asarray(traces.names)[~present.any(axis=0)][:3])} have no samples")
    n_rest = params.rest_frames or detect_rest_frames(positions, params.still_tolerance)
    n_rest = min(n_rest, traces.n_frames)
    with np.errstate(all="ignore"):
        rest = np.nanmean(positions[:n_rest], axis=0)
        mean = np.nanmean(positions, axis=0)
        sigma = np.sqrt(np.nanmean((positions - mean) ** 2, axis=0))  # per axis, 1/m sum (p_i - mean)^2 (2.4.1)
    first_seen = positions[np.argmax(present, axis=0), np.arange(traces.n_markers)]
    rest = np.where(np.isnan(rest), first_seen, rest)
    return {"rest": rest, "mean": mean, "sigma": sigma, "rest_frames": n_rest}


def paper_cost(features: dict[str, np.ndarray], alpha: float, beta: float, gamma: float) -> np.ndarray:
    """(M, M) cost ``alpha |p_a - p_b| + beta |mean_a - mean_b| + gamma |sigma_a - sigma_b|`` (2.4.1)."""
    def distance(values):
        return np.linalg.norm(values[:, None] - values[None, :], axis=-1)

    return alpha * distance(features["rest"]) + beta * distance(features["mean"]) + gamma * distance(features["sigma"])


def pair_motion_terms(traces: LabeledTraces, rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigidity and motion similarity of every marker pair.

    Parameters
    ----------
    traces : LabeledTraces
    rest : (M, 3) float
        Rest positions, metres.

    Returns
    -------
    chord_std : (M, M) float64
        Standard deviation over time of the distance between the two markers,
        metres, over frames where both are present (a pair never seen
        together gets the largest value).
    decorrelation : (M, M) float64
        One minus the correlation of the two displacement-from-rest series
        (summed over x, y, z), in [0, 2].
    """
    positions = traces.positions
    present = ~np.isnan(positions[..., 0])
    n_markers = traces.n_markers
    chord_std = np.empty((n_markers, n_markers))
    filled = np.nan_to_num(positions)
    weight = present.astype(np.float64)
    block = max(1, 2_000_000 // max(1, traces.n_frames * n_markers))  # rows per block: ~16 MB of chords
    for first in range(0, n_markers, block):
        rows = slice(first, min(first + block, n_markers))
        chord = np.linalg.norm(filled[:, rows, None] - filled[:, None], axis=-1)  # (F, rows, M)
        both = weight[:, rows, None] * weight[:, None]
        count = np.maximum(both.sum(axis=0), 1)
        mean = (both * chord).sum(axis=0) / count
        chord_std[rows] = np.sqrt(np.maximum((both * chord**2).sum(axis=0) / count - mean**2, 0))
        chord_std[rows][both.sum(axis=0) == 0] = np.nan
    never = np.isnan(chord_std)
    chord_std[never] = np.nanmax(chord_std) if (~never).any() else 0.0
    displacement = positions - rest
    with np.errstate(all="ignore"):
        centred = np.where(present[..., None], displacement - np.nanmean(displacement, axis=0), 0.0)
    covariance = np.einsum("fak,fbk->ab", centred, centred)
    norms = np.sqrt(np.maximum(np.diag(covariance), 1e-18))
    return chord_std, 1.0 - covariance / np.outer(norms, norms)


def improved_cost(traces: LabeledTraces, features: dict[str, np.ndarray], params: SkeletonParams, root: int) -> np.ndarray:
    """(M, M) directed cost: ``cost[a, b]`` = paper cost + rigidity + correlation + inward penalty of parent a, child b."""
    cost = paper_cost(features, params.alpha, params.beta, params.gamma)
    gaps, decorrelation = pair_motion_terms(traces, features["rest"])
    cost = cost + params.rigidity * gaps + params.correlation * decorrelation
    from_root = np.linalg.norm(features["rest"] - features["rest"][root], axis=1)
    # a child nearer the trunk base than its parent points back towards the root: a wrong way round edge
    inward = np.maximum(from_root[:, None] - from_root[None, :], 0.0)
    return cost + params.inward * inward


def minimum_spanning_skeleton(cost: np.ndarray, root: int) -> np.ndarray:
    """(M,) parent array of the MST of a symmetric ``cost``, oriented away from ``root``.

    Equals Prim's tree started at ``root`` (2.4.1) whenever the costs are distinct.
    """
    n = len(cost)
    # zero costs would read as missing edges in a sparse graph
    graph = scipy.sparse.csr_matrix(np.triu(np.maximum(cost, 1e-12), k=1))
    tree = scipy.sparse.csgraph.minimum_spanning_tree(graph)
    _, predecessors = scipy.sparse.csgraph.breadth_first_order(tree, root, directed=False, return_predecessors=True)
    parent = np.where(predecessors < 0, -1, predecessors).astype(np.int64)
    parent[root] = -1
    require(int(np.sum(parent < 0)) == 1 or n == 1, CaptureContentError, "the marker graph is not connected")
    return parent


def prim_skeleton(cost: np.ndarray, root: int, rest: np.ndarray | None = None, turn: float = 0.0) -> np.ndarray:
    """(M,) parent array grown by Prim's algorithm from ``root`` with directed ``cost[parent, child]``.

    With ``turn > 0`` an edge ``a -> b`` also costs ``turn (1 - cos theta)``,
    theta the angle between ``a``'s own incoming edge and ``b - a`` at the
    ``rest`` positions (the root has no incoming edge, so no turn cost): branches leave their parent
    forwards, at less than 90 degrees, so an edge that turns back towards the
    root -- a child branch hooked onto the parent marker above its junction
    instead of the one below -- is expensive. The cost of the edges leaving
    ``a`` is fixed once ``a`` joins the tree, so the greedy growth stays Prim's.
    """
    n = len(cost)
    require(0 <= root < n, ParameterError, f"root must be a marker column in [0, {n})")
    parent = np.full(n, -1, np.int64)
    in_tree = np.zeros(n, bool)
    best = np.full(n, np.inf)
    best_parent = np.full(n, root, np.int64)

    def edge_costs(node: int, incoming: np.ndarray | None) -> np.ndarray:
        costs = cost[node].astype(np.float64)
        if turn > 0 and rest is not None and incoming is not None:
            heading = rest - rest[node]
            length = np.linalg.norm(heading, axis=1)
            cos = heading @ incoming / np.maximum(length * np.linalg.norm(incoming), 1e-12)
            costs = costs + turn * (1 - cos)
        return costs

    node, incoming = root, None
    for _ in range(n):
        in_tree[node] = True
        costs = edge_costs(node, incoming)
        better = ~in_tree & (costs < best)
        best[better] = costs[better]
        best_parent[better] = node
        candidates = np.where(in_tree, np.inf, best)
        if not np.isfinite(candidates).any():
            break
        node = int(np.argmin(candidates))
        parent[node] = best_parent[node]
        incoming = rest[node] - rest[parent[node]] if rest is not None else None
    return parent


def estimate_skeleton(traces: LabeledTraces, params: SkeletonParams | None = None, root: int | None = None) -> Skeleton:
    """The marker skeleton of ``traces`` (2.4.1, steps 2 and 3).

    Parameters
    ----------
    traces : LabeledTraces
        ``(F, M, 3)`` dense branch markers, NaN gaps allowed; run
        :func:`merge_duplicate_traces` first if a tracker may have split markers.
    params : SkeletonParams
    root : int, optional
        Column of the trunk-base marker; default the lowest marker at rest.

    Returns
    -------
    Skeleton
    """
    params = params or SkeletonParams()
    require(traces.n_markers >= 2, CaptureContentError, f"a skeleton needs at least 2 markers, got {traces.n_markers}")
    features = marker_features(traces, params)
    rest = features["rest"]
    if root is None:
        root = int(np.argmin(rest[:, 1]))
    require(0 <= root < traces.n_markers, ParameterError, f"root must be a marker column in [0, {traces.n_markers})")
    rep = rest if params.representative == "rest" else features["mean"]
    if params.cost == "paper":
        cost = paper_cost(features, params.alpha, params.beta, params.gamma)
        parent = minimum_spanning_skeleton(cost, root)
    else:
        cost = improved_cost(traces, features, params, root)
        parent = prim_skeleton(cost, root, rest, params.turn)
    return Skeleton(parent=parent, root=root, rest=rep, cost=cost)
