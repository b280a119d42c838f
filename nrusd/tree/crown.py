"""Tree crowns from branch-tip markers by particle flow (dissertation ch. 4).

Two stages, both pure numpy/scipy:

* :func:`find_stationary_tips` (4.4) -- cluster the unlabeled tip capture
  over its stationary phase, drop clusters present in under 1/4 of the
  frames as noise, average the rest into one rest position per recorded tip.
  :func:`estimate_wind_direction` infers the dominant wind from the tip
  motion by PCA (4.3) when the fan position is not given.
* :func:`grow_crown` (4.5) -- a synthetic trunk, extra tip particles in the
  convex hull (or a vertical stack of boxes) of the recorded tips, and the
  particle flow of Fig. 4.8 and eqs. 4.1-4.3 with merging; the particle
  paths become a :class:`~nrusd.tree.model.TreeStructure`.

References: J. Long, "Animating Non-rigid Bodies using Motion Capture",
BYU 2013, ch. 4; J. Long and M. Jones, "3D Tree Modeling using Motion
Capture", PMA 2012.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import Delaunay, QhullError, cKDTree

from nrusd.capture.model import UnlabeledFrames
from nrusd.errors import CaptureContentError, ParameterError, require
from nrusd.tree.model import TreeStructure, check_fields

UP = np.array([0.0, 1.0, 0.0])
# m: no captured tree crown is this large (4.3: indoor trees under 2.5 m; laser-scanned ones reach ~12 m),
# so tips spread wider are a capture in millimetres or centimetres read as metres
MAX_CROWN_EXTENT = 50.0
BOUNDINGS = ("hull", "boxes")
SHAPE_TARGETS = ("root", "nearest")


@dataclass(frozen=True)
class TipParams:
    """Stationary clustering and averaging of recorded tips (4.4)."""

    min_presence: float = field(default=0.25, metadata={  # 4.4: under 1/4 of the frames is noise
        "help": "share of the stationary frames a tip cluster must appear in; rarer clusters are noise"})
    cluster_radius: float = field(default=0.02, metadata={  # m; tips are cm apart, stationary jitter ~1e-3 m (Fig. 4.10)
        "help": "metres: a point joins the tip cluster whose running mean is within this distance"})
    motion_tolerance: float = field(default=0.002, metadata={  # m: 2 x the 1e-3 m stationary motion of Fig. 4.10
        "help": "metres: tips further than this from rest mean the stationary phase is over"})
    stationary_frames: int = field(default=0, metadata={
        "help": "frames of the stationary phase; 0 finds where the tips start moving"})
    max_cluster_frames: int = field(default=200, metadata={  # the running means settle well within 200 frames
        "help": "at most this many evenly spaced stationary frames seed the clusters (all are averaged)"})

    def __post_init__(self) -> None:
        check_fields(self, {
            "min_presence": 0 < self.min_presence <= 1,
            "cluster_radius": self.cluster_radius > 0,
            "motion_tolerance": self.motion_tolerance > 0,
            "stationary_frames": self.stationary_frames >= 0,
            "max_cluster_frames": self.max_cluster_frames >= 1,
        })


@dataclass(frozen=True)
class StationaryTips:
    """Rest positions of the recorded tips and what clustering threw away (4.4).

    Parameters
    ----------
    positions : (K, 3) float64
        Averaged rest position of each recorded tip, metres.
    presence : (K,) float64
        Share of the stationary frames in which the tip was seen.
    noise : (J, 3) float64
        Mean positions of the clusters rejected as noise (present too rarely).
    n_stationary_frames : int
        Length of the stationary phase the averages come from.
    n_noise_points : int
        Capture samples of the stationary phase that fell in noise clusters.
    """

    positions: np.ndarray
    presence: np.ndarray
    noise: np.ndarray
    n_stationary_frames: int
    n_noise_points: int

    @property
    def n_tips(self) -> int:
        return len(self.positions)


def _seed_clusters(frames: UnlabeledFrames, frame_indices: np.ndarray, radius: float) -> np.ndarray:
    """Running-mean clusters over the given frames: (C, 3) centres.

    In a stationary phase the forward-differencing prediction of 4.4 is the
    trace's own mean, so each frame's points join the nearest running mean
    within ``radius`` and the rest start new clusters.
    """
    sums = np.zeros((0, 3))
    counts = np.zeros(0)
    for index in frame_indices:
        points = frames.frame(int(index))
        if len(points) == 0:
            continue
        if len(sums):
            distance, nearest = cKDTree(sums / counts[:, None]).query(points, distance_upper_bound=radius)
            matched = np.isfinite(distance)
            np.add.at(sums, nearest[matched], points[matched])
            np.add.at(counts, nearest[matched], 1.0)
            points = points[~matched]
        sums = np.concatenate([sums, points])
        counts = np.concatenate([counts, np.ones(len(points))])
    return sums / counts[:, None]


def _moving_start(frames: UnlabeledFrames, centres: np.ndarray, tolerance: float) -> int:
    """First frame from which most points sit further than ``tolerance`` from every rest centre."""
    distance, _ = cKDTree(centres).query(frames.positions)
    frame_of_point = frames.frame_of_point()
    counts = np.maximum(frames.counts, 1)
    moving_share = np.bincount(frame_of_point, weights=distance > tolerance, minlength=frames.n_frames) / counts
    # a tenth of a second of mostly moving tips, so one ghost-heavy frame does not end the phase
    window = max(1, int(round(frames.rate / 10)))
    run = np.convolve((moving_share > 0.5).astype(np.int64), np.ones(window, dtype=np.int64), mode="valid")
    moving = np.nonzero(run == window)[0]
    return int(moving[0]) if len(moving) else frames.n_frames


def find_stationary_tips(frames: UnlabeledFrames, params: TipParams | None = None) -> StationaryTips:
    """Cluster and average the recorded branch tips of an unlabeled capture (4.4).

    Parameters
    ----------
    frames : UnlabeledFrames
        Raw tip capture, metres, Y up, starting with a stationary phase
        (4.7: about 20 s at 100 Hz before the fan is switched on).
    params : TipParams

    Returns
    -------
    StationaryTips
        One averaged rest position per cluster present in at least
        ``min_presence`` of the stationary frames; the rest is noise.
    """
    params = params or TipParams()
    require(frames.n_points > 0, CaptureContentError, "the tip capture has no marker positions")
    low, high = np.percentile(frames.positions, [1, 99], axis=0)  # percentiles: ghosts may fly far
    extent = float(np.max(high - low))
    require(extent <= MAX_CROWN_EXTENT, CaptureContentError,
            f"the tips spread over {extent:.0f} m; is the capture in millimetres or centimetres (metres expected)?")
    n_first = frames.n_frames if params.stationary_frames == 0 else min(params.stationary_frames, frames.n_frames)
    if params.stationary_frames == 0:
        # seed rest centres on the first half second, then find where the tips start moving
        head = np.arange(min(frames.n_frames, max(2, int(frames.rate / 2))))
        n_first = max(len(head), _moving_start(frames, _seed_clusters(frames, head, params.cluster_radius),
                                               params.motion_tolerance))
    stationary = frames.slice_frames(0, n_first)
    require(stationary.n_points > 0, CaptureContentError, "the stationary phase of the tip capture is empty")
    sampled = np.unique(np.linspace(0, n_first - 1, min(n_first, params.max_cluster_frames)).round().astype(int))
    centres = _seed_clusters(stationary, sampled, params.cluster_radius)
    # average every stationary sample, not only the seeding frames, into its cluster
    distance, cluster = cKDTree(centres).query(stationary.positions, distance_upper_bound=params.cluster_radius)
    inside = np.isfinite(distance)
    cluster_of_point = np.where(inside, cluster, -1)
    n_clusters = len(centres)
    sums = np.zeros((n_clusters, 3))
    np.add.at(sums, cluster_of_point[inside], stationary.positions[inside])
    n_points = np.bincount(cluster_of_point[inside], minlength=n_clusters)
    frame_of_point = stationary.frame_of_point()
    seen = np.unique(cluster_of_point[inside] * stationary.n_frames + frame_of_point[inside])
    presence = np.bincount(seen // stationary.n_frames, minlength=n_clusters) / stationary.n_frames
    means = sums / np.maximum(n_points, 1)[:, None]
    is_tip = (presence >= params.min_presence) & (n_points > 0)
    require(bool(is_tip.any()), CaptureContentError,
            f"no tip is present in {params.min_presence:.0%} of the {n_first} stationary frames")

    return StationaryTips(
        positions=means[is_tip],
        presence=presence[is_tip],
        noise=means[~is_tip & (n_points > 0)],
        n_stationary_frames=n_first,
        n_noise_points=int(n_points[~is_tip].sum() + (~inside).sum()),
    )


def estimate_wind_direction(frames: UnlabeledFrames, tips: StationaryTips) -> np.ndarray:
    """Dominant horizontal wind direction from the tip motion (4.3: "PCA can estimate the dominant wind direction").

    Every capture point is compared with its nearest rest tip; the first
    principal component of the horizontal displacements is the sway axis, and
    its sign is that of the mean displacement (the wind pushes tips downwind).
    All frames take part: the stationary ones add only millimetre jitter with
    no direction, and a gentle first wind phase may hide inside the phase
    :func:`find_stationary_tips` calls stationary.

    Returns
    -------
    (3,) float64 unit vector with y = 0, or zeros if the tips never move.
    """
    moving = frames.positions
    if len(moving) < 3:
        return np.zeros(3)
    tree = cKDTree(tips.positions)
    distance, nearest = tree.query(moving)
    # gate at half the tip spacing so points are not credited to a neighbouring tip
    spacing = tree.query(tips.positions, k=2)[0][:, 1] if tips.n_tips > 1 else np.array([np.inf])
    gate = 0.5 * np.median(spacing)
    keep = distance < gate
    horizontal = (moving[keep] - tips.positions[nearest[keep]])[:, [0, 2]]
    if len(horizontal) < 3 or not np.any(horizontal):
        return np.zeros(3)
    _, _, axes = np.linalg.svd(horizontal - horizontal.mean(axis=0), full_matrices=False)
    axis = axes[0]
    if np.dot(axis, horizontal.mean(axis=0)) < 0:
        axis = -axis
    return np.array([axis[0], 0.0, axis[1]]) / np.linalg.norm(axis)


@dataclass(frozen=True)
class FlowParams:
    """Particle flow of 4.5: trunk, extra tips, forces (Fig. 4.8) and steps (eqs. 4.1-4.3)."""

    # 4.5: the total is "set to be similar to the original tree"; without a count, 4 x the ~30 markers of
    # 4.3 ("the number of branch tips exceeds the number of markers") is a medium sapling
    n_tips: int = field(default=0, metadata={
        "help": "tips of the grown tree, recorded ones included; 0 means 4 x the recorded tips"})
    bounding: str = field(default="hull", metadata={  # 4.5: the convex hull is recommended
        "help": "where extra tips are placed: hull (convex hull of the recorded tips) or boxes (vertical stack)"})
    n_boxes: int = field(default=4, metadata={  # Fig. 4.5c: the crown height divided into four
        "help": "boxes in the vertical stack (--bounding boxes)"})
    n_trunk_nodes: int = field(default=10, metadata={  # 4.5: about 10 trunk nodes (nine for the pine)
        "help": "nodes of the synthetic trunk"})
    trunk_scale: float = field(default=1.2, metadata={  # 4.5: trunk about 1.2 x the crown height
        "help": "trunk length as a multiple of the crown height"})
    trunk_jitter: float = field(default=0.01, metadata={  # Fig. 4.4c: random x/z offsets look more natural
        "help": "x/z offset of the trunk nodes, share of the crown width"})
    ground: float = field(default=0.0, metadata={
        "help": "height of the ground in metres, where the trunk starts (or at the lowest tip if lower)"})
    attractor_height: float = field(default=0.0, metadata={  # 4.5: node nearest the crown's lower bound; Fig. 4.13 moves it
        "help": "root attractor on the crown height: 0 at its lower bound (4.5), 1 at its top"})
    shape_target: str = field(default="root", metadata={  # Fig. 4.8: towards the root attractor
        "help": "shape-format points to the root attractor (root, Fig. 4.8) or to the nearest trunk node (nearest, 4.1)"})
    alpha: float = field(default=0.25, metadata={  # Fig. 4.8: alpha in [0, 1]
        "help": "shape-format magnitude = alpha x mean particle height (Fig. 4.8)"})
    beta: float = field(default=0.3, metadata={  # eq. 4.1: beta in [0.1, 0.5]
        "help": "step L = beta x distance to the nearest trunk node (eq. 4.1)"})
    gravity_weight: float = field(default=0.3, metadata={  # eq. 4.2 omega_1; Fig. 4.14: 0.01, 0.2, -0.2
        "help": "omega_1 of eq. 4.2; negative gives a willow (Fig. 4.14c)"})
    shape_weight: float = field(default=1.0, metadata={  # eq. 4.2 omega_2
        "help": "omega_2 of eq. 4.2 (shape-format towards the root attractor)"})
    wind_weight: float = field(default=0.05, metadata={  # eq. 4.2 omega_3; Fig. 4.15: 0.01, 0.07, 0.15
        "help": "omega_3 of eq. 4.2 (dominant wind)"})
    wind_strength: float = field(default=1.0, metadata={  # Fig. 4.8: magnitude |F_w|, kept below the other forces (4.7)
        "help": "|F_w| in metres, the unit of the other two force magnitudes"})
    merge_distance: float = field(default=0.02, metadata={
        "help": "particles closer than this share of the crown extent merge (4.5)"})
    trunk_merge_distance: float = field(default=0.03, metadata={
        "help": "a particle closer than this share of the crown extent to a trunk node joins the trunk (4.5)"})
    max_steps: int = field(default=200, metadata={
        "help": "steps after which a particle still flowing is joined to its nearest trunk node"})

    def __post_init__(self) -> None:
        check_fields(self, {
            "n_tips": self.n_tips >= 0,
            "bounding": self.bounding in BOUNDINGS,
            "n_boxes": self.n_boxes >= 1,
            "n_trunk_nodes": self.n_trunk_nodes >= 2,
            "trunk_scale": self.trunk_scale > 0,
            "trunk_jitter": 0 <= self.trunk_jitter < 1,
            "ground": np.isfinite(self.ground),
            "attractor_height": 0 <= self.attractor_height <= 1,
            "shape_target": self.shape_target in SHAPE_TARGETS,
            "alpha": 0 <= self.alpha <= 1,
            "beta": 0 < self.beta <= 1,
            "gravity_weight": np.isfinite(self.gravity_weight),
            "shape_weight": self.shape_weight > 0,
            "wind_weight": np.isfinite(self.wind_weight),
            "wind_strength": self.wind_strength >= 0,
            "merge_distance": 0 < self.merge_distance < 1,
            "trunk_merge_distance": 0 < self.trunk_merge_distance < 1,
            "max_steps": self.max_steps >= 1,
        })


@dataclass(frozen=True)
class Crown:
    """A grown crown: the branching structure and how it came about.

    Parameters
    ----------
    tree : TreeStructure
        Trunk nodes first (node 0 = trunk base), then particle path nodes.
    tips : (T, 3) float64
        Start positions of all particles: recorded tips first, then extra ones.
    n_recorded : int
        How many of ``tips`` were recorded by motion capture.
    n_trunk_nodes : int
    n_steps : int
        Flow steps taken until every particle had merged.
    n_forced : int
        Particles still flowing after ``max_steps``, joined to their nearest trunk node.
    """

    tree: TreeStructure
    tips: np.ndarray
    n_recorded: int
    n_trunk_nodes: int
    n_steps: int
    n_forced: int


def _crown_extent(tips: np.ndarray) -> float:
    return float(np.max(tips.max(axis=0) - tips.min(axis=0)))


def make_trunk(tips: np.ndarray, params: FlowParams, rng: np.random.Generator) -> np.ndarray:
    """Synthetic trunk (4.5, Fig. 4.4): ``n_trunk_nodes`` on a vertical line with random x/z offsets.

    The line stands on the ground at the crown's horizontal centre and is
    ``trunk_scale`` x the crown height (the height of the tips' bounding
    box) long, but never higher than the crown top: the dissertation's pine
    filled its box from the pot up, where 1.2 x the crown height reaches the
    top. Returns (n_trunk_nodes, 3) from base to top.
    """
    low, high = tips.min(axis=0), tips.max(axis=0)
    crown_height = max(high[1] - low[1], 1e-6)
    base = min(params.ground, low[1])
    top = max(min(base + params.trunk_scale * crown_height, high[1]), base + 1e-3)
    centre = (low + high) / 2
    heights = np.linspace(base, top, params.n_trunk_nodes)
    offsets = rng.normal(scale=params.trunk_jitter * float(np.max(high - low)), size=(params.n_trunk_nodes, 2))
    offsets[0] = 0.0  # the base stays on the centre line, where the tree stands
    return np.column_stack([centre[0] + offsets[:, 0], heights, centre[2] + offsets[:, 1]])


def _sample_hull(tips: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform in the convex hull of ``tips`` (Fig. 4.6): a volume-weighted Delaunay tetrahedron, then Dirichlet barycentric weights."""
    try:
        triangulation = Delaunay(tips)
    except QhullError:
        raise CaptureContentError("the recorded tips are flat or too few for a convex hull; use the boxes bounding") from None
    corners = tips[triangulation.simplices]  # (S, 4, 3)
    volume = np.abs(np.linalg.det(corners[:, 1:] - corners[:, :1]))
    choice = rng.choice(len(corners), size=n, p=volume / volume.sum())
    weights = rng.dirichlet(np.ones(4), size=n)
    return np.einsum("nk,nkd->nd", weights, corners[choice])


