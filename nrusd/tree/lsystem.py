"""Tree modeling with L-systems, a probability hemisphere and growth levels (dissertation ch. 5).

The combined method of 5.3:

1. A branch library: each entry is an L-system (axiom, rules, angle,
   iterations; Fig. 5.1) drawn by a 3D turtle into a small branch unit with
   unit-length twigs (5.3.1).
2. A hemisphere over the trunk top whose regions carry the probability of
   releasing a particle there (5.3.2; photokinesis: a sun track, 5.3.6).
3. Per growth level a number of particles, each standing for one branch
   unit; a particle starts on the hemisphere, moves in a Brownian way and
   lands at the nearest growth point of the previous level; the unit grows
   from there towards where the particle came from (5.3.5).
4. A dynamic bounding box of the tree: a branch whose addition makes the
   tree's box intersect an obstacle box is cancelled (5.3.3, Fig. 5.10).
5. Growth levels set branch size, leaf size and colour by age (5.3.4), and
   flowers and fruits by level (5.4.2).

Baselines for Figs. 5.11-5.12: :func:`grow_pure_lsystem` (one rule set
rewritten to the whole tree) and :func:`grow_dla` (one diffusion-limited
aggregation particle per twig).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from nrusd.errors import CaptureContentError, ParameterError, require
from nrusd.tree.leaves import Instances, LeafParams, make_leaf_mesh, place_leaves
from nrusd.tree.model import TreeStructure, check_fields
from nrusd.tree.pipe import with_pipe_radii

UP = np.array([0.0, 1.0, 0.0])
BARK_OLD = np.array([0.30, 0.20, 0.12])  # 5.3.4: older branches dark brown
BARK_YOUNG = np.array([0.55, 0.45, 0.25])
LEAF_OLD = np.array([0.10, 0.35, 0.10])  # 5.3.4: older leaves dark green
LEAF_YOUNG = np.array([0.55, 0.85, 0.30])  # younger ones light green
FLOWER_RED = (0.85, 0.10, 0.15)  # 5.4.2: small red flowers on the top level
FRUIT_ORANGE = (0.95, 0.45, 0.05)


@dataclass(frozen=True)
class LSystemRules:
    """One L-system: ``axiom``, rewriting ``rules`` (symbol -> replacement), turn ``angle`` in degrees."""

    axiom: str
    rules: tuple[tuple[str, str], ...]
    angle: float
    iterations: int

    def __post_init__(self) -> None:
        require(bool(self.axiom), ParameterError, "axiom must not be empty")
        require(0 <= self.iterations <= 12, ParameterError, f"iterations = {self.iterations} is out of range [0, 12]")
        require(np.isfinite(self.angle), ParameterError, f"angle = {self.angle!r} must be a number of degrees")
        for symbol, _ in self.rules:
            require(len(symbol) == 1, ParameterError, f"rule predecessor {symbol!r} must be one symbol")

    @classmethod
    def parse(cls, axiom: str, rules: str, angle: float, iterations: int) -> LSystemRules:
        """Rules written ``"F=F[-F]F; X=F[+X]"`` (``->`` works too)."""
        pairs = []
        for text in filter(None, (part.strip() for part in rules.split(";"))):
            text = text.replace("->", "=")
            require("=" in text, ParameterError, f"rule {text!r} must read SYMBOL=REPLACEMENT")
            symbol, replacement = (piece.strip() for piece in text.split("=", 1))
            pairs.append((symbol, replacement))
        return cls(axiom.strip(), tuple(pairs), float(angle), int(iterations))


# Fig. 5.1: variables F, constants + -, start F, F -> F[-F][+F][-F]F[++F]F, 25 degrees, one iteration
FIG_5_1 = LSystemRules("F", (("F", "F[-F][+F][-F]F[++F]F"),), 25.0, 1)
# 3D entries of the branch library (5.3.1: "users who know L-systems can also define their own")
BRANCH_LIBRARY = (
    FIG_5_1,
    LSystemRules("F", (("F", "F[&+F][&-F]F[^/F]F"),), 28.0, 1),
    LSystemRules("F", (("F", "F[+&F]F[-^F][/+&F]F"),), 22.0, 1),
    LSystemRules("F", (("F", "FF[&F][\\&F][/&F]"),), 32.0, 1),
)


def expand(rules: LSystemRules, max_length: int = 5_000_000) -> str:
    """The string after ``rules.iterations`` parallel rewrites of the axiom."""
    table = str.maketrans(dict(rules.rules)) if rules.rules else None
    text = rules.axiom
    for _ in range(rules.iterations):
        text = text.translate(table) if table else text
        require(len(text) <= max_length, ParameterError,
                f"the L-system grows past {max_length} symbols; lower the iterations")
    return text


def _axis_rotation(axis: int, degrees: float) -> np.ndarray:
    """Right-handed rotation of the turtle frame about its own H (0), L (1) or U (2) axis."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    rotation = np.eye(3)
    rotation[i, i] = rotation[j, j] = c
    rotation[i, j], rotation[j, i] = -s, s
    return rotation


