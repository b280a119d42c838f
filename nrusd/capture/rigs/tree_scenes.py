"""Tree scenes with ground truth: a sapling swaying in a fan's wind (dissertation 2.3, 2.5.3, 4.3).

* ``tree-branches`` -- dense markers along every branch, about every 15 cm on
  the trunk, 12 cm on first-order and 8 cm on thin branches (2.3: "about 8 cm"
  on flexible branches, "about 15 cm" on the trunk), about 100 markers.
* ``tree-tips`` -- markers on branch tips of the crown periphery only, 24-70
  of them (4.3: "about 30 markers ... on branch tips throughout the crown";
  6.3.1: "about 30-70").
* ``tree-leaves`` -- the branch layout plus a few leaves with three markers
  each, at the stem, the middle and the end (2.3, 2.5.4).

The tree is :func:`~nrusd.tree.procedural.grow_procedural_tree` (or a given
:class:`TreeStructure`, e.g. from :mod:`nrusd.tree.qsm`); it sways through
:mod:`nrusd.tree.dynamics` in a :class:`~nrusd.tree.dynamics.FanWind` with the
three phases of 2.5.3: stationary, low wind, high wind. Artifacts come from
:func:`~nrusd.capture.rigs.artifacts.observe_markers` (split duplicates of
2.4.1, ghosts, jitter, gaps), plus extra occlusions of the fast-moving tips
during high wind only (2.5.3: "large gaps appear in the data for some markers
at high wind speed ... markers at branch tips").
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from nrusd.capture.model import UnlabeledFrames
from nrusd.capture.rigs.artifacts import ArtifactParams, occlusion_mask
from nrusd.capture.rigs.scene import (
    CAPTURE_RATE,
    MIN_STATIONARY_SECONDS,
    SyntheticScene,
    capture_truth_and_frames,
    frame_count,
    register_scene,
    scene_streams,
)
from nrusd.errors import ParameterError, require
from nrusd.tree.dynamics import BranchMaterial, FanWind, build_branch_modes, simulate_sway
from nrusd.tree.model import TreeStructure
from nrusd.tree.procedural import ProceduralTreeParams, grow_procedural_tree
from nrusd.tree.qsm import capture_size_tree, read_qsm

MARKER_KINDS = ("branch", "tip", "leaf")
BRANCH, TIP, LEAF = range(3)
DEFAULT_DURATION = 18.0  # s: 2 s still, 8 s low wind, 8 s high wind
MARKER_SPACING = (0.15, 0.12, 0.08)  # m by branch order: trunk, first order, thinner (2.3)
LEAF_MARKER_OFFSETS = (0.01, 0.035, 0.07)  # m from the petiole: stem, middle, end of a ~7 cm cherry leaf (2.5.4)
LEAF_FLUTTER_HZ = (3.0, 7.0)  # leaf flutter band, faster than branch sway (Vogel 1989, leaves in wind)


@dataclass(frozen=True)
class TreeScene(SyntheticScene):
    """A tree scene and its truth.

    Parameters
    ----------
    tree : TreeStructure
        The true tree at rest (fine nodes, metres).
    marker_node : (M,) int64
        Tree node each marker sits on (a leaf marker: the twig node its leaf hangs from).
    marker_kind : (M,) int64
        Index into ``MARKER_KINDS``: branch, tip or leaf.
    marker_parent : (M,) int64
        True parent marker of each marker in the marker skeleton (the nearest
        marker towards the root; a leaf's middle and end hang from its stem
        and middle), -1 for the root marker and for markers with none.
    marker_branch : (M,) int64
        Chain of ``tree.branches()`` the marker's node lies on.
    wind : FanWind
        The wind field used (callable ``wind(t, points)``).
    wind_velocity : (F, 3) float64
        Free wind at the crown centre per frame, m/s.
    phase : (F,) int64
        Motion phase per frame: 0 stationary, 1 low wind, 2 high wind.
    fan_position : (3,) float64
        Where the fan stands, metres; it blows towards the crown centre.
    node_positions : (F, N, 3) float64
        True motion of every tree node.
    """

    tree: TreeStructure
    marker_node: np.ndarray
    marker_kind: np.ndarray
    marker_parent: np.ndarray
    marker_branch: np.ndarray
    wind: FanWind
    wind_velocity: np.ndarray
    phase: np.ndarray
    fan_position: np.ndarray
    node_positions: np.ndarray

    def __post_init__(self) -> None:
        super().__post_init__()
        n_markers = self.truth.n_markers
        for name in ("marker_node", "marker_kind", "marker_parent", "marker_branch"):
            require(np.shape(getattr(self, name)) == (n_markers,), ParameterError,
                    f"scene {self.name}: {name} must be ({n_markers},)")
        require(np.shape(self.wind_velocity) == (self.n_frames, 3) and np.shape(self.phase) == (self.n_frames,),
                ParameterError, f"scene {self.name}: wind_velocity must be (F, 3) and phase (F,)")

    @property
    def wind_direction(self) -> np.ndarray:
        """(3,) unit direction the fan blows towards (the dominant wind direction, 4.3)."""
        return np.asarray(self.wind.direction)


def _n_children(tree: TreeStructure) -> np.ndarray:
    """(N,) int64 number of children of every node; 0 marks a branch tip."""
    return np.bincount(tree.parent[1:], minlength=tree.n_nodes)


def _chain_orders(tree: TreeStructure) -> tuple[list[np.ndarray], np.ndarray]:
    """Chains of ``tree.branches()`` and the branch order of each (0 = trunk)."""
    chains = tree.branches()
    order_of_node = np.zeros(tree.n_nodes, np.int64)
    orders = np.zeros(len(chains), np.int64)
    for index, chain in enumerate(chains):
        orders[index] = 0 if index == 0 else order_of_node[chain[0]] + 1
        order_of_node[chain[1:]] = orders[index]
    return chains, orders


def branch_of_node(tree: TreeStructure) -> np.ndarray:
    """(N,) int64 chain index (``tree.branches()`` order) of every node; the root is on chain 0."""
    owner = np.zeros(tree.n_nodes, np.int64)
    for index, chain in enumerate(tree.branches()):
        owner[chain[1:]] = index
    return owner


def place_branch_markers(tree: TreeStructure, spacing: tuple[float, float, float] = MARKER_SPACING) -> np.ndarray:
    """Nodes carrying a marker every ``spacing[order]`` metres along each branch (2.3), root included.

    Returns
    -------
    (M,) int64 node indices, the root first; every chain's tip carries one.
    """
    chains, orders = _chain_orders(tree)
    chosen = [0]
    for chain, order in zip(chains, orders):
        step = spacing[min(order, len(spacing) - 1)]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tree.nodes[chain], axis=0), axis=1))])
        targets = np.arange(step, arc[-1] - step / 2, step)
        picks = np.searchsorted(arc, targets).tolist() + [len(chain) - 1]
        chosen.extend(chain[picks].tolist())
    return np.array(list(dict.fromkeys(chosen)), dtype=np.int64)


def place_tip_markers(tree: TreeStructure, n_tips: int) -> np.ndarray:
    """``n_tips`` branch tips spread evenly over the crown periphery (4.3), by farthest-point sampling.

    Tips are the nodes with no children; the first pick is the tip farthest
    from the crown's centre, each next one the tip farthest from all picked.
    """
    tips = np.flatnonzero(_n_children(tree) == 0)
    require(len(tips) >= n_tips, ParameterError, f"the tree has {len(tips)} tips, fewer than n_tips = {n_tips}")
    points = tree.nodes[tips]
    centre = points.mean(axis=0)
    picked = [int(np.argmax(np.linalg.norm(points - centre, axis=1)))]
    distance = np.linalg.norm(points - points[picked[0]], axis=1)
    for _ in range(n_tips - 1):
        picked.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(points - points[picked[-1]], axis=1))
    return tips[np.sort(picked)]


def induced_marker_parent(tree: TreeStructure, marker_node: np.ndarray) -> np.ndarray:
    """(M,) int64 parent marker of each marker: the nearest marked node towards the root, -1 if none."""
    marker_of_node = {int(node): index for index, node in enumerate(marker_node)}
    parent = np.full(len(marker_node), -1, np.int64)
    for index, node in enumerate(marker_node):
        walker = tree.parent[node]
        while walker >= 0 and int(walker) not in marker_of_node:
            walker = tree.parent[walker]
        parent[index] = marker_of_node[int(walker)] if walker >= 0 else -1
    return parent


def _leaf_paths(tree: TreeStructure, node_positions: np.ndarray, twigs: np.ndarray, wind: FanWind,
                rate: float, rng: np.random.Generator) -> np.ndarray:
    """(F, 3 L, 3) stem, middle and end marker paths of a leaf hanging from each twig node.

    Each leaf points away from its twig at a fixed angle in the twig's moving
    frame and flutters about the twig axis with an amplitude that grows with
    the wind speed (2.5.4: the leaf deforms "along motion curves applied at the
    end, at the middle, and near the stem").
    """
    n_frames = len(node_positions)
    times = np.arange(n_frames) / rate
    speed = wind.mean_speed(times)
    top_speed = max(max(wind.phase_speeds), 1e-9)
    paths = np.empty((n_frames, 3 * len(twigs), 3))
    offsets = np.asarray(LEAF_MARKER_OFFSETS)
    for leaf, node in enumerate(twigs):
        axis = node_positions[:, node] - node_positions[:, tree.parent[node]]
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        side = np.cross(axis, [0.0, 1.0, 0.0]) + 1e-6
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        down = np.cross(side, axis)
        azimuth = rng.uniform(0, 2 * np.pi)
        flutter = 0.6 * speed / top_speed * np.sin(2 * np.pi * rng.uniform(*LEAF_FLUTTER_HZ) * times + rng.uniform(0, 6.3))
        angle = azimuth + flutter
        # the blade leaves the twig at 45 degrees forward of its radial direction
        blade = (np.cos(angle)[:, None] * side + np.sin(angle)[:, None] * down + axis) / np.sqrt(2)
        paths[:, 3 * leaf : 3 * leaf + 3] = node_positions[:, node, None] + offsets[None, :, None] * blade[:, None]
    return paths


def make_tree_scene(
    name: str,
    seed: int,
    *,
    layout: str,
    duration: float | None,
    artifacts: ArtifactParams,
    tree: TreeStructure | None = None,
    qsm: str | None = None,
    tree_params: ProceduralTreeParams | None = None,
    material: BranchMaterial | None = None,
    n_tips: int = 30,
    n_leaves: int = 0,
    low_speed: float = 1.5,
    high_speed: float = 4.0,
    fan_distance: float = 1.5,
    tip_gap_gain: float = 4.0,
) -> TreeScene:
    """Build a tree scene: tree, markers, sway in the fan's wind, artifacts.

    Parameters
    ----------
    layout : "branches" or "tips"
    tree : TreeStructure, optional
        The true tree (metres, Y up, root at the trunk base); default a procedural sapling.
    qsm : str, optional
        Path of a quantitative structure model (.mat TreeQSM, .csv SimpleForest)
        to use instead, scaled to 2.2 m (:func:`nrusd.tree.qsm.capture_size_tree`).
    n_tips : int
        Tip markers for the "tips" layout, 24-70 (4.3, 6.3.1).
    n_leaves : int
        Leaves with three markers each (2.3).
    low_speed, high_speed : float
        Fan wind speeds in m/s of the low and high wind phases (2.5.3).
    fan_distance : float
        Metres from the fan to the crown centre.
    tip_gap_gain : float
        Extra gap rate, in units of ``artifacts.gap_rate``, of the fastest marker
        during high wind; others scale with the square of their sway amplitude.
    """
    require(layout in ("branches", "tips"), ParameterError, f"layout must be 'branches' or 'tips', got {layout!r}")
    require(layout == "branches" or 24 <= n_tips <= 70, ParameterError, f"n_tips must be in [24, 70] (4.3), got {n_tips}")
    require(0 <= n_leaves <= 20, ParameterError, f"n_leaves must be in [0, 20], got {n_leaves}")
    require(0 <= low_speed <= high_speed <= 15, ParameterError,
            f"need 0 <= low_speed <= high_speed <= 15 m/s, got {low_speed}, {high_speed}")
    require(fan_distance > 0 and tip_gap_gain >= 0, ParameterError, "fan_distance must be > 0 and tip_gap_gain >= 0")
    duration = DEFAULT_DURATION if duration is None else float(duration)
    still = max(MIN_STATIONARY_SECONDS + 0.5, round(0.1 * duration, 2))
    n_frames = frame_count(duration, still, CAPTURE_RATE)
    motion_rng, artifact_rng = scene_streams(seed)
    require(tree is None or qsm is None, ParameterError, "give a tree or a qsm file, not both")
    if qsm is not None:
        tree = capture_size_tree(read_qsm(qsm))
    if tree is None:
        if tree_params is None and layout == "tips":
            # a bushier sapling, so that the periphery has enough tips to choose from
            tree_params = ProceduralTreeParams(n_laterals=9, n_sub_laterals=5 if n_tips <= 40 else 8)
        tree = grow_procedural_tree(tree_params, seed=int(motion_rng.integers(2**31)))
    crown = tree.nodes[tree.nodes[:, 1] > 0.3 * tree.nodes[:, 1].max()]
    centre = crown.mean(axis=0)
    azimuth = motion_rng.uniform(0, 2 * np.pi)
    direction = np.array([np.cos(azimuth), 0.0, np.sin(azimuth)])
    fan_position = centre - fan_distance * direction
    windy = (duration - still) / 2
    wind = FanWind(direction=tuple(direction), phase_durations=(still, windy, windy),
                   phase_speeds=(0.0, low_speed, high_speed), seed=int(motion_rng.integers(2**31)))
    modes = build_branch_modes(tree, material, CAPTURE_RATE)
    sway = simulate_sway(modes, wind, n_frames, CAPTURE_RATE, wind_direction=direction)
    times = np.arange(n_frames) / CAPTURE_RATE

    n_children = _n_children(tree)
    if layout == "branches":
        marker_node = place_branch_markers(tree)
        kind = np.where(n_children[marker_node] == 0, TIP, BRANCH)
    else:
        marker_node = place_tip_markers(tree, n_tips)
        kind = np.full(len(marker_node), TIP)
    parent = induced_marker_parent(tree, marker_node)
    positions = sway.positions[:, marker_node]
    names = [f"{MARKER_KINDS[k]}{index:03d}" for index, k in enumerate(kind)]
    if n_leaves:
        tips = np.flatnonzero(n_children == 0)
        twigs = np.sort(motion_rng.choice(tips, size=min(n_leaves, len(tips)), replace=False))
        leaf_positions = _leaf_paths(tree, sway.positions, twigs, wind, CAPTURE_RATE, motion_rng)
        first = len(marker_node)
        marker_at = {int(node): index for index, node in enumerate(marker_node)}
        for leaf, node in enumerate(twigs):
            # a leaf's stem hangs from the marker on its twig node, else from the nearest one towards the root
            stem_parent = marker_at.get(int(node), induced_marker_parent(tree, np.append(marker_node, node))[-1])
            base = first + 3 * leaf
            parent = np.append(parent, [stem_parent, base, base + 1])
            names += [f"leaf{leaf:02d}_{part}" for part in ("stem", "mid", "end")]
        marker_node = np.concatenate([marker_node, np.repeat(twigs, 3)])
        kind = np.concatenate([kind, np.full(3 * len(twigs), LEAF)])
        positions = np.concatenate([positions, leaf_positions], axis=1)
    stationary_frames = int(round(still * CAPTURE_RATE))
    truth, frames = capture_truth_and_frames(name, seed, positions, tuple(names), artifacts, artifact_rng,
                                             stationary_frames=stationary_frames)
    phase = wind.phase_of(times).astype(np.int64)
    frames = _occlude_tips_in_high_wind(frames, positions, phase == 2, tip_gap_gain, artifacts, artifact_rng)
    return TreeScene(
        name=name, seed=seed, frames=frames, truth=truth, stationary_frames=stationary_frames,
        tree=tree, marker_node=marker_node, marker_kind=kind.astype(np.int64), marker_parent=parent,
        marker_branch=branch_of_node(tree)[marker_node], wind=wind,
        wind_velocity=np.stack([wind(t, centre[None])[0] for t in times]), phase=phase,
        fan_position=fan_position, node_positions=sway.positions,
    )


def _occlude_tips_in_high_wind(frames: UnlabeledFrames, positions: np.ndarray, is_high: np.ndarray,
                               gain: float, artifacts: ArtifactParams, rng: np.random.Generator) -> UnlabeledFrames:
    """Drop extra samples of fast-swaying markers during high wind (2.5.3), with their split duplicates."""
    high = np.flatnonzero(is_high)
    if gain == 0 or artifacts.gap_rate == 0 or len(high) == 0:
        return frames
    amplitude = np.nanstd(positions[high], axis=0).sum(axis=1)
    weight = gain * (amplitude / max(amplitude.max(), 1e-12)) ** 2
    hidden = np.zeros((frames.n_frames, positions.shape[1]), bool)
    hidden[high[0] : high[-1] + 1] = occlusion_mask(len(high), positions.shape[1], frames.rate, artifacts, rng,
                                                    occlusion_weight=weight)
    labels = frames.labels
    point_frame = frames.frame_of_point()
    drop = (labels >= 0) & hidden[point_frame, np.maximum(labels, 0)]
    keep = ~drop
    counts = np.bincount(point_frame[keep], minlength=frames.n_frames)
    return dataclasses.replace(frames, positions=frames.positions[keep], labels=labels[keep],
                               frame_offsets=np.concatenate([[0], np.cumsum(counts)]))


def _factory(name: str, layout: str, summary: str, **fixed):
    def factory(seed: int, *, duration: float | None = None, artifacts: ArtifactParams | None = None, **params):
        return make_tree_scene(name, seed, layout=layout, duration=duration,
                               artifacts=ArtifactParams() if artifacts is None else artifacts, **{**fixed, **params})
    factory.__name__ = f"make_{name.replace('-', '_')}"
    factory.__doc__ = f"{summary}\n\nParameters as :func:`make_tree_scene`."
    return factory


register_scene("tree-branches", _factory(
    "tree-branches", "branches", "A sapling in fan wind, ~100 markers every 8-15 cm along its branches (2.3, 2.5.3)."))
register_scene("tree-tips", _factory(
    "tree-tips", "tips", "A sapling in fan wind, n_tips (24-70, default 30) markers on crown-periphery tips (4.3)."))
register_scene("tree-leaves", _factory(
    "tree-leaves", "branches", "tree-branches plus 4 leaves with 3 markers each: stem, middle, end (2.3, 2.5.4).", n_leaves=4))
