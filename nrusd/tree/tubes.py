"""Branch tube meshes swept along a tree's chains, ready for skinning (dissertation 2.4.2).

The dissertation sweeps "a closed circular shape ... along the profile curve"
through the markers of each branch and binds the surface to the skeleton.
Here each chain of :meth:`TreeStructure.branches` becomes one open tube of
quads: a ring of ``n_sides`` vertices at every node and ``n_between`` rings
between consecutive nodes, oriented by parallel transport (no twist along the
branch), with the radius tapering from node to node.

Every vertex carries two skinning influences (node index, weight): a ring at
fraction ``t`` between nodes ``a`` and ``b`` is bound ``(1 - t)`` to ``a`` and
``t`` to ``b``, so with one joint per node (``nrusd.usd.skel``) the tube bends
smoothly with the captured motion.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nrusd.errors import ParameterError, require
from nrusd.tree.model import TreeStructure
from nrusd.tree.pipe import PipeParams, pipe_radii

N_INFLUENCES = 2  # joints per vertex: the two nodes that bracket its ring


@dataclass(frozen=True)
class TubeMesh:
    """Quad tube geometry of all branches, in the tree's frame (metres, Y up).

    Parameters
    ----------
    points : (V, 3) float64
        Vertex positions.
    face_vertex_counts : (Q,) int32
        4 for every quad.
    face_vertex_indices : (4 Q,) int32
        Right-handed winding: face normals point away from the branch axis.
    normals : (V, 3) float64
        Unit outward normals per vertex (the ring's radial direction).
    uvs : (V, 2) float64
        ``u`` in [0, 1] around the branch (the seam vertex is duplicated at
        ``u = 1``), ``v`` = arc length from the chain's base in metres.
    joint_indices : (V, 2) int32
        Node indices bound to each vertex.
    joint_weights : (V, 2) float32
        Weights of those nodes, summing to 1.
    chain_of_vertex : (V,) int32
        Index of the chain (in ``tree.branches()`` order) each vertex belongs to.
    """

    points: np.ndarray
    face_vertex_counts: np.ndarray
    face_vertex_indices: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    joint_indices: np.ndarray
    joint_weights: np.ndarray
    chain_of_vertex: np.ndarray

    @property
    def n_vertices(self) -> int:
        return len(self.points)

    @property
    def n_faces(self) -> int:
        return len(self.face_vertex_counts)


def parallel_frames(tangents: np.ndarray, first_normal: np.ndarray | None = None) -> np.ndarray:
    """Unit normals perpendicular to each tangent, carried along the K axis by parallel transport.

    Each normal is the previous one projected onto the next ring plane, the
    minimal rotation, hence no twist along the sequence. The sequence may be
    the rings of a branch, the stations of a rope or one point's tangent over
    time (a time-coherent start for the spatial transport, ``nrusd.deliver.bake``).

    Parameters
    ----------
    tangents : (..., K, 3) float
        Unit tangents; leading axes (e.g. frames) are transported independently.
    first_normal : (..., 3) float, optional
        Normal to start from (projected onto the first ring plane); default a
        perpendicular of the first tangent built from a fixed helper axis.

    Returns
    -------
    (..., K, 3) float64
    """
    tangents = np.asarray(tangents, dtype=np.float64)
    first = tangents[..., 0, :]
    # the helper must not be (nearly) parallel to the first tangent
    helper = np.where((np.abs(first[..., :1]) < 0.9), [1.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    if first_normal is None:
        normal = np.cross(first, helper)
    else:
        normal = np.broadcast_to(np.asarray(first_normal, dtype=np.float64), first.shape).copy()
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    normals = np.empty_like(tangents)
    for index in range(tangents.shape[-2]):
        tangent = tangents[..., index, :]
        normal = normal - np.sum(normal * tangent, axis=-1, keepdims=True) * tangent
        length = np.linalg.norm(normal, axis=-1, keepdims=True)
        turned = length < 1e-9  # a 180 degree turn: any perpendicular will do
        if turned.any():
            normal = np.where(turned, np.cross(tangent, helper), normal)
            length = np.linalg.norm(normal, axis=-1, keepdims=True)
        normal = normal / length
        normals[..., index, :] = normal
    return normals


def sweep_rings(centres: np.ndarray, tangents: np.ndarray, normals: np.ndarray, radii: np.ndarray,
                n_sides: int) -> tuple[np.ndarray, np.ndarray]:
    """Circular rings of ``n_sides`` vertices (+ the duplicated seam vertex) around a centreline (2.4.2).

    Parameters
    ----------
    centres, tangents, normals : (..., R, 3) float
        Ring centres (metres), unit tangents and unit normals perpendicular to them.
    radii : (..., R) float
        Ring radii, metres.
    n_sides : int

    Returns
    -------
    points : (..., R, n_sides + 1, 3) float64
        Ring vertices; the last of each ring repeats the first (the UV seam).
    radial : (..., R, n_sides + 1, 3) float64
        Unit outward normals.
    """
    angles = 2 * np.pi * np.arange(n_sides + 1) / n_sides
    binormal = np.cross(tangents, normals)
    radial = (np.cos(angles)[:, None] * np.asarray(normals)[..., None, :]
              + np.sin(angles)[:, None] * binormal[..., None, :])
    points = np.asarray(centres)[..., None, :] + np.asarray(radii)[..., None, None] * radial
    return points, radial


def ring_quads(n_rings: int, n_sides: int) -> np.ndarray:
    """((n_rings - 1) n_sides, 4) int64 quads joining consecutive rings of :func:`sweep_rings` (outward faces)."""
    ring = np.arange(n_rings - 1)[:, None] * (n_sides + 1)
    v0 = ring + np.arange(n_sides)[None, :]
    return np.stack([v0, v0 + 1, v0 + n_sides + 2, v0 + n_sides + 1], axis=-1).reshape(-1, 4)


def ring_uvs(centres: np.ndarray, n_sides: int) -> np.ndarray:
    """(R, n_sides + 1, 2) ``u`` around the ring in [0, 1], ``v`` = arc length along the centres (metres)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))])
    u = np.arange(n_sides + 1) / n_sides
    return np.stack(np.broadcast_arrays(u[None, :], arc[:, None]), axis=-1)


