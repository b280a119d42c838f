"""Leaves, flowers and fruits as instanced prototypes along a tree's branches (4.6, 5.3.4, 5.4.2).

4.6: "We use predefined leaf shapes, growth patterns, densities, and sizes.
... a parameter called the leaf starting point ... proportional to a branch
length": with 0.3, leaves start 0.3 x the branch length from the branch's
base. A branch here is a chain of :meth:`TreeStructure.branches`, from its
junction with the parent to its tip.

Prototypes are small meshes in a leaf frame: the blade runs along +X from
the petiole at the origin (length 1), its width along Z, its upper side
facing +Y. An instance is a position, an orientation quaternion and a scale,
the form ``UsdGeom.PointInstancer`` takes; :func:`bake_instances` turns them
into plain mesh geometry for the fallback.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from nrusd.errors import ParameterError, require
from nrusd.tree.model import TreeStructure, check_fields

UP = np.array([0.0, 1.0, 0.0])
LEAF_GREEN = (0.25, 0.55, 0.18)
BARK_BROWN = (0.33, 0.22, 0.13)  # display colour of branches
# half-width of the blade along its length x in [0, 1] (5.4.2 names needle- and heart-shaped leaves)
_BLADE_PROFILES = {
    "ovate": lambda x: 0.32 * np.sin(np.pi * x) ** 0.8,
    "needle": lambda x: 0.03 * (1.0 - x) + 0.005,
    "heart": lambda x: 0.42 * np.sin(np.pi * x) ** 0.5 * (1.0 - 0.6 * x),
}
LEAF_SHAPES = tuple(_BLADE_PROFILES)
GOLDEN_ANGLE = np.pi * (3 - np.sqrt(5))  # 137.5 degrees between successive alternate leaves
# 4.6 growth patterns (phyllotaxis): leaves per site and the roll from one site to the next;
# scattered sites are random along the branch, the others evenly spaced
LEAF_PATTERNS = {
    "scattered": (1, None),
    "alternate": (1, GOLDEN_ANGLE),  # one leaf per site, spiralling
    "opposite": (2, np.pi / 2),  # pairs, each pair crossing the one before (decussate)
    "whorled": (3, np.pi / 3),  # three per site, whorls alternating
}
ORNAMENT_SHAPES = ("flower", "fruit")


@dataclass(frozen=True)
class LeafMesh:
    """One prototype: a small mesh in the leaf frame plus its display colour.

    Parameters
    ----------
    name : str
        Prim name of the prototype (a valid USD identifier).
    points : (V, 3) float64
        Vertices; the blade spans x in [0, 1].
    face_vertex_counts : (Q,) int32
    face_vertex_indices : (sum counts,) int32
    colour : (3,) float
        Linear RGB display colour in [0, 1].
    """

    name: str
    points: np.ndarray
    face_vertex_counts: np.ndarray
    face_vertex_indices: np.ndarray
    colour: tuple[float, float, float]


def _blade(profile, n_sections: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Blade with a raised midrib: (left, mid, right) vertices per section, two quads per gap."""
    x = np.linspace(0.0, 1.0, n_sections + 1)
    half = profile(x)
    fold = 0.08 * half  # the midrib stands a little above the edges, so the blade is not flat
    left = np.column_stack([x, np.zeros_like(x), -half])
    mid = np.column_stack([x, fold, np.zeros_like(x)])
    right = np.column_stack([x, np.zeros_like(x), half])
    points = np.stack([left, mid, right], axis=1).reshape(-1, 3)
    section = np.arange(n_sections)[:, None] * 3
    # counter-clockwise seen from +Y, so the face normals point up
    quads = np.concatenate([
        np.stack([section, section + 1, section + 4, section + 3], axis=-1),
        np.stack([section + 1, section + 2, section + 5, section + 4], axis=-1),
    ], axis=1).reshape(-1, 4)
    return points, np.full(len(quads), 4, np.int32), quads.reshape(-1).astype(np.int32)


