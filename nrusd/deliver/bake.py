"""Game-engine bakes: captured ropes and animated trees as skinned tube meshes (UsdSkel) or point caches.

Game engines import skeletal animation (a skinned mesh and joint motion) and
point caches, not time-sampled curves. The dissertation binds a swept tube
to the captured skeleton (2.4.2: "a closed circular shape ... swept along the
profile curve"); this module does the same for every curve layer nrusd
writes:

* a rope (3.4: Catmull-Rom curve through its markers) becomes a chain of
  joints -- at its markers or at ``K`` evenly spaced arc-length stations --
  and a tube whose rings are skinned to the two joints around them;
* an animated tree (6.3.3, ``nrusd animate``'s linear branch curves) gets one
  joint per node, as ``nrusd skeleton`` does, with the tubes of
  :func:`nrusd.tree.tubes.sweep_tubes`.

Joint orientations come from parallel-transport frames (no twist along a
rope or branch): the root's normal is carried through time by transport
along its own tangent's path, then along the chains every frame, so the
frames are continuous in space and time. A joint's local +X is the tangent,
+Y the transported normal, +Z their cross product. The rest (bind) pose is
the first frame: ropes start still (3.4, the stationary phase the tracker
needs) and ``nrusd animate`` starts at rest.

Skinning is linear blend (what UsdSkel and game engines evaluate):
``p' = sum_j w_j (R_j R0_j^T (p - t0_j) + t_j)`` with joint world rotation
``R``, position ``t`` and bind pose ``R0, t0``. Because all vertices of a ring
share their joints and weights, the skinned ring centroid is the skinned
ring centre, which is how :func:`measure_fidelity` scores a bake against the
source curves cheaply.

Everything here is numpy; :mod:`nrusd.usd.bake` authors and reads USD.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from nrusd.errors import LayerContentError, ParameterError, require
from nrusd.rope.curves import sample_catmull_rom
from nrusd.tree.model import TreeStructure
from nrusd.tree.tubes import (
    N_INFLUENCES,
    TubeMesh,
    parallel_frames,
    ring_quads,
    ring_uvs,
    sweep_rings,
    sweep_tubes,
)

EPSILON = 1e-12


@dataclass(frozen=True)
class BakeParams:
    """How curves become skinned tubes.

    Parameters
    ----------
    n_sides : int
        Vertices around each ring (>= 3).
    n_between : int
        Trees: rings between consecutive nodes (>= 0), as :func:`nrusd.tree.tubes.sweep_tubes`.
    ring_spacing : float
        Ropes: largest distance between rings along the rest curve, metres (> 0).
    joints_per_rope : int
        0: one joint per rope marker; else K >= 2 joints at evenly spaced arc-length stations.
    radius : float
        Tube radius in metres; 0 takes half the curves' widths.
    samples_per_segment : int
        Catmull-Rom samples per marker span for arc length and the fidelity measure (>= 2).
    """

    n_sides: int = 8  # as nrusd skeleton's branch tubes (2.4.2: "a closed circular shape")
    n_between: int = 0  # rings at the nodes only move rigidly with them: the centreline is the branch curve
    ring_spacing: float = 0.01  # m: chord sag L^2 / (8 rho) stays under 0.1 mm down to a 0.12 m bend radius
    joints_per_rope: int = 0  # 0 = at the markers: the curve passes through them (3.4)
    radius: float = 0.0  # 0 = the curves' widths / 2 (the rope diameter nrusd rope writes)
    samples_per_segment: int = 16  # chord sag 0.06 mm on a 0.25 m marker span bent by 30 degrees

    def __post_init__(self) -> None:
        for name, ok in (("n_sides", self.n_sides >= 3), ("n_between", self.n_between >= 0),
                         ("ring_spacing", np.isfinite(self.ring_spacing) and self.ring_spacing > 0),
                         ("joints_per_rope", self.joints_per_rope == 0 or self.joints_per_rope >= 2),
                         ("radius", np.isfinite(self.radius) and self.radius >= 0),
                         ("samples_per_segment", self.samples_per_segment >= 2)):
            value = getattr(self, name)
            require(isinstance(value, (int, float)) and not isinstance(value, bool), ParameterError,
                    f"{name} must be a number, got {value!r}")
            require(bool(ok), ParameterError, f"{name} = {value!r} is out of range")


@dataclass(frozen=True)
class SkinnedTube:
    """A tube mesh skinned to a joint hierarchy, the joints' motion and the curves it came from.

    Parameters
    ----------
    mesh : TubeMesh
        Rest (bind) pose geometry, frame 0; ``joint_indices`` index the joints;
        vertices come in rings of ``n_sides + 1``.
    n_sides : int
    parent : (J,) int64
        Parent joint, -1 for a root; every parent comes before its children.
    rotations : (F, J, 3, 3) float64
        World rotation of every joint per frame (columns: tangent, normal, binormal).
    translations : (F, J, 3) float64
        World position of every joint per frame, metres.
    ring_targets : (F, R, 3) float64
        The point of the source curve every ring was built around, per frame
        (ropes: the same arc-length fraction; branches: the same fraction of
        the same segment), metres.
    ring_radii : (R,) float64
        Radius of every ring, metres.
    swept : (F, V, 3) float64 or None
        The tube swept exactly along the curve every frame (ropes), for point caches.
    source_samples : (F, D, 3) float64 or None
        The source curve sampled densely (ropes), to find where the ring
        polyline cuts corners; branch curves are straight between their rings' nodes.
    ring_fractions : (R,) float64 or None
        Arc-length fraction of every ring along the rope (with ``source_samples``).
    """

    mesh: TubeMesh
    n_sides: int
    parent: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    ring_targets: np.ndarray
    ring_radii: np.ndarray
    swept: np.ndarray | None = None
    source_samples: np.ndarray | None = None
    ring_fractions: np.ndarray | None = None

    @property
    def n_joints(self) -> int:
        return len(self.parent)

    @property
    def n_frames(self) -> int:
        return len(self.translations)


@dataclass(frozen=True)
class Fidelity:
    """How far a bake's tube centreline strays from the source curves (metres).

    ``frame_max`` is the per-frame worst of two distances, each an upper bound
    on a distance between the curves: every ring centre to the source point it
    was built around, and (ropes) every dense source sample to the centreline
    segment between the rings that bracket it. ``mean_error`` averages both
    over all rings, samples and frames.
    """

    max_error: float
    mean_error: float
    frame_max: np.ndarray
    n_distances: int

    @property
    def worst_frame(self) -> int:
        return int(np.argmax(self.frame_max))


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), EPSILON)


def _require_tangents(tangents: np.ndarray, what: str) -> None:
    """Refuse (F, K, 3) tangents with a zero one: a frame cannot be built where the curve has no direction."""
    bad = np.linalg.norm(tangents, axis=-1) < 1e-9
    if bad.any():
        frame, index = np.argwhere(bad)[0]
        raise LayerContentError(f"{what} {index} has no direction at frame {frame} (coincident or folded-back "
                                f"vertices, {int(bad.sum())} such samples)")


def joint_frames(tangents: np.ndarray, chains: list[np.ndarray]) -> np.ndarray:
    """World rotations of joints from their tangents by parallel transport in time and along the chains.

    Parameters
    ----------
    tangents : (F, J, 3) float
        Unit tangent of every joint per frame.
    chains : list of (K_c,) int
        Joint chains base -> tip; the first starts at the root, every later one
        at a joint of an earlier chain (``TreeStructure.branches()`` order).

    Returns
    -------
    (F, J, 3, 3) float64
        Rotation matrices with columns (tangent, normal, tangent x normal).
    """
    tangents = _unit(np.asarray(tangents, dtype=np.float64))
    normals = np.full_like(tangents, np.nan)
    root = chains[0][0]
    # the root's tangent over time is one more sequence to transport along: no spin from frame to frame
    normals[:, root] = parallel_frames(tangents[:, root])
    for chain in chains:
        along = parallel_frames(tangents[:, chain], first_normal=normals[:, chain[0]])
        normals[:, chain[1:]] = along[:, 1:]
    require(not np.isnan(normals).any(), LayerContentError, "joint chains do not reach every joint from the root")
    return np.stack([tangents, normals, np.cross(tangents, normals)], axis=-1)


def local_joint_transforms(rotations: np.ndarray, translations: np.ndarray, parent: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Joint-local rotations and translations relative to each parent (what a UsdSkel animation holds).

    Parameters
    ----------
    rotations : (..., J, 3, 3) float
        World rotations.
    translations : (..., J, 3) float
        World positions, metres.
    parent : (J,) int
        -1 for roots, whose local transform is their world transform.

    Returns
    -------
    local_rotations : (..., J, 3, 3) float64
        ``R_p^T R``.
    local_translations : (..., J, 3) float64
        ``R_p^T (t - t_p)``.
    """
    parent = np.asarray(parent)
    has_parent = (parent >= 0)[:, None]
    parent_rotation = np.where(has_parent[..., None], rotations[..., np.maximum(parent, 0), :, :], np.eye(3))
    parent_position = np.where(has_parent, translations[..., np.maximum(parent, 0), :], 0.0)
    local_rotation = np.einsum("...ki,...kl->...il", parent_rotation, rotations)
    local_translation = np.einsum("...ki,...k->...i", parent_rotation, translations - parent_position)
    return local_rotation, local_translation