@dataclass(frozen=True)
class TurtleGeometry:
    """What the turtle drew: ``nodes (N, 3)``, ``parent (N,)`` (-1 for node 0 at the origin), ``order (N,)`` bracket depth."""

    nodes: np.ndarray
    parent: np.ndarray
    order: np.ndarray

    @property
    def n_segments(self) -> int:
        return len(self.nodes) - 1


def interpret(text: str, angle: float, step: float = 1.0) -> TurtleGeometry:
    """Draw an L-system string with a 3D turtle starting at the origin heading +Y.

    Symbols (Prusinkiewicz & Lindenmayer): ``F`` forward one step drawing a
    segment; ``f`` forward without drawing; ``+``/``-`` turn about U (yaw);
    ``&``/``^`` pitch down/up about L; ``\\``/``/`` roll about H; ``|`` turn
    around; ``[``/``]`` push/pop the turtle. Other symbols are variables and
    are skipped.
    """
    # frame columns: H (heading), L (left), U (up); start heading up the Y axis
    turns = {
        "+": _axis_rotation(2, angle), "-": _axis_rotation(2, -angle),
        "&": _axis_rotation(1, angle), "^": _axis_rotation(1, -angle),
        "\\": _axis_rotation(0, angle), "/": _axis_rotation(0, -angle),
        "|": _axis_rotation(2, 180.0),
    }
    frame = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # H = +Y, L = -X, U = +Z
    position = np.zeros(3)
    node = 0
    nodes = [position]
    parent = [-1]
    order = [0]
    stack = []
    for symbol in text:
        if symbol == "F":
            position = position + step * frame[:, 0]
            nodes.append(position)
            parent.append(node)
            order.append(len(stack))
            node = len(nodes) - 1
        elif symbol == "f":
            position = position + step * frame[:, 0]
        elif symbol in turns:
            frame = frame @ turns[symbol]
        elif symbol == "[":
            stack.append((position, frame, node))
        elif symbol == "]":
            require(bool(stack), ParameterError, "the L-system string closes a bracket it never opened")
            position, frame, node = stack.pop()
    return TurtleGeometry(np.array(nodes), np.array(parent, dtype=np.int64), np.array(order, dtype=np.int64))


def branch_unit(rules: LSystemRules) -> TurtleGeometry:
    """A library branch scaled so that its farthest node is 1 from its base (5.3.1: all units alike in size)."""
    geometry = interpret(expand(rules), rules.angle)
    reach = float(np.max(np.linalg.norm(geometry.nodes, axis=1)))
    require(reach > 0, ParameterError, "a library L-system draws no segment (it needs an F)")
    return TurtleGeometry(geometry.nodes / reach, geometry.parent, geometry.order)