def _sample_boxes(tips: np.ndarray, n: int, n_boxes: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points in a vertical stack of bounding boxes (Fig. 4.5), per box in proportion to its recorded tips."""
    edges = np.linspace(tips[:, 1].min(), tips[:, 1].max(), n_boxes + 1)
    box_of_tip = np.clip(np.searchsorted(edges, tips[:, 1], side="right") - 1, 0, n_boxes - 1)
    per_box = np.bincount(box_of_tip, minlength=n_boxes)
    # largest-remainder split so the counts add up to n exactly
    share = n * per_box / per_box.sum()
    counts = np.floor(share).astype(int)
    counts[np.argsort(counts - share)[: n - counts.sum()]] += 1
    samples = []
    for box, count in enumerate(counts):
        members = tips[box_of_tip == box]
        if count == 0 or len(members) == 0:
            continue
        low, high = members.min(axis=0), members.max(axis=0)
        high = np.where(high > low, high, low + 1e-9)
        low[1], high[1] = edges[box], edges[box + 1]
        samples.append(rng.uniform(low, high, size=(count, 3)))
    return np.concatenate(samples) if samples else np.zeros((0, 3))


def add_extra_tips(tips: np.ndarray, params: FlowParams, rng: np.random.Generator) -> np.ndarray:
    """Recorded tips followed by random ones inside the crown bound (4.5), ``n_tips`` in all."""
    n_total = params.n_tips if params.n_tips else 4 * len(tips)
    n_extra = max(0, n_total - len(tips))
    if n_extra == 0:
        return tips.copy()
    if params.bounding == "hull":
        extra = _sample_hull(tips, n_extra, rng)
    else:
        extra = _sample_boxes(tips, n_extra, params.n_boxes, rng)
    return np.concatenate([tips, extra])


def _merge_groups(positions: np.ndarray, radius: float) -> tuple[int, np.ndarray]:
    """Connected groups of points closer than ``radius`` (single linkage over cKDTree pairs)."""
    pairs = cKDTree(positions).query_pairs(radius, output_type="ndarray")
    n = len(positions)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)


MAX_REACH = 2.0  # x the farthest start: a particle further than this from the trunk is flowing away (4.7)


def grow_crown(
    tips: np.ndarray,
    params: FlowParams | None = None,
    *,
    wind_direction: np.ndarray | None = None,
    seed: int = 0,
) -> Crown:
    """Grow a branching structure from recorded tips by particle flow (4.5).

    Parameters
    ----------
    tips : (K, 3) float
        Rest positions of the recorded tips, metres, Y up (:func:`find_stationary_tips`).
    params : FlowParams
    wind_direction : (3,) float, optional
        Dominant wind direction (the fan position, 4.3, or
        :func:`estimate_wind_direction`); normalised; None or zeros = no wind force.
    seed : int
        Seeds the trunk offsets and the extra tips.

    Returns
    -------
    Crown

    Notes
    -----
    Each step, for every flowing particle at ``S_p`` with nearest trunk node ``S_t``:

    * gravity ``G = (0, -1, 0) |S_p - S_t|``; shape-format ``S`` towards the
      root attractor ``S_r`` with magnitude ``alpha`` x the mean particle
      height (a constant, computed once); wind ``W = |F_w| w`` (Fig. 4.8).
      Fig. 4.8 prints the shape-format direction as ``S_p - S_r`` but the
      text says it points from ``S_p`` to ``S_r`` so that particles reach the
      trunk; the code follows the text.
    * ``D = (w1 G + w2 S + w3 W) / 3`` (eq. 4.2), used as a direction: it is
      normalised, so that ``L = beta |S_p - S_t|`` (eq. 4.1) is the step
      length in metres of ``V(m) = V(m-1) + L D`` (eq. 4.3).
    * particles closer than the merge distance merge at their mean; a
      particle close to a trunk node joins the trunk there.
    """
    params = params or FlowParams()
    tips = np.asarray(tips, dtype=np.float64)
    require(tips.ndim == 2 and tips.shape[1] == 3 and len(tips) >= 1, CaptureContentError,
            f"tips must have shape (K, 3) with K >= 1, got {tips.shape}")
    require(bool(np.isfinite(tips).all()), CaptureContentError, "tip positions contain NaN or inf")
    rng = np.random.default_rng(seed)
    trunk = make_trunk(tips, params, rng)
    starts = add_extra_tips(tips, params, rng)
    extent = max(_crown_extent(starts), 1e-3)
    merge_radius = params.merge_distance * extent
    trunk_radius = params.trunk_merge_distance * extent
    crown_low = starts[:, 1].min()
    crown_high = starts[:, 1].max()
    attractor_y = crown_low + params.attractor_height * (crown_high - crown_low)
    root_attractor = trunk[np.argmin(np.abs(trunk[:, 1] - attractor_y))]
    shape_magnitude = params.alpha * float(np.mean(starts[:, 1] - trunk[0, 1]))  # Fig. 4.8, computed once
    wind = np.zeros(3) if wind_direction is None else np.asarray(wind_direction, dtype=np.float64)
    norm = np.linalg.norm(wind)
    wind = wind / norm * params.wind_strength if norm > 0 else np.zeros(3)
    trunk_tree = cKDTree(trunk)
    reach = MAX_REACH * max(float(trunk_tree.query(starts)[0].max()), 1e-3)

    n_trunk = len(trunk)
    nodes = [trunk, starts]
    links_child: list[np.ndarray] = []
    links_parent: list[np.ndarray] = []
    n_nodes = n_trunk + len(starts)
    position = starts.copy()
    current = np.arange(n_trunk, n_nodes)  # node each flowing particle sits at
    n_steps = 0
    n_forced = 0
    while len(position):
        if n_steps == params.max_steps:
            _, nearest = trunk_tree.query(position)
            links_child.append(current)
            links_parent.append(nearest)
            n_forced += len(position)
            break
        n_steps += 1
        distance, nearest = trunk_tree.query(position)
        gravity = -UP * distance[:, None]
        target = root_attractor if params.shape_target == "root" else trunk[nearest]
        towards_target = target - position
        towards_target /= np.maximum(np.linalg.norm(towards_target, axis=1, keepdims=True), 1e-12)
        direction = (params.gravity_weight * gravity + params.shape_weight * shape_magnitude * towards_target
                     + params.wind_weight * wind) / 3  # eq. 4.2
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        step = params.beta * distance  # eq. 4.1
        position = position + step[:, None] * direction  # eq. 4.3
        # a particle the wind carries away from the trunk would run off geometrically (the step grows with
        # its distance, eq. 4.1): 4.7 warns of it; such a particle joins the nearest trunk node as at max_steps
        distance, nearest = trunk_tree.query(position)
        lost = distance > reach
        if lost.any():
            links_child.append(current[lost])
            links_parent.append(nearest[lost])
            n_forced += int(lost.sum())
            position, current = position[~lost], current[~lost]
        # merge particles with each other: the group continues from its mean (Fig. 4.7c, point AB)
        n_groups, group = _merge_groups(position, merge_radius)
        group_size = np.bincount(group, minlength=n_groups)
        merged = np.zeros((n_groups, 3))
        np.add.at(merged, group, position)
        merged /= group_size[:, None]
        new_nodes = np.arange(n_nodes, n_nodes + n_groups)
        nodes.append(merged)
        links_child.append(current)
        links_parent.append(new_nodes[group])
        n_nodes += n_groups
        position, current = merged, new_nodes
        # merge with the trunk
        distance, nearest = trunk_tree.query(position)
        joins = distance < trunk_radius
        links_child.append(current[joins])
        links_parent.append(nearest[joins])
        position, current = position[~joins], current[~joins]

    parent = np.full(n_nodes, -1, dtype=np.int64)
    parent[:n_trunk] = np.arange(-1, n_trunk - 1)  # the trunk is a chain up from the root at its base
    if links_child:
        parent[np.concatenate(links_child)] = np.concatenate(links_parent)
    return Crown(
        tree=TreeStructure(nodes=np.concatenate(nodes), parent=parent),
        tips=starts,
        n_recorded=len(tips),
        n_trunk_nodes=n_trunk,
        n_steps=n_steps,
        n_forced=n_forced,
    )


# Shape presets from one capture (Figs. 4.13-4.16): changes to the reconstruction's FlowParams.
SHAPE_PRESETS: dict[str, dict[str, float | str]] = {
    "reconstruction": {},
    # Fig. 4.13: a leader through the crown; shape-format towards the nearest trunk node (the
    # second trunk vector of 4.1), so branches join the leader near their own height
    "excurrent": {"shape_target": "nearest", "trunk_scale": 10.0, "gravity_weight": 0.1},
    # Fig. 4.13: a short trunk and a strong pull to a low attractor, branches fork from low down
    "decurrent": {"attractor_height": 0.0, "trunk_scale": 0.5, "alpha": 1.0},
    # Fig. 4.14c: a negative gravity weight gives the willow-like shape (4.7)
    # with the attractor high on a full-height trunk, so the branches arch up and hang down
    "willow": {"gravity_weight": -0.3, "attractor_height": 0.75, "trunk_scale": 10.0},
    # Fig. 4.15c: the largest wind weight bends branches towards the wind
    "wind-bent": {"wind_weight": 0.15, "wind_strength": 2.0},
}


def preset_params(base: FlowParams, preset: str) -> FlowParams:
    """``base`` with the changes of one of :data:`SHAPE_PRESETS`."""
    require(preset in SHAPE_PRESETS, ParameterError,
            f"shape preset {preset!r} is not one of {', '.join(SHAPE_PRESETS)}")
    return replace(base, **SHAPE_PRESETS[preset])