def rotation_quaternions(rotations: np.ndarray) -> np.ndarray:
    """(F, J, 4) quaternions (x, y, z, w) of (F, J, 3, 3) rotations, sign-continuous along F.

    q and -q are the same rotation; keeping neighbouring frames in the same
    hemisphere makes interpolation between time samples take the short way.
    """
    shape = rotations.shape[:-2]
    quaternions = Rotation.from_matrix(rotations.reshape(-1, 3, 3)).as_quat().reshape(shape + (4,))
    flips = np.sign(np.sum(quaternions[1:] * quaternions[:-1], axis=-1))
    flips[flips == 0] = 1
    quaternions[1:] *= np.cumprod(flips, axis=0)[..., None]
    return quaternions


def skin_points(rest_points: np.ndarray, joint_indices: np.ndarray, joint_weights: np.ndarray,
                rotations: np.ndarray, translations: np.ndarray, bind_rotations: np.ndarray,
                bind_translations: np.ndarray) -> np.ndarray:
    """Linear blend skinning, as UsdSkel evaluates it.

    Parameters
    ----------
    rest_points : (V, 3) float
        Points in the bind pose, metres.
    joint_indices, joint_weights : (V, I) int, (V, I) float
        Influences per point; weights sum to 1.
    rotations, translations : (..., J, 3, 3), (..., J, 3) float
        Joint world transforms to skin to (any leading axes, e.g. frames).
    bind_rotations, bind_translations : (J, 3, 3), (J, 3) float
        The bind pose.

    Returns
    -------
    (..., V, 3) float64
    """
    relative = np.einsum("...jab,jcb->...jac", rotations, bind_rotations)  # R R0^T
    skinned = 0.0
    for influence in range(joint_indices.shape[1]):
        joint = joint_indices[:, influence]
        offset = rest_points - bind_translations[joint]
        moved = np.einsum("...vab,vb->...va", relative[..., joint, :, :], offset) + translations[..., joint, :]
        skinned = skinned + joint_weights[:, influence, None] * moved
    return np.asarray(skinned)