@dataclass(frozen=True)
class LSystemParams:
    """Growth by branch particles from a hemisphere (ch. 5)."""

    axiom: str = field(default="F", metadata={"help": "axiom of the user's library branch (Fig. 5.1: F)"})
    rules: str = field(default="F=F[-F][+F][-F]F[++F]F", metadata={  # Fig. 5.1
        "help": "rules of the user's library branch, SYMBOL=REPLACEMENT separated by ';'"})
    angle: float = field(default=25.0, metadata={"help": "turn angle in degrees (Fig. 5.1: 25)"})  # Fig. 5.1
    iterations: int = field(default=1, metadata={"help": "rewrites of the user's branch (Fig. 5.1: one)"})  # Fig. 5.1
    pure_iterations: int = field(default=4, metadata={  # Fig. 5.11b: the same rules rewritten to a whole tree
        "help": "rewrites of the same rules for the pure L-system baseline"})
    levels: int = field(default=3, metadata={"help": "growth levels, the trunk being level 1 (Fig. 5.4: three)"})  # 5.3.4
    branch_particles: int = field(default=24, metadata={  # 5.3.5: e.g. 10 particles for growth level 2
        "help": "branch particles released for growth level 2"})
    particle_growth: float = field(default=2.5, metadata={"help": "particles of each level / particles of the level before"})
    trunk_height: float = field(default=0.8, metadata={"help": "metres from the ground to the hemisphere centre"})
    crown_radius: float = field(default=1.0, metadata={  # 5.3.2: bigger than the crown
        "help": "hemisphere radius in metres"})
    branch_length: float = field(default=0.55, metadata={"help": "size of a level-2 branch unit in metres"})
    length_ratio: float = field(default=0.55, metadata={"help": "unit size of each level / size of the level before"})
    n_azimuth: int = field(default=8, metadata={"help": "hemisphere regions around (Fig. 5.3)"})  # Fig. 5.3
    n_elevation: int = field(default=3, metadata={"help": "hemisphere regions from horizon to zenith"})
    sun_track: bool = field(default=False, metadata={  # 5.3.6 photokinesis: particles mostly from the sun's track
        "help": "photokinesis: release most particles from the regions of the sun's track"})
    sun_share: float = field(default=0.8, metadata={"help": "share of the particles from the sun's track"})
    walk_step: float = field(default=0.05, metadata={"help": "metres per Brownian step"})
    walk_steps: int = field(default=60, metadata={"help": "Brownian steps before a particle lands at the nearest growth point"})
    landing_distance: float = field(default=0.05, metadata={  # 5.3.2: a landing constraint by nearest distance
        "help": "metres: a particle this close to a growth point lands there"})
    flower_share: float = field(default=0.3, metadata={"help": "share of top-level tips with a flower (5.4.2)"})
    fruit_share: float = field(default=0.15, metadata={"help": "share of lower-level tips with a fruit (5.4.2)"})
    dla_particles: int = field(default=0, metadata={  # 5.4.3: a DLA particle per twig
        "help": "particles of the DLA baseline; 0 = as many as the combined tree has twigs"})

    def __post_init__(self) -> None:
        LSystemRules.parse(self.axiom, self.rules, self.angle, self.iterations)
        check_fields(self, {
            "pure_iterations": 1 <= self.pure_iterations <= 8,
            "levels": 2 <= self.levels <= 6,
            "branch_particles": self.branch_particles >= 1,
            "particle_growth": 0 < self.particle_growth <= 10,
            "trunk_height": self.trunk_height > 0,
            "crown_radius": self.crown_radius > 0,
            "branch_length": self.branch_length > 0,
            "length_ratio": 0 < self.length_ratio <= 1,
            "n_azimuth": self.n_azimuth >= 1,
            "n_elevation": self.n_elevation >= 1,
            "sun_share": 0 <= self.sun_share <= 1,
            "walk_step": self.walk_step > 0,
            "walk_steps": self.walk_steps >= 0,
            "landing_distance": self.landing_distance > 0,
            "flower_share": 0 <= self.flower_share <= 1,
            "fruit_share": 0 <= self.fruit_share <= 1,
            "dla_particles": self.dla_particles >= 0,
        })

    def user_rules(self) -> LSystemRules:
        return LSystemRules.parse(self.axiom, self.rules, self.angle, self.iterations)