def _chain_rings(chain_points: np.ndarray, chain_radii: np.ndarray, n_between: int):
    """Ring centres, tangents, radii and (segment, fraction) of one chain with subdivision."""
    n_segments = len(chain_points) - 1
    fractions = np.arange(n_between + 1) / (n_between + 1)
    segment = np.repeat(np.arange(n_segments), n_between + 1)
    fraction = np.tile(fractions, n_segments)
    segment = np.append(segment, n_segments - 1)
    fraction = np.append(fraction, 1.0)
    start, end = chain_points[segment], chain_points[segment + 1]
    centres = start + fraction[:, None] * (end - start)
    radii = chain_radii[segment] + fraction * (chain_radii[segment + 1] - chain_radii[segment])
    direction = np.diff(chain_points, axis=0)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    # at a node the ring bisects the two segments it joins
    node_tangent = np.concatenate([direction[:1], direction[:-1] + direction[1:], direction[-1:]])
    node_tangent /= np.maximum(np.linalg.norm(node_tangent, axis=1, keepdims=True), 1e-12)
    tangents = np.where((fraction == 0)[:, None], node_tangent[segment], direction[segment])
    tangents[-1] = node_tangent[-1]
    return centres, tangents, radii, segment, fraction


def sweep_tubes(
    tree: TreeStructure,
    *,
    radii: np.ndarray | None = None,
    n_sides: int = 8,
    n_between: int = 1,
    tip_radius: float = 0.003,
    min_segment: float = 1e-6,
) -> TubeMesh:
    """Sweep a circular profile along every chain of ``tree`` (2.4.2).

    Parameters
    ----------
    tree : TreeStructure
        Nodes in metres; chains from :meth:`TreeStructure.branches`.
    radii : (N,) float, optional
        Radius per node in metres; default ``tree.radius`` where positive,
        else the pipe model (:func:`nrusd.tree.pipe.pipe_radii`) with ``tip_radius``.
    n_sides : int
        Vertices around each ring (>= 3).
    n_between : int
        Extra rings between consecutive nodes (>= 0), so the skinned tube
        bends smoothly at each joint.
    tip_radius : float
        Tip radius in metres for the pipe-model default.
    min_segment : float
        Nodes closer than this (metres) to the previous node of their chain are
        skipped: a zero-length segment has no direction.

    Returns
    -------
    TubeMesh
        Empty arrays if the tree has a single node.
    """
    require(n_sides >= 3, ParameterError, f"n_sides must be >= 3, got {n_sides}")
    require(n_between >= 0, ParameterError, f"n_between must be >= 0, got {n_between}")
    if radii is None:
        radii = np.where(tree.radius > 0, tree.radius, pipe_radii(tree, PipeParams(tip_radius=tip_radius)))
    radii = np.asarray(radii, dtype=np.float64)
    require(radii.shape == (tree.n_nodes,) and bool(np.all(np.isfinite(radii) & (radii > 0))), ParameterError,
            f"radii must be ({tree.n_nodes},) positive numbers")
    pieces = []
    offset = 0
    for chain_index, chain in enumerate(tree.branches()):
        keep = [0]
        for position in range(1, len(chain)):
            if np.linalg.norm(tree.nodes[chain[position]] - tree.nodes[chain[keep[-1]]]) > min_segment:
                keep.append(position)
        chain = chain[keep]
        if len(chain) < 2:
            continue
        centres, tangents, ring_radii, segment, fraction = _chain_rings(tree.nodes[chain], radii[chain], n_between)
        points, radial = sweep_rings(centres, tangents, parallel_frames(tangents), ring_radii, n_sides)
        n_rings = len(centres)
        uvs = ring_uvs(centres, n_sides)
        joints = np.stack([chain[segment], chain[segment + 1]], axis=1)
        weights = np.stack([1 - fraction, fraction], axis=1)
        quads = ring_quads(n_rings, n_sides) + offset
        pieces.append((
            points.reshape(-1, 3), radial.reshape(-1, 3), uvs.reshape(-1, 2),
            np.repeat(joints, n_sides + 1, axis=0), np.repeat(weights, n_sides + 1, axis=0),
            np.full(n_rings * (n_sides + 1), chain_index), quads,
        ))
        offset += n_rings * (n_sides + 1)
    if not pieces:
        empty3 = np.zeros((0, 3))
        return TubeMesh(empty3, np.zeros(0, np.int32), np.zeros(0, np.int32), empty3, np.zeros((0, 2)),
                        np.zeros((0, N_INFLUENCES), np.int32), np.zeros((0, N_INFLUENCES), np.float32),
                        np.zeros(0, np.int32))
    points, normals, uvs, joints, weights, chains, quads = (np.concatenate(part) for part in zip(*pieces))
    return TubeMesh(
        points=points,
        face_vertex_counts=np.full(len(quads), 4, dtype=np.int32),
        face_vertex_indices=quads.reshape(-1).astype(np.int32),
        normals=normals,
        uvs=uvs,
        joint_indices=joints.astype(np.int32),
        joint_weights=weights.astype(np.float32),
        chain_of_vertex=chains.astype(np.int32),
    )