def skinned_vertices(tube: SkinnedTube, frames: slice | np.ndarray) -> np.ndarray:
    """(f, V, 3) skinned vertex positions of ``tube`` at ``frames``."""
    mesh = tube.mesh
    return skin_points(mesh.points, mesh.joint_indices, mesh.joint_weights.astype(np.float64),
                       tube.rotations[frames], tube.translations[frames], tube.rotations[0], tube.translations[0])


def _ring_view(vertices: np.ndarray, n_sides: int) -> np.ndarray:
    return vertices.reshape(vertices.shape[:-2] + (-1, n_sides + 1, 3))


def _ring_centres(vertices: np.ndarray, n_sides: int) -> np.ndarray:
    """(..., R, 3) centroids of the rings of (..., V, 3) tube vertices (the seam duplicate left out)."""
    return _ring_view(vertices, n_sides)[..., :n_sides, :].mean(axis=-2)


def skinned_ring_centres(tube: SkinnedTube) -> np.ndarray:
    """(F, R, 3) skinned ring centres: a ring's vertices share its influences, so its centroid skins alike."""
    mesh = tube.mesh
    first = np.arange(0, mesh.n_vertices, tube.n_sides + 1)
    return skin_points(_ring_centres(mesh.points, tube.n_sides), mesh.joint_indices[first],
                       mesh.joint_weights[first].astype(np.float64), tube.rotations, tube.translations,
                       tube.rotations[0], tube.translations[0])