@dataclass(frozen=True)
class Hemisphere:
    """Where particles come from (5.3.2).

    Parameters
    ----------
    centre : (3,) float
        On the trunk top, metres.
    radius : float
        Metres, bigger than the crown.
    probabilities : (n_elevation, n_azimuth) float
        Chance that a particle starts in each region; sums to 1. Rows go
        from the horizon up; azimuth 0 is +X, turning towards +Z.
    """

    centre: np.ndarray
    radius: float
    probabilities: np.ndarray

    def __post_init__(self) -> None:
        probabilities = np.asarray(self.probabilities, dtype=np.float64)
        require(probabilities.ndim == 2 and bool(np.all(probabilities >= 0)) and probabilities.sum() > 0,
                ParameterError, "hemisphere probabilities must be a non-negative (elevation, azimuth) table")
        object.__setattr__(self, "probabilities", probabilities / probabilities.sum())
        object.__setattr__(self, "centre", np.asarray(self.centre, dtype=np.float64))

    def region_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(elevation edges (E + 1,), azimuth edges (A + 1,)) in radians."""
        n_elevation, n_azimuth = self.probabilities.shape
        return np.linspace(0, np.pi / 2, n_elevation + 1), np.linspace(0, 2 * np.pi, n_azimuth + 1)

    def region_of(self, directions: np.ndarray) -> np.ndarray:
        """(M,) flat region index of unit directions (M, 3) from the centre (below the horizon: lowest band)."""
        elevation_edges, azimuth_edges = self.region_edges()
        elevation = np.arcsin(np.clip(directions[:, 1], 0, 1))
        azimuth = np.mod(np.arctan2(directions[:, 2], directions[:, 0]), 2 * np.pi)
        row = np.clip(np.searchsorted(elevation_edges, elevation, side="right") - 1, 0, len(elevation_edges) - 2)
        column = np.clip(np.searchsorted(azimuth_edges, azimuth, side="right") - 1, 0, len(azimuth_edges) - 2)
        return row * (len(azimuth_edges) - 1) + column

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` points on the hemisphere surface: a region by its probability, then area-uniform inside it."""
        elevation_edges, azimuth_edges = self.region_edges()
        region = rng.choice(self.probabilities.size, size=n, p=self.probabilities.ravel())
        row, column = np.divmod(region, self.probabilities.shape[1])
        sin_elevation = rng.uniform(np.sin(elevation_edges[row]), np.sin(elevation_edges[row + 1]))
        azimuth = rng.uniform(azimuth_edges[column], azimuth_edges[column + 1])
        cos_elevation = np.sqrt(1 - sin_elevation**2)
        directions = np.column_stack([cos_elevation * np.cos(azimuth), sin_elevation, cos_elevation * np.sin(azimuth)])
        return self.centre + self.radius * directions


def _area_weights(n_elevation: int, n_azimuth: int) -> np.ndarray:
    """Solid angle of each region, so uniform probabilities mean uniform over the surface."""
    edges = np.linspace(0, np.pi / 2, n_elevation + 1)
    band = np.diff(np.sin(edges))
    return np.repeat(band[:, None], n_azimuth, axis=1)


def sun_track_probabilities(n_elevation: int, n_azimuth: int, sun_share: float, peak_elevation: float = 60.0) -> np.ndarray:
    """Photokinesis (5.3.6): ``sun_share`` of the particles from the regions under the sun's daily arc.

    The arc rises at azimuth 0 (+X, east), peaks at ``peak_elevation`` degrees
    over azimuth 90 (+Z, the equator side) and sets at azimuth 180 (-X).
    """
    azimuth = np.linspace(0, np.pi, 181)
    elevation = np.radians(peak_elevation) * np.sin(azimuth)
    track = np.column_stack([np.cos(elevation) * np.cos(azimuth), np.sin(elevation), np.cos(elevation) * np.sin(azimuth)])
    probe = Hemisphere(np.zeros(3), 1.0, np.ones((n_elevation, n_azimuth)))
    on_track = np.zeros(n_elevation * n_azimuth, dtype=bool)
    on_track[probe.region_of(track)] = True
    area = _area_weights(n_elevation, n_azimuth).ravel()
    probabilities = np.where(on_track, sun_share * area / area[on_track].sum(),
                             (1 - sun_share) * area / max(area[~on_track].sum(), 1e-12))
    return probabilities.reshape(n_elevation, n_azimuth)


def default_hemisphere(params: LSystemParams) -> Hemisphere:
    """The hemisphere over a ``trunk_height`` trunk at the origin: uniform, or the sun track."""
    if params.sun_track:
        probabilities = sun_track_probabilities(params.n_elevation, params.n_azimuth, params.sun_share)
    else:
        probabilities = _area_weights(params.n_elevation, params.n_azimuth)
    return Hemisphere(np.array([0.0, params.trunk_height, 0.0]), params.crown_radius, probabilities)


def fit_hemisphere(tips: np.ndarray, params: LSystemParams) -> Hemisphere:
    """A hemisphere fitted to a recorded crown: centre under the crown, probabilities from where its tips are.

    The centre stands at the crown's horizontal centre at the height of its
    lowest tip (the trunk top); the radius reaches 10 % past the farthest
    tip; each region's probability is the share of tips seen in its
    direction, plus a floor of a tenth of the uniform share so no region is
    shut.
    """
    tips = np.asarray(tips, dtype=np.float64)
    require(tips.ndim == 2 and tips.shape[1] == 3 and len(tips) >= 3, CaptureContentError,
            "fitting a hemisphere needs at least three recorded tips")
    low, high = tips.min(axis=0), tips.max(axis=0)
    centre = np.array([(low[0] + high[0]) / 2, low[1], (low[2] + high[2]) / 2])
    offsets = tips - centre
    reach = np.linalg.norm(offsets, axis=1)
    radius = 1.1 * float(reach.max())
    probe = Hemisphere(centre, radius, np.ones((params.n_elevation, params.n_azimuth)))
    directions = offsets / np.maximum(reach, 1e-12)[:, None]
    counts = np.bincount(probe.region_of(directions), minlength=probe.probabilities.size).astype(float)
    area = _area_weights(params.n_elevation, params.n_azimuth).ravel()
    probabilities = counts / counts.sum() + 0.1 * area / area.sum()
    return Hemisphere(centre, radius, probabilities.reshape(params.n_elevation, params.n_azimuth))