def _flower(n_petals: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A star of ``n_petals`` around the origin in the XZ plane (a fan of triangles)."""
    angles = np.linspace(0, 2 * np.pi, 2 * n_petals, endpoint=False)
    radius = np.where(np.arange(2 * n_petals) % 2 == 0, 0.5, 0.18)
    rim = np.column_stack([radius * np.cos(angles), np.zeros_like(angles), -radius * np.sin(angles)])
    points = np.concatenate([[[0.0, 0.05, 0.0]], rim])
    k = np.arange(2 * n_petals)
    triangles = np.stack([np.zeros_like(k), 1 + k, 1 + (k + 1) % (2 * n_petals)], axis=-1)
    return points, np.full(len(triangles), 3, np.int32), triangles.reshape(-1).astype(np.int32)


def _fruit(n_around: int = 8, n_rings: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed sphere of diameter 1 hanging below the origin (UV sphere, poles shared)."""
    theta = np.linspace(0, np.pi, n_rings + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    ring = np.stack([
        0.5 * np.sin(theta)[:, None] * np.cos(phi)[None, :],
        -0.5 + 0.5 * np.cos(theta)[:, None] * np.ones_like(phi)[None, :],
        0.5 * np.sin(theta)[:, None] * np.sin(phi)[None, :],
    ], axis=-1).reshape(-1, 3)
    points = np.concatenate([[[0.0, 0.0, 0.0]], ring, [[0.0, -1.0, 0.0]]])
    bottom = len(points) - 1
    j = np.arange(n_around)
    nxt = (j + 1) % n_around
    faces, counts = [], []
    for a, b in zip(1 + j, 1 + nxt):
        faces.append([0, b, a]); counts.append(3)
    for r in range(n_rings - 2):
        top, low = 1 + r * n_around, 1 + (r + 1) * n_around
        for a, b in zip(j, nxt):
            faces.append([top + a, top + b, low + b, low + a]); counts.append(4)
    last = 1 + (n_rings - 2) * n_around
    for a, b in zip(last + j, last + nxt):
        faces.append([a, b, bottom]); counts.append(3)
    return points, np.array(counts, np.int32), np.concatenate(faces).astype(np.int32)


def make_leaf_mesh(shape: str, colour=LEAF_GREEN, name: str | None = None) -> LeafMesh:
    """A prototype mesh: a leaf blade (ovate, needle, heart), a flower or a fruit, unit size."""
    if shape in _BLADE_PROFILES:
        geometry = _blade(_BLADE_PROFILES[shape])
    elif shape == "flower":
        geometry = _flower()
    elif shape == "fruit":
        geometry = _fruit()
    else:
        raise ParameterError(f"leaf_shape = {shape!r}: choose one of {', '.join(LEAF_SHAPES + ORNAMENT_SHAPES)}")
    points, counts, indices = geometry
    return LeafMesh(name or shape, points, counts, indices, tuple(float(c) for c in colour))


@dataclass(frozen=True)
class LeafParams:
    """Leaves on a tree (4.6)."""

    leaf_shape: str = field(default="ovate", metadata={  # 4.6: predefined leaf shapes
        "help": f"prototype leaf: {', '.join(LEAF_SHAPES)}"})
    leaf_pattern: str = field(default="scattered", metadata={  # 4.6: predefined growth patterns
        "help": f"how leaves sit along a branch: {', '.join(LEAF_PATTERNS)}"})
    leaf_density: float = field(default=40.0, metadata={  # 4.6: leaf density; about one leaf per 2.5 cm of twig
        "help": "leaves per metre of branch beyond the leaf starting point"})
    leaf_size: float = field(default=0.05, metadata={  # 4.6: leaf size; 5 cm blades on a 2 m sapling
        "help": "blade length in metres"})
    leaf_start: float = field(default=0.3, metadata={  # 4.6: the leaf starting point, e.g. 0.3
        "help": "leaf starting point: leaves start this share of a branch's length from its base"})
    leaf_angle: float = field(default=45.0, metadata={  # petiole angle between leaf and twig
        "help": "angle between a leaf and its branch in degrees"})
    twig_radius: float = field(default=0.008, metadata={  # leaves grow on twigs, not on the trunk
        "help": "metres: no leaves where the branch is thicker than this (0 = everywhere)"})

    def __post_init__(self) -> None:
        require(self.leaf_shape in LEAF_SHAPES, ParameterError,
                f"leaf_shape = {self.leaf_shape!r}: choose one of {', '.join(LEAF_SHAPES)}")
        require(self.leaf_pattern in LEAF_PATTERNS, ParameterError,
                f"leaf_pattern = {self.leaf_pattern!r}: choose one of {', '.join(LEAF_PATTERNS)}")
        check_fields(self, {
            "leaf_density": self.leaf_density >= 0 and np.isfinite(self.leaf_density),
            "leaf_size": self.leaf_size > 0 and np.isfinite(self.leaf_size),
            "leaf_start": 0 <= self.leaf_start < 1,
            "leaf_angle": 0 <= self.leaf_angle <= 90,
            "twig_radius": self.twig_radius >= 0,
        })


@dataclass(frozen=True)
class Instances:
    """Prototype instances in the form of ``UsdGeom.PointInstancer``.

    Parameters
    ----------
    prototypes : tuple of LeafMesh
    proto_indices : (L,) int32
    positions : (L, 3) float64
        Attachment points in metres.
    orientations : (L, 4) float64
        Unit quaternions ``(x, y, z, w)`` (scalar last, as scipy writes them)
        turning the leaf frame into the world.
    scales : (L, 3) float64
    node : (L,) int64
        Tree node ending (towards the tip) the segment each instance sits on;
        its growth level styles the instance.
    """

    prototypes: tuple[LeafMesh, ...]
    proto_indices: np.ndarray
    positions: np.ndarray
    orientations: np.ndarray
    scales: np.ndarray
    node: np.ndarray

    @property
    def n_instances(self) -> int:
        return len(self.positions)


def _leaf_frames(tangent: np.ndarray, angle: float, roll: np.ndarray) -> np.ndarray:
    """(L, 3, 3) leaf-to-world rotations: blade ``angle`` off the branch at ``roll`` (rad) around it, upper side up."""
    helper = np.where(np.abs(tangent[:, 1:2]) < 0.9, UP, np.array([1.0, 0.0, 0.0]))
    first = np.cross(tangent, helper)
    first /= np.linalg.norm(first, axis=1, keepdims=True)
    second = np.cross(tangent, first)
    outward = np.cos(roll)[:, None] * first + np.sin(roll)[:, None] * second
    blade = np.cos(angle) * tangent + np.sin(angle) * outward
    upper = UP - (blade @ UP)[:, None] * blade
    degenerate = np.linalg.norm(upper, axis=1) < 1e-6
    upper[degenerate] = outward[degenerate]
    upper /= np.linalg.norm(upper, axis=1, keepdims=True)
    across = np.cross(blade, upper)
    return np.stack([blade, upper, across], axis=-1)


def sample_along_branches(
    tree: TreeStructure, per_metre: float, start: float, rng: np.random.Generator, *, group: int = 1,
    regular: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points on every chain beyond ``start`` x its length, ``per_metre`` of chain on average.

    Points come in sites of ``group`` points at one place; sites are random
    along the chain, or evenly spaced with ``regular``.

    Returns
    -------
    positions (L, 3), tangents (L, 3) unit, node (L,) the node ending the segment (towards the tip),
    radius (L,) interpolated, site (L,) index of the point's site along its chain, member (L,) index within the site.
    """
    empty = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64),
             np.zeros(0, np.int64))
    chains = [c for c in tree.branches() if len(c) >= 2]
    if not chains or per_metre == 0:
        return empty
    base = np.concatenate([c[:-1] for c in chains])
    tip = np.concatenate([c[1:] for c in chains])
    chain_of_segment = np.repeat(np.arange(len(chains)), [len(c) - 1 for c in chains])
    length = np.linalg.norm(tree.nodes[tip] - tree.nodes[base], axis=1)
    arc_end = np.cumsum(length)  # global arc length, chain after chain
    chain_end = arc_end[np.cumsum([len(c) - 1 for c in chains]) - 1]
    chain_length = np.diff(np.concatenate([[0.0], chain_end]))
    chain_start = chain_end - chain_length
    n_sites = np.round(per_metre * (1 - start) * chain_length / group).astype(np.int64)
    chain_of_site = np.repeat(np.arange(len(chains)), n_sites)
    first_site = np.concatenate([[0], np.cumsum(n_sites)[:-1]])
    site = np.arange(len(chain_of_site)) - first_site[chain_of_site]
    along = (site + 0.5) / np.maximum(n_sites[chain_of_site], 1) if regular else rng.uniform(size=len(site))
    arc = chain_start[chain_of_site] + chain_length[chain_of_site] * (start + (1 - start) * along)
    segment = np.minimum(np.searchsorted(arc_end, arc, side="left"), len(base) - 1)
    # clamp into the site's own chain (a site at the exact chain end)
    segment = np.where(chain_of_segment[segment] == chain_of_site, segment, segment - 1)
    keep = length[segment] > 0
    segment, arc, site = segment[keep], arc[keep], site[keep]
    fraction = np.clip(1 - (arc_end[segment] - arc) / length[segment], 0, 1)
    a, b = tree.nodes[base[segment]], tree.nodes[tip[segment]]
    positions = a + fraction[:, None] * (b - a)
    tangents = (b - a) / length[segment][:, None]
    radius = tree.radius[base[segment]] * (1 - fraction) + tree.radius[tip[segment]] * fraction
    member = np.tile(np.arange(group), len(segment))
    repeat = lambda values: np.repeat(values, group, axis=0)  # noqa: E731
    return repeat(positions), repeat(tangents), repeat(tip[segment]), repeat(radius), repeat(site), member


def place_leaves(
    tree: TreeStructure,
    params: LeafParams | None = None,
    *,
    seed: int = 0,
    prototypes: tuple[LeafMesh, ...] | None = None,
    prototype_of_node: np.ndarray | None = None,
    size_of_node: np.ndarray | None = None,
) -> Instances:
    """Leaves along every branch beyond the leaf starting point (4.6), deterministic by ``seed``.

    Parameters
    ----------
    tree : TreeStructure
        With radii (e.g. :func:`nrusd.tree.pipe.pipe_radii`) for ``twig_radius`` to apply.
    params : LeafParams
    prototypes : tuple of LeafMesh, optional
        Default: one ``params.leaf_shape`` prototype.
    prototype_of_node, size_of_node : (N,) int / float, optional
        Per-node prototype index and blade length in metres (growth levels, 5.3.4);
        default prototype 0 and ``params.leaf_size``.
    """
    params = params or LeafParams()
    rng = np.random.default_rng(seed)
    prototypes = prototypes or (make_leaf_mesh(params.leaf_shape),)
    group, site_turn = LEAF_PATTERNS[params.leaf_pattern]
    positions, tangents, node, radius, site, member = sample_along_branches(
        tree, params.leaf_density, params.leaf_start, rng, group=group, regular=site_turn is not None)
    if site_turn is None:
        roll = rng.uniform(0, 2 * np.pi, size=len(node))
    else:
        roll = site * site_turn + member * 2 * np.pi / group
    if params.twig_radius > 0 and np.any(tree.radius > 0):
        on_twig = radius <= params.twig_radius
        positions, tangents, node, roll = positions[on_twig], tangents[on_twig], node[on_twig], roll[on_twig]
    frames = _leaf_frames(tangents, np.radians(params.leaf_angle), roll)
    orientations = Rotation.from_matrix(frames).as_quat() if len(frames) else np.zeros((0, 4))
    proto = np.zeros(len(node), np.int32) if prototype_of_node is None else np.asarray(prototype_of_node)[node]
    size = np.full(len(node), params.leaf_size) if size_of_node is None else np.asarray(size_of_node)[node]
    # a little natural spread of leaf size, +-15 %
    size = size * rng.uniform(0.85, 1.15, size=len(node))
    return Instances(
        prototypes=tuple(prototypes),
        proto_indices=proto.astype(np.int32),
        positions=positions,
        orientations=orientations,
        scales=np.repeat(size[:, None], 3, axis=1),
        node=node.astype(np.int64),
    )


def bake_instances(instances: Instances) -> list[tuple[LeafMesh, np.ndarray, np.ndarray, np.ndarray]]:
    """Plain mesh geometry per prototype: (prototype, points (V, 3), counts, indices) with instances applied."""
    baked = []
    rotation = Rotation.from_quat(instances.orientations) if instances.n_instances else None
    for index, proto in enumerate(instances.prototypes):
        chosen = np.flatnonzero(instances.proto_indices == index)
        if len(chosen) == 0:
            continue
        local = proto.points[None, :, :] * instances.scales[chosen][:, None, :]
        matrices = rotation[chosen].as_matrix()
        points = np.einsum("lij,lvj->lvi", matrices, local) + instances.positions[chosen][:, None, :]
        offsets = (np.arange(len(chosen)) * len(proto.points))[:, None]
        indices = (proto.face_vertex_indices[None, :] + offsets).reshape(-1)
        counts = np.tile(proto.face_vertex_counts, len(chosen))
        baked.append((proto, points.reshape(-1, 3), counts.astype(np.int32), indices.astype(np.int32)))
    return baked