def distance_to_segments(points: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """(...) distance of ``points`` (..., 3) to the segments ``start``-``end`` (..., 3), metres."""
    along = end - start
    t = np.clip(np.sum((points - start) * along, axis=-1) / np.maximum(np.sum(along * along, axis=-1), EPSILON), 0, 1)
    return np.linalg.norm(points - start - t[..., None] * along, axis=-1)


def _arc_fractions(polyline: np.ndarray) -> np.ndarray:
    """(F, D) arc-length fraction of every vertex of (F, D, 3) polylines."""
    arc = np.concatenate([np.zeros(polyline.shape[:1] + (1,)),
                          np.cumsum(np.linalg.norm(np.diff(polyline, axis=1), axis=-1), axis=1)], axis=1)
    return arc / np.maximum(arc[:, -1:], EPSILON)


def measure_fidelity(tube: SkinnedTube, skinned: bool = True) -> Fidelity:
    """Distance between the tube's centreline (skinned, or the exact sweep) and the source curves, every frame.

    Parameters
    ----------
    tube : SkinnedTube
    skinned : bool
        True: the linear-blend-skinned rings (what UsdSkel and a game engine
        show); False: the exact per-frame sweep of a point cache (``swept``;
        its only error is the ring polyline cutting the curve's corners).
    """
    centres = skinned_ring_centres(tube) if skinned or tube.swept is None else _ring_centres(tube.swept, tube.n_sides)
    forward = np.linalg.norm(centres - tube.ring_targets, axis=-1)
    frame_max = forward.max(axis=1)
    total, count = float(forward.sum()), forward.size
    if tube.source_samples is not None:
        samples = tube.source_samples
        # the ring span each sample falls in, by arc-length fraction in its own frame
        span = np.clip(np.searchsorted(tube.ring_fractions, _arc_fractions(samples), side="right") - 1,
                       0, centres.shape[1] - 2)
        backward = distance_to_segments(samples, np.take_along_axis(centres, span[..., None], 1),
                                        np.take_along_axis(centres, span[..., None] + 1, 1))
        frame_max = np.maximum(frame_max, backward.max(axis=1))
        total, count = total + float(backward.sum()), count + backward.size
    return Fidelity(float(frame_max.max()), total / count, frame_max, count)


def pool_fidelity(parts: list[Fidelity]) -> Fidelity:
    """One Fidelity over several tubes (e.g. every rope of a layer) of the same frames."""
    count = sum(part.n_distances for part in parts)
    frame_max = np.max([part.frame_max for part in parts], axis=0)
    mean = sum(part.mean_error * part.n_distances for part in parts) / count
    return Fidelity(float(frame_max.max()), mean, frame_max, count)


def _resample_by_arc(polyline: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """(F, R, C) values of ``polyline`` (F, D, C >= 3; xyz first) at arc-length fractions (R,) of each frame's length."""
    fraction = _arc_fractions(polyline[..., :3])
    n_frames, n_vertices = fraction.shape
    # frame f's fractions shifted by 2 f make one sorted sequence: one searchsorted for every frame
    shift = 2.0 * np.arange(n_frames)[:, None]
    upper = np.searchsorted((fraction + shift).reshape(-1), (fractions[None, :] + shift).reshape(-1), side="left")
    upper = np.clip(upper.reshape(n_frames, -1) - n_vertices * np.arange(n_frames)[:, None], 1, n_vertices - 1)
    lower = upper - 1
    a, b = np.take_along_axis(fraction, lower, 1), np.take_along_axis(fraction, upper, 1)
    t = np.clip((fractions[None, :] - a) / np.maximum(b - a, EPSILON), 0, 1)[..., None]
    start = np.take_along_axis(polyline, lower[..., None], 1)
    end = np.take_along_axis(polyline, upper[..., None], 1)
    return start + t * (end - start)


def bake_rope(vertices: np.ndarray, radius: float, params: BakeParams) -> SkinnedTube:
    """A rope's Catmull-Rom curve (3.4) as a tube skinned to a joint chain.

    Parameters
    ----------
    vertices : (F, M, 3) float
        The curve's vertices (its markers) per frame, metres; frame 0 is the bind pose.
    radius : float
        Tube radius, metres.
    params : BakeParams

    Returns
    -------
    SkinnedTube
        Joints at the markers (``joints_per_rope = 0``) or at K evenly spaced
        arc-length stations of the rest pose, kept at the same arc-length
        fractions in every frame; ``swept`` holds the exact per-frame sweep.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    require(vertices.ndim == 3 and vertices.shape[1] >= 2 and vertices.shape[2] == 3, LayerContentError,
            f"rope vertices must be (F, M >= 2, 3), got {vertices.shape}")
    require(bool(np.isfinite(vertices).all()), LayerContentError, "rope vertices contain NaN or inf")
    require(np.isfinite(radius) and radius > 0, ParameterError, f"rope radius must be positive, got {radius}")
    step = params.samples_per_segment
    dense = sample_catmull_rom(vertices, step)  # the curve USD draws (catmullRom, pinned)
    rest_arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense[0], axis=0), axis=1))])
    require(rest_arc[-1] > 0, LayerContentError, "a rope has zero length in the first frame")
    if params.joints_per_rope:
        stations = np.linspace(0.0, 1.0, params.joints_per_rope)
    else:
        stations = rest_arc[::step] / rest_arc[-1]
    require(bool(np.all(np.diff(stations) > 0)), LayerContentError, "two rope markers coincide in the first frame")
    n_joints = len(stations)
    # each joint span gets enough rings for the spacing; a ring at fraction t of its span is bound (1 - t, t)
    per_span = np.maximum(np.ceil(np.diff(stations) * rest_arc[-1] / params.ring_spacing), 1).astype(np.int64)
    span = np.append(np.repeat(np.arange(n_joints - 1), per_span), n_joints - 2)
    weight = np.append(np.concatenate([np.arange(n) / n for n in per_span]), 1.0)
    fractions = np.append(stations[span[:-1]] + weight[:-1] * np.diff(stations)[span[:-1]], 1.0)
    tangent = np.gradient(dense, axis=1)
    rings = _resample_by_arc(np.concatenate([dense, tangent], axis=-1), fractions)
    _require_tangents(rings[..., 3:], "rope ring")
    centres, tangents = rings[..., :3], _unit(rings[..., 3:])
    n_rings = len(fractions)
    chain = np.arange(n_rings)
    frames = joint_frames(tangents, [chain])
    ring_radii = np.full(n_rings, float(radius))
    swept, radial = sweep_rings(centres, tangents, frames[..., 1], ring_radii, params.n_sides)
    n_ring_vertices = params.n_sides + 1
    joint_ring = np.append(0, np.cumsum(per_span))
    mesh = TubeMesh(
        points=swept[0].reshape(-1, 3),
        face_vertex_counts=np.full((n_rings - 1) * params.n_sides, 4, dtype=np.int32),
        face_vertex_indices=ring_quads(n_rings, params.n_sides).reshape(-1).astype(np.int32),
        normals=radial[0].reshape(-1, 3),
        uvs=ring_uvs(centres[0], params.n_sides).reshape(-1, 2),
        joint_indices=np.repeat(np.stack([span, span + 1], axis=1), n_ring_vertices, axis=0).astype(np.int32),
        joint_weights=np.repeat(np.stack([1 - weight, weight], axis=1), n_ring_vertices, axis=0).astype(np.float32),
        chain_of_vertex=np.zeros(n_rings * n_ring_vertices, dtype=np.int32),
    )
    return SkinnedTube(
        mesh=mesh, n_sides=params.n_sides, parent=np.arange(n_joints) - 1,
        rotations=frames[:, joint_ring], translations=centres[:, joint_ring], ring_targets=centres,
        ring_radii=ring_radii, swept=swept.reshape(len(vertices), -1, 3), source_samples=dense,
        ring_fractions=fractions,
    )


def node_vertices(curve_vertex_counts: np.ndarray) -> np.ndarray:
    """(N,) curve vertex of every tree node, in :func:`nrusd.wind.replay.tree_from_chains` node order.

    The first curve contributes all its vertices; every later curve all but
    its first, which is the junction on an earlier branch.
    """
    counts = np.asarray(curve_vertex_counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    keep = np.ones(int(counts.sum()), dtype=bool)
    keep[starts[1:]] = False
    return np.flatnonzero(keep)


def node_tangents(tree: TreeStructure, positions: np.ndarray) -> np.ndarray:
    """(F, N, 3) unit tangent of every node: the bisector of its parent edge and its first child's edge.

    At a node the tube's ring bisects the two segments of its chain
    (:func:`nrusd.tree.tubes.sweep_tubes`); the root and tips take their one edge.
    """
    kids = tree.children()
    first_child = np.array([k[0] if k else -1 for k in kids])
    has_parent = (tree.parent >= 0)[None, :, None]
    has_child = (first_child >= 0)[None, :, None]
    incoming = np.where(has_parent, _unit(positions - positions[:, np.maximum(tree.parent, 0)]), 0.0)
    outgoing = np.where(has_child, _unit(positions[:, np.maximum(first_child, 0)] - positions), 0.0)
    return _unit(incoming + outgoing)


def bake_tree(tree: TreeStructure, positions: np.ndarray, params: BakeParams) -> SkinnedTube:
    """An animated tree (``nrusd animate``, 6.3.3) as branch tubes skinned to one joint per node.

    Parameters
    ----------
    tree : TreeStructure
        Nodes at rest (frame 0), parents before children, radii in metres.
    positions : (F, N, 3) float
        Node positions per frame, metres.
    params : BakeParams
        ``radius`` > 0 replaces the per-node radii; ``joints_per_rope`` is unused.
    """
    positions = np.asarray(positions, dtype=np.float64)
    require(positions.ndim == 3 and positions.shape[1:] == (tree.n_nodes, 3), LayerContentError,
            f"tree motion must be (F, {tree.n_nodes}, 3), got {positions.shape}")
    require(bool(np.isfinite(positions).all()), LayerContentError, "tree motion contains NaN or inf")
    require(bool(np.all(tree.parent[1:] < np.arange(1, tree.n_nodes))), LayerContentError,
            "tree nodes must come after their parents (joint order)")
    chains = tree.branches()
    require(bool(chains), LayerContentError, "the tree has no branch with two nodes")
    radii = np.full(tree.n_nodes, params.radius) if params.radius > 0 else None
    mesh = sweep_tubes(tree, radii=radii, n_sides=params.n_sides, n_between=params.n_between)
    require(mesh.n_vertices > 0, LayerContentError, "the tree's branches have no length to sweep a tube along")
    tangents = node_tangents(tree, positions)
    _require_tangents(tangents, "tree node")
    rotations = joint_frames(tangents, chains)
    seam = _ring_view(mesh.points, params.n_sides)[:, 0]
    ring_radii = np.linalg.norm(seam - _ring_centres(mesh.points, params.n_sides), axis=-1)
    first = np.arange(0, mesh.n_vertices, params.n_sides + 1)
    # a branch ring sits at fraction w of the straight segment between its two nodes
    targets = np.einsum("fria,ri->fra", positions[:, mesh.joint_indices[first]], mesh.joint_weights[first])
    return SkinnedTube(mesh=mesh, n_sides=params.n_sides, parent=tree.parent.copy(), rotations=rotations,
                       translations=positions, ring_targets=targets, ring_radii=ring_radii)


def bake_curves(kind: str, points: np.ndarray, curve_vertex_counts: np.ndarray, widths: np.ndarray | None,
                params: BakeParams) -> list[SkinnedTube]:
    """Skinned tubes of time-sampled curves: one per rope, or one for a tree's branch curves.

    Parameters
    ----------
    kind : str
        ``"ropes"`` (Catmull-Rom rope curves, :func:`bake_rope` each) or
        ``"tree"`` (linear branch curves in ``TreeStructure.branches()`` order, :func:`bake_tree`).
    points : (F, P, 3) float
        Curve vertices per frame, metres.
    curve_vertex_counts : (C,) int
    widths : (P,) float or None
        Curve widths in the first frame, metres; the radius is half of them unless ``params.radius`` is set.
    params : BakeParams
    """
    # imported here: the wind package is only needed to rebuild a tree from its curves
    from nrusd.wind.replay import tree_from_chains

    counts = np.asarray(curve_vertex_counts, dtype=np.int64)
    require(params.radius > 0 or widths is not None, LayerContentError, "the curves have no widths to take a tube "
            "radius from; give a radius (--radius)")
    if kind == "ropes":
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        return [bake_rope(points[:, start:start + count], params.radius or float(widths[start]) / 2, params)
                for start, count in zip(starts, counts)]
    require(kind == "tree", ParameterError, f"kind must be 'ropes' or 'tree', got {kind!r}")
    tree = tree_from_chains(points[0], counts, widths)
    return [bake_tree(tree, points[:, node_vertices(counts)], params)]


def skinned_extent(tube: SkinnedTube) -> np.ndarray:
    """(F, 2, 3) per-frame bounds of the skinned tube: ring centres padded by the largest ring radius.

    A skinned ring vertex lies within its ring radius of the skinned centre
    (a convex blend of rotations of the same offset), so this bounds the mesh.
    """
    moved = skinned_ring_centres(tube)
    pad = float(tube.ring_radii.max())
    return np.stack([moved.min(axis=1) - pad, moved.max(axis=1) + pad], axis=1)


__all__ = [
    "N_INFLUENCES",
    "BakeParams",
    "Fidelity",
    "SkinnedTube",
    "bake_curves",
    "bake_rope",
    "bake_tree",
    "distance_to_segments",
    "joint_frames",
    "local_joint_transforms",
    "measure_fidelity",
    "node_tangents",
    "node_vertices",
    "pool_fidelity",
    "rotation_quaternions",
    "skin_points",
    "skinned_extent",
    "skinned_ring_centres",
    "skinned_vertices",
]