@dataclass(frozen=True)
class GrowthResult:
    """A grown tree and the effort it took.

    Parameters
    ----------
    tree : TreeStructure
    level : (N,) int64
        Growth level of each node: 1 trunk, 2 first branches, ... (5.3.4).
    instances : dict of str -> Instances
        ``Leaves``, ``Flowers``, ``Fruits`` by level.
    curve_colours : (C, 3) float
        Bark colour of each chain of ``tree.branches()`` by the age of its tip.
    n_particles : int
        Particles released (branch units for the combined method, twigs for DLA, 0 for a pure L-system).
    n_rejected : int
        Particles cancelled by the dynamic bounding box (5.3.3).
    n_walk_steps : int
        Brownian steps taken by all particles together.
    """

    tree: TreeStructure
    level: np.ndarray
    instances: dict[str, Instances]
    curve_colours: np.ndarray
    n_particles: int
    n_rejected: int
    n_walk_steps: int

    @property
    def n_segments(self) -> int:
        return self.tree.n_nodes - 1


def _rotations_from_up(directions: np.ndarray, roll: np.ndarray) -> Rotation:
    """Rotations taking +Y to each direction after a roll about +Y (minimal rotation, vectorised)."""
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    axis = np.cross(UP, directions)
    sin_angle = np.linalg.norm(axis, axis=1)
    angle = np.arctan2(sin_angle, directions @ UP)
    axis = np.where(sin_angle[:, None] > 1e-9, axis / np.maximum(sin_angle, 1e-12)[:, None], [[1.0, 0.0, 0.0]])
    return Rotation.from_rotvec(axis * angle[:, None]) * Rotation.from_rotvec(roll[:, None] * UP)


def _boxes_overlap(low: np.ndarray, high: np.ndarray, obstacles: np.ndarray) -> bool:
    """Whether the box [low, high] intersects any obstacle box ``(B, 2, 3)`` (5.3.3)."""
    if len(obstacles) == 0:
        return False
    return bool(np.any(np.all((low <= obstacles[:, 1]) & (high >= obstacles[:, 0]), axis=1)))


def _check_obstacles(obstacles) -> np.ndarray:
    obstacles = np.zeros((0, 2, 3)) if obstacles is None else np.asarray(obstacles, dtype=np.float64).reshape(-1, 2, 3)
    require(bool(np.all(obstacles[:, 1] > obstacles[:, 0])), ParameterError,
            "an obstacle box needs xmin < xmax, ymin < ymax, zmin < zmax")
    return obstacles


def _trunk(hemisphere: Hemisphere, n_nodes: int = 12) -> np.ndarray:
    """Level 1 (5.3.4): a vertical trunk from the ground under the centre into the lower crown."""
    top = hemisphere.centre + UP * 0.35 * hemisphere.radius
    base = np.array([hemisphere.centre[0], 0.0 if hemisphere.centre[1] > 0 else hemisphere.centre[1] - 1.0,
                     hemisphere.centre[2]])
    return base + np.linspace(0, 1, n_nodes)[:, None] * (top - base)


