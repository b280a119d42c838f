"""Procedural ground-truth trees for the synthetic tree rigs (dissertation 2.3, 4.3).

The dissertation captured a 2 m cherry sapling (2.3) and indoor trees under
2.5 m (4.3). :func:`grow_procedural_tree` builds a sapling of that size as a
:class:`TreeStructure` sampled finely along every branch (``node_spacing``), so
that marker layouts can pick nodes every 8-15 cm and the branch dynamics have
enough joints to bend.

Shape: a slightly leaning trunk; lateral branches from ``first_branch`` of the
height upwards at golden-angle azimuths, each level shorter by ``length_ratio``
and bent upwards (phototropism) or downwards (weight) as it grows; radii
follow the pipe model from the tips down.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nrusd.errors import ParameterError, require
from nrusd.tree.model import TreeStructure, check_fields
from nrusd.tree.pipe import PipeParams, pipe_radii

GOLDEN_ANGLE = np.pi * (3 - np.sqrt(5))  # 137.5 deg: phyllotaxis spacing of successive laterals


@dataclass(frozen=True)
class ProceduralTreeParams:
    """Shape of a procedural sapling."""

    height: float = field(default=2.2, metadata={"help": "trunk height in metres"})  # 2.3: 2 m sapling; 4.3: < 2.5 m
    first_branch: float = field(default=0.3, metadata={"help": "height of the lowest lateral, share of the trunk"})
    n_laterals: int = field(default=7, metadata={"help": "laterals on the trunk"})
    n_sub_laterals: int = field(default=3, metadata={"help": "laterals on each first-order branch"})
    n_levels: int = field(default=2, metadata={"help": "branch orders below the trunk (1-3)"})
    length_ratio: float = field(default=0.55, metadata={"help": "lateral length / length of the parent above the junction"})
    branch_angle: float = field(default=50.0, metadata={"help": "mean angle of a lateral from its parent, degrees"})
    angle_jitter: float = field(default=12.0, metadata={"help": "random spread of the branch angle, degrees"})
    upward_bend: float = field(default=0.6, metadata={"help": "turn of a lateral towards vertical per metre, rad/m"})
    node_spacing: float = field(default=0.04, metadata={"help": "distance between nodes along a branch, metres"})
    tip_radius: float = field(default=0.002, metadata={"help": "radius of every tip, metres (pipe model)"})

    def __post_init__(self) -> None:
        check_fields(self, {
            "height": 0 < self.height,
            "first_branch": 0 <= self.first_branch < 1,
            "n_laterals": self.n_laterals >= 0,
            "n_sub_laterals": self.n_sub_laterals >= 0,
            "n_levels": 0 <= self.n_levels <= 3,
            "length_ratio": 0 < self.length_ratio <= 1,
            "branch_angle": 0 <= self.branch_angle < 180,
            "angle_jitter": self.angle_jitter >= 0,
            "node_spacing": 0 < self.node_spacing < self.height,
            "tip_radius": self.tip_radius > 0,
        })


def _perpendicular(direction: np.ndarray, azimuth: float) -> np.ndarray:
    """Unit vector perpendicular to ``direction`` at ``azimuth`` around it."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = np.cross(direction, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(direction, e1)
    return np.cos(azimuth) * e1 + np.sin(azimuth) * e2


def grow_procedural_tree(params: ProceduralTreeParams | None = None, seed: int = 0) -> TreeStructure:
    """A sapling as a finely sampled :class:`TreeStructure` (node 0 = trunk base at the origin).

    Parameters
    ----------
    params : ProceduralTreeParams
    seed : int
        Same seed, same tree.

    Returns
    -------
    TreeStructure
        Nodes every ``node_spacing`` metres along each branch, Y up; radius by
        the pipe model with ``tip_radius`` at the tips.
    """
    params = params or ProceduralTreeParams()
    rng = np.random.default_rng(seed)
    nodes = [np.zeros(3)]
    parent = [-1]
    up = np.array([0.0, 1.0, 0.0])

    def grow(base: int, direction: np.ndarray, length: float, level: int, bend: float) -> None:
        n_steps = max(2, int(round(length / params.node_spacing)))
        step = length / n_steps
        chain = [base]
        heading = direction / np.linalg.norm(direction)
        for _ in range(n_steps):
            # bend towards vertical a little per step; a small wobble keeps branches from being straight lines
            heading = heading + bend * step * (up - np.dot(up, heading) * heading) + rng.normal(0, 0.04, 3) * np.sqrt(step)
            heading /= np.linalg.norm(heading)
            nodes.append(nodes[chain[-1]] + step * heading)
            parent.append(chain[-1])
            chain.append(len(nodes) - 1)
        if level >= params.n_levels:
            return
        n_children = params.n_laterals if level == 0 else params.n_sub_laterals
        if n_children == 0:
            return
        lo = params.first_branch if level == 0 else 0.2
        spots = np.sort(rng.uniform(lo, 0.92, n_children)) if level else np.linspace(lo, 0.88, n_children)
        azimuth0 = rng.uniform(0, 2 * np.pi)
        for index, spot in enumerate(spots):
            junction = chain[max(1, int(round(spot * n_steps)))]
            parent_heading = nodes[junction] - nodes[parent[junction]]
            parent_heading /= np.linalg.norm(parent_heading)
            angle = np.radians(params.branch_angle + rng.normal(0, params.angle_jitter))
            side = _perpendicular(parent_heading, azimuth0 + index * GOLDEN_ANGLE)
            child_direction = np.cos(angle) * parent_heading + np.sin(angle) * side
            child_length = params.length_ratio * length * (1 - spot) * rng.uniform(0.8, 1.2) + 2 * params.node_spacing
            grow(junction, child_direction, child_length, level + 1, params.upward_bend * 0.5)

    lean = np.array([rng.normal(0, 0.03), 1.0, rng.normal(0, 0.03)])
    grow(0, lean, params.height, 0, 0.0)
    tree = TreeStructure(nodes=np.array(nodes), parent=np.array(parent))
    return TreeStructure(nodes=tree.nodes, parent=tree.parent, radius=pipe_radii(tree, PipeParams(tip_radius=params.tip_radius)))


def scale_tree(tree: TreeStructure, height: float, base_radius: float | None = None) -> TreeStructure:
    """``tree`` scaled about its root so that its height (Y extent above the root) is ``height`` metres.

    Radii scale with the lengths, or so that the root's radius is
    ``base_radius`` metres when given (trees of one height differ in girth).
    """
    require(height > 0, ParameterError, f"height must be positive, got {height}")
    extent = float(tree.nodes[:, 1].max() - tree.nodes[0, 1])
    require(extent > 0, ParameterError, "tree has no height to scale")
    factor = height / extent
    radius_factor = factor
    if base_radius is not None:
        require(base_radius > 0 and tree.radius[0] > 0, ParameterError,
                f"base_radius must be positive and the tree must have a root radius, got {base_radius}")
        radius_factor = base_radius / tree.radius[0]
    return TreeStructure(nodes=(tree.nodes - tree.nodes[0]) * factor, parent=tree.parent,
                         radius=tree.radius * radius_factor)