def _brownian_directions(positions: np.ndarray, centre: np.ndarray,
                          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """((K, 3) unit drift towards ``centre``, (K, 3) random unit moves) of K walking particles."""
    inward = centre - positions
    inward /= np.maximum(np.linalg.norm(inward, axis=1, keepdims=True), 1e-12)
    jitter = rng.normal(size=positions.shape)
    jitter /= np.linalg.norm(jitter, axis=1, keepdims=True)
    return inward, jitter


def _walk_to_growth_points(starts: np.ndarray, targets: cKDTree, hemisphere: Hemisphere,
                           params: LSystemParams, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Brownian walk of all particles of a level at once (5.3.5 step 2); (landing node per particle, steps taken).

    Each step is a random unit move plus an equal drift towards the
    hemisphere centre (the particle's initial direction, into the scene);
    a particle lands when a growth point is within ``landing_distance``,
    and after ``walk_steps`` at whichever growth point is nearest.
    """
    position = starts.copy()
    distance, landing = targets.query(position)
    walking = distance >= params.landing_distance
    n_steps = 0
    for _ in range(params.walk_steps):
        if not walking.any():
            break
        moving = position[walking]
        inward, jitter = _brownian_directions(moving, hemisphere.centre, rng)
        moving = moving + params.walk_step * (inward + jitter) / np.sqrt(2)
        position[walking] = moving
        n_steps += int(walking.sum())
        d, nearest = targets.query(moving)
        index = np.flatnonzero(walking)
        landing[index] = nearest
        walking[index[d < params.landing_distance]] = False
    return landing, n_steps


def _level_colours(levels: np.ndarray, n_levels: int, old: np.ndarray, young: np.ndarray) -> np.ndarray:
    share = (levels - 1) / max(n_levels - 1, 1)
    return old + share[:, None] * (young - old)


def _dress_levels(tree: TreeStructure, level: np.ndarray, n_levels: int, params: LSystemParams,
                  leaf_params: LeafParams | None, seed: int) -> tuple[dict[str, Instances], np.ndarray]:
    """Leaves, flowers and fruits by growth level, and bark colours per chain (5.3.4, 5.4.2).

    ``leaf_params.leaf_size`` is the blade length of the youngest (top-level) leaves.
    """
    leaf_params = leaf_params or LeafParams()
    rng = np.random.default_rng(seed)
    leaf_levels = np.arange(2, n_levels + 1)
    colours = _level_colours(leaf_levels, n_levels, LEAF_OLD, LEAF_YOUNG)
    prototypes = tuple(make_leaf_mesh(leaf_params.leaf_shape, colour, f"leaf_level{lv}")
                       for lv, colour in zip(leaf_levels, colours))
    # 5.3.4: older leaves are bigger than the young ones on top
    size_of_level = leaf_params.leaf_size * (1 + 0.3 * (n_levels - np.arange(n_levels + 1)))
    prototype_of_node = np.clip(level - 2, 0, len(prototypes) - 1)
    leaves = place_leaves(tree, leaf_params, seed=seed, prototypes=prototypes, prototype_of_node=prototype_of_node,
                          size_of_node=size_of_level[level])
    keep = level[leaves.node] >= 2  # no leaves on the trunk
    leaves = Instances(leaves.prototypes, leaves.proto_indices[keep], leaves.positions[keep],
                       leaves.orientations[keep], leaves.scales[keep], leaves.node[keep])
    tips = np.flatnonzero(tree.n_children() == 0)
    instances = {"Leaves": leaves}
    for name, shape, colour, chosen, size in (
        ("Flowers", "flower", FLOWER_RED, tips[(level[tips] == n_levels) & (rng.uniform(size=len(tips)) < params.flower_share)], 0.04),
        ("Fruits", "fruit", FRUIT_ORANGE, tips[(level[tips] < n_levels) & (level[tips] >= 2) & (rng.uniform(size=len(tips)) < params.fruit_share)], 0.05),
    ):
        upright = np.tile([0.0, 0.0, 0.0, 1.0], (len(chosen), 1))  # flowers face up, fruits hang down
        instances[name] = Instances((make_leaf_mesh(shape, colour, shape),), np.zeros(len(chosen), np.int32),
                                    tree.nodes[chosen], upright, np.full((len(chosen), 3), size), chosen)
    chains = [c for c in tree.branches() if len(c) >= 2]
    bark = _level_colours(level[[c[-1] for c in chains]], n_levels, BARK_OLD, BARK_YOUNG)
    return instances, bark


def grow_combined(
    params: LSystemParams | None = None,
    hemisphere: Hemisphere | None = None,
    *,
    obstacles: np.ndarray | None = None,
    seed: int = 0,
    leaf_params: LeafParams | None = None,
) -> GrowthResult:
    """The combined method of ch. 5: library branch units placed by hemisphere particles, level by level.

    Parameters
    ----------
    params : LSystemParams
    hemisphere : Hemisphere, optional
        Default :func:`default_hemisphere`.
    obstacles : (B, 2, 3) float, optional
        Boxes ``[min corner, max corner]`` in metres the tree must not grow into
        (5.3.3): a branch whose addition makes the tree's bounding box
        intersect one is cancelled, and the next particle is generated.
    seed : int
    leaf_params : LeafParams, optional
        Leaves (4.6); ``leaf_size`` is the blade length of the youngest ones.
    """
    params = params or LSystemParams()
    hemisphere = hemisphere or default_hemisphere(params)
    obstacles = _check_obstacles(obstacles)
    rng = np.random.default_rng(seed)
    library = [branch_unit(params.user_rules())] + [branch_unit(rules) for rules in BRANCH_LIBRARY[1:]]
    trunk = _trunk(hemisphere)
    nodes = [trunk]
    parent = [np.concatenate([[-1], np.arange(len(trunk) - 1)])]
    levels = [np.ones(len(trunk), dtype=np.int64)]
    n_nodes = len(trunk)
    box_low, box_high = trunk.min(axis=0), trunk.max(axis=0)
    # level-2 growth points: the trunk inside the crown (above 60 % of the height to the centre)
    growth = np.flatnonzero(trunk[:, 1] >= trunk[0, 1] + 0.6 * (hemisphere.centre[1] - trunk[0, 1]))
    n_particles = n_rejected = n_walk_steps = 0
    for level in range(2, params.levels + 1):
        count = max(1, int(round(params.branch_particles * params.particle_growth ** (level - 2))))
        all_nodes = np.concatenate(nodes)
        starts = hemisphere.sample(count, rng)
        landing, steps = _walk_to_growth_points(starts, cKDTree(all_nodes[growth]), hemisphere, params, rng)
        n_particles += count
        n_walk_steps += steps
        anchors = growth[landing]
        units = rng.integers(len(library), size=count)
        rotations = _rotations_from_up(starts - all_nodes[anchors], rng.uniform(0, 2 * np.pi, size=count))
        size = params.branch_length * params.length_ratio ** (level - 2)
        next_growth = []
        for particle in range(count):
            unit = library[units[particle]]
            anchor = anchors[particle]
            placed = all_nodes[anchor] + size * rotations[particle].apply(unit.nodes[1:])
            low = np.minimum(box_low, placed.min(axis=0))
            high = np.maximum(box_high, placed.max(axis=0))
            if _boxes_overlap(low, high, obstacles):  # 5.3.5 step 3: cancel and go to the next particle
                n_rejected += 1
                continue
            box_low, box_high = low, high
            # unit node k > 0 becomes tree node n_nodes + k - 1; the unit's base is the anchor
            unit_parent = unit.parent[1:]
            new_parent = np.where(unit_parent == 0, anchor, n_nodes + unit_parent - 1)
            nodes.append(placed)
            parent.append(new_parent)
            levels.append(np.full(len(placed), level, dtype=np.int64))
            next_growth.append(np.arange(n_nodes, n_nodes + len(placed)))
            n_nodes += len(placed)
        if next_growth:
            growth = np.concatenate(next_growth)
    tree = TreeStructure(np.concatenate(nodes), np.concatenate(parent))
    level_of_node = np.concatenate(levels)
    tree = with_pipe_radii(tree)
    instances, bark = _dress_levels(tree, level_of_node, params.levels, params, leaf_params, seed)
    return GrowthResult(tree, level_of_node, instances, bark, n_particles, n_rejected, n_walk_steps)


def grow_pure_lsystem(params: LSystemParams | None = None, hemisphere: Hemisphere | None = None, *,
                      seed: int = 0, leaf_params: LeafParams | None = None) -> GrowthResult:
    """Baseline of Fig. 5.11b: the user's rules rewritten ``pure_iterations`` times into one whole tree.

    The drawing is scaled so its top is where the combined crown ends (the
    hemisphere centre plus 0.8 radius); the bracket depth is the
    growth level. No particles: the tree is fully self-similar, and with no
    particle to cancel it has no obstacle control either (5.2.1: a pure
    L-system is generated at one time and hard to modify).
    """
    params = params or LSystemParams()
    hemisphere = hemisphere or default_hemisphere(params)
    rules = params.user_rules()
    geometry = interpret(expand(LSystemRules(rules.axiom, rules.rules, rules.angle, params.pure_iterations)), rules.angle)
    height = max(float(geometry.nodes[:, 1].max()), 1e-9)
    target = hemisphere.centre[1] + 0.8 * hemisphere.radius  # about where the combined crown ends
    base = np.array([hemisphere.centre[0], 0.0 if hemisphere.centre[1] > 0 else hemisphere.centre[1] - 1.0,
                     hemisphere.centre[2]])
    nodes = base + geometry.nodes * ((target - base[1]) / height)
    tree = with_pipe_radii(TreeStructure(nodes, geometry.parent))
    level = np.minimum(geometry.order + 1, params.levels)
    instances, bark = _dress_levels(tree, level, params.levels, params, leaf_params, seed)
    return GrowthResult(tree, level, instances, bark, 0, 0, 0)


def grow_dla(params: LSystemParams | None = None, hemisphere: Hemisphere | None = None, *, n_particles: int = 1000,
             obstacles: np.ndarray | None = None, seed: int = 0, leaf_params: LeafParams | None = None,
             batch: int = 32) -> GrowthResult:
    """Baseline of Fig. 5.12b: diffusion-limited aggregation, one particle per twig (5.4.3).

    Particles start on the hemisphere and walk (random unit step plus drift
    to the centre, step shrinking near the aggregate) until they come within
    one twig length of it; each adds one twig from the nearest node towards
    itself. Particles walk in batches of ``batch`` against the aggregate as
    it stood when the batch left: the aggregate's index is rebuilt per batch.
    """
    params = params or LSystemParams()
    hemisphere = hemisphere or default_hemisphere(params)
    obstacles = _check_obstacles(obstacles)
    rng = np.random.default_rng(seed)
    twig = params.branch_length * params.length_ratio ** (params.levels - 2) / 3
    trunk = _trunk(hemisphere)
    nodes = list(trunk)
    parent = list(np.concatenate([[-1], np.arange(len(trunk) - 1)]))
    box_low, box_high = trunk.min(axis=0), trunk.max(axis=0)
    n_rejected = n_walk_steps = 0
    released = 0
    max_steps = 50 * max(params.walk_steps, 1)
    while released < n_particles:
        count = min(batch, n_particles - released)
        released += count
        index = cKDTree(np.asarray(nodes))
        position = hemisphere.sample(count, rng)
        walking = np.ones(count, dtype=bool)
        nearest = np.zeros(count, dtype=np.int64)
        for _ in range(max_steps):
            distance, nearest_now = index.query(position[walking])
            where = np.flatnonzero(walking)
            nearest[where] = nearest_now
            stuck = distance < twig
            walking[where[stuck]] = False
            if not walking.any():
                break
            moving = position[walking]
            inward, jitter = _brownian_directions(moving, hemisphere.centre, rng)
            # far from the aggregate a long stride is safe; near it, a twig length
            stride = np.maximum(twig, 0.5 * (distance[~stuck] - twig))[:, None]
            position[walking] = moving + stride * (0.5 * inward + jitter)
            n_walk_steps += int(walking.sum())
        for particle in range(count):
            anchor = nearest[particle]
            direction = position[particle] - nodes[anchor]
            norm = np.linalg.norm(direction)
            tip = nodes[anchor] + twig * (direction / norm if norm > 0 else UP)
            low, high = np.minimum(box_low, tip), np.maximum(box_high, tip)
            if _boxes_overlap(low, high, obstacles):
                n_rejected += 1
                continue
            box_low, box_high = low, high
            nodes.append(tip)
            parent.append(anchor)
    tree = with_pipe_radii(TreeStructure(np.asarray(nodes), np.asarray(parent)))
    depth_levels = np.where(np.arange(tree.n_nodes) < len(trunk), 1, params.levels)
    instances, bark = _dress_levels(tree, depth_levels, params.levels, params, leaf_params, seed)
    return GrowthResult(tree, depth_levels, instances, bark, n_particles, n_rejected, n_walk_steps)


def grow_comparison(params: LSystemParams | None = None, hemisphere: Hemisphere | None = None, *,
                    obstacles: np.ndarray | None = None, seed: int = 0, leaf_params: LeafParams | None = None
                    ) -> dict[str, GrowthResult]:
    """The three trees of Figs. 5.11-5.12 from one set of parameters: combined, lsystem (pure), dla.

    DLA gets as many particles as the combined tree has twigs (5.4.3), unless
    ``dla_particles`` says otherwise.
    """
    params = params or LSystemParams()
    hemisphere = hemisphere or default_hemisphere(params)
    combined = grow_combined(params, hemisphere, obstacles=obstacles, seed=seed, leaf_params=leaf_params)
    n_dla = params.dla_particles or combined.n_segments
    return {
        "combined": combined,
        "lsystem": grow_pure_lsystem(params, hemisphere, seed=seed, leaf_params=leaf_params),
        "dla": grow_dla(params, hemisphere, n_particles=n_dla, obstacles=obstacles, seed=seed,
                        leaf_params=leaf_params),
    }
