"""Rope curves (3.4) and ribbons (3.5): Catmull-Rom curves through each rope's markers, per frame.

"A Catmull-Rom spline connects all marker positions and creates a smooth
curve among these positions on a rope" (3.4). The curve vertices are the
markers themselves (USD's ``catmullRom`` basis with ``pinned`` wrap draws
exactly this curve); :func:`sample_catmull_rom` evaluates the same uniform,
pinned Catmull-Rom spline densely for evaluation and previews.

Ribbons (3.5: lace cloth, a Japanese fish flag) are curves with normals, or
a Mesh strip with UVs for a texture. A ribbon bends easily across its width
and hardly in its own plane, so where the centreline is curved its normal is
the curve's principal normal; along straight stretches the normal is carried
by parallel transport from the curved parts.
"""
from __future__ import annotations

import numpy as np

from nrusd.capture.model import LabeledTraces
from nrusd.errors import CaptureContentError, ParameterError, require
from nrusd.rope.structure import RopeStructure
from nrusd.vectors import norms


def sample_catmull_rom(vertices: np.ndarray, samples_per_segment: int) -> np.ndarray:
    """Evaluate a uniform Catmull-Rom curve with pinned ends (USD ``catmullRom`` + ``pinned``).

    Parameters
    ----------
    vertices : (..., K, 3) float
        Control vertices (the markers, in order along the rope), K >= 2.
    samples_per_segment : int
        Samples per span between consecutive vertices (1 returns the vertices).

    Returns
    -------
    (..., (K - 1) * samples_per_segment + 1, 3) float
        Points along the curve; every ``samples_per_segment``-th is a vertex.
    """
    require(isinstance(samples_per_segment, int) and samples_per_segment >= 1, ParameterError,
            f"samples_per_segment must be a whole number >= 1, got {samples_per_segment!r}")
    vertices = np.asarray(vertices, dtype=np.float64)
    if samples_per_segment == 1:
        return vertices.copy()
    # pinned wrap: phantom end vertices mirror the first and last spans, so the curve ends at the end markers
    first = 2 * vertices[..., :1, :] - vertices[..., 1:2, :]
    last = 2 * vertices[..., -1:, :] - vertices[..., -2:-1, :]
    padded = np.concatenate([first, vertices, last], axis=-2)
    p0, p1, p2, p3 = (padded[..., i : i + vertices.shape[-2] - 1, :] for i in range(4))
    t = (np.arange(samples_per_segment) / samples_per_segment)[:, None]
    t2, t3 = t * t, t * t * t
    # uniform Catmull-Rom basis, (..., K-1, S, 3)
    spans = 0.5 * (
        2 * p1[..., None, :]
        + (p2 - p0)[..., None, :] * t
        + (2 * p0 - 5 * p1 + 4 * p2 - p3)[..., None, :] * t2
        + (-p0 + 3 * p1 - 3 * p2 + p3)[..., None, :] * t3
    )
    flat = spans.reshape(spans.shape[:-3] + (-1, 3))
    return np.concatenate([flat, vertices[..., -1:, :]], axis=-2)


def rope_curves(
    traces: LabeledTraces, structure: RopeStructure, samples_per_segment: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Catmull-Rom curves through each rope's markers, every frame (3.4).

    Parameters
    ----------
    traces : LabeledTraces
        Repaired traces; every rope marker needs a sample in every frame.
    structure : RopeStructure
        Ropes with two or more markers become curves (single-marker ropes have no curve).
    samples_per_segment : int
        1: the vertices are the markers (for ``BasisCurves`` ``catmullRom``);
        more: the curve sampled densely (for evaluation, previews or ``linear`` curves).

    Returns
    -------
    points : (F, P, 3) float64
        Curve points in metres, curve after curve, in order along each rope.
    curve_vertex_counts : (C,) int64
        Points per curve; they sum to P.
    """
    ropes = [rope for rope in structure.ropes if len(rope) >= 2]
    require(bool(ropes), CaptureContentError, "no rope has two or more markers, so there is no curve to draw")
    pieces, counts = [], []
    for index, rope in enumerate(ropes):
        vertices = traces.positions[:, rope]
        missing = np.isnan(vertices[..., 0])
        if missing.any():
            frame, marker = np.argwhere(missing)[0]
            raise CaptureContentError(
                f"rope {index}: trace {traces.names[rope[marker]]} has no sample at frame {frame} "
                f"({int(missing.sum())} missing samples); fill the gaps (nrusd repair) before drawing curves"
            )
        curve = sample_catmull_rom(vertices, samples_per_segment)
        pieces.append(curve)
        counts.append(curve.shape[1])
    return np.concatenate(pieces, axis=1), np.asarray(counts, dtype=np.int64)


def _curve_slices(counts: np.ndarray) -> list[slice]:
    ends = np.cumsum(counts)
    return [slice(int(e - c), int(e)) for c, e in zip(counts, ends)]


def _tangents(curve: np.ndarray) -> np.ndarray:
    """(F, K, 3) unit tangents by central differences (one-sided at the ends)."""
    tangent = np.gradient(curve, axis=1)
    return tangent / np.maximum(norms(tangent)[..., None], 1e-12)


def ribbon_normals(points: np.ndarray, curve_vertex_counts: np.ndarray, min_curvature: float = 0.5) -> np.ndarray:
    """Unit normals of ribbons whose markers run along the centreline (3.5).

    Parameters
    ----------
    points : (F, P, 3) float
        Curve points (:func:`rope_curves`), metres.
    curve_vertex_counts : (C,) int
    min_curvature : float
        1/m: below this the centreline counts as straight and its normal
        comes from parallel transport along the curve from the nearest
        curved vertex (from the previous frame's normal if none is curved).

    Returns
    -------
    (F, P, 3) float64
        Unit normals perpendicular to the centreline, signs kept continuous
        along each curve and from frame to frame.
    """
    require(np.isfinite(min_curvature) and min_curvature > 0, ParameterError,
            f"min_curvature must be > 0 (1/m), got {min_curvature!r}")
    points = np.asarray(points, dtype=np.float64)
    normals = np.empty_like(points)
    for piece in _curve_slices(np.asarray(curve_vertex_counts)):
        curve = points[:, piece]
        tangent = _tangents(curve)
        step = np.maximum(norms(np.gradient(curve, axis=1)), 1e-12)
        bend = np.gradient(tangent, axis=1) / step[..., None]  # curvature vector, 1/m
        bend -= tangent * np.einsum("fki,fki->fk", bend, tangent)[..., None]
        curvature = norms(bend)
        previous = None
        for f in range(curve.shape[0]):
            normal = _frame_normals(tangent[f], bend[f], curvature[f] >= min_curvature, previous)
            normals[f, piece] = normal
            previous = normal
    return normals


def _transport_along(tangent: np.ndarray, normal: np.ndarray, origin: int) -> np.ndarray:
    """Carry ``normal`` from vertex ``origin`` to every vertex of one curve by minimal rotations."""
    out = np.empty_like(tangent)
    out[origin] = normal
    for order in (range(origin + 1, len(tangent)), range(origin - 1, -1, -1)):
        last = origin
        for k in order:
            v = out[last] - tangent[k] * (out[last] @ tangent[k])
            out[k] = v / max(np.linalg.norm(v), 1e-12)
            last = k
    return out


def _frame_normals(tangent: np.ndarray, bend: np.ndarray, curved: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
    """(K, 3) normals of one curve at one frame (see :func:`ribbon_normals`)."""
    if curved.any():
        principal = bend / np.maximum(norms(bend)[..., None], 1e-12)
        origin = int(np.argmax(norms(bend)))
        transported = _transport_along(tangent, principal[origin], origin)
        normal = np.where(curved[:, None], principal, transported)
        # principal normals flip sign at inflections; a ribbon's normal does not
        normal *= np.sign(np.einsum("ki,ki->k", normal, transported) + 1e-12)[:, None]
    elif previous is not None:
        normal = _transport_along(tangent, previous[len(tangent) // 2], len(tangent) // 2)
    else:
        seed = np.eye(3)[int(np.argmin(np.abs(tangent[len(tangent) // 2])))]
        normal = _transport_along(tangent, seed, len(tangent) // 2)
    if previous is not None and np.einsum("ki,ki->", normal, previous) < 0:
        normal = -normal  # keep the side of the ribbon from frame to frame
    return normal


def ribbon_strip(
    points: np.ndarray, curve_vertex_counts: np.ndarray, normals: np.ndarray, width: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A textured Mesh strip along ribbon centrelines (3.5: lace, fish flag).

    Parameters
    ----------
    points : (F, P, 3) float
        Centreline points, metres.
    curve_vertex_counts : (C,) int
    normals : (F, P, 3) float
        Unit ribbon normals (:func:`ribbon_normals`).
    width : float
        Ribbon width in metres.

    Returns
    -------
    vertices : (F, 2P, 3) float64
        Two vertices per centreline point (left edge, right edge), per frame.
    face_vertex_counts : (Q,) int64
        4 for every quad.
    face_vertex_indices : (4Q,) int64
        Quads wound so their normal agrees with ``normals``.
    uvs : (2P, 2) float64
        u across (0 left, 1 right), v along the ribbon by first-frame arc length (0 at the first end, 1 at the last).
    """
    require(np.isfinite(width) and width > 0, ParameterError, f"ribbon width must be > 0 metres, got {width!r}")
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    require(normals.shape == points.shape, ParameterError, f"normals must have shape {points.shape}, got {normals.shape}")
    n_frames, n_points = points.shape[:2]
    vertices = np.empty((n_frames, 2 * n_points, 3))
    uvs = np.empty((2 * n_points, 2))
    faces = []
    for piece in _curve_slices(np.asarray(curve_vertex_counts)):
        curve = points[:, piece]
        across = np.cross(_tangents(curve), normals[:, piece])
        across /= np.maximum(norms(across)[..., None], 1e-12)
        index = np.arange(piece.start, piece.stop)
        vertices[:, 2 * index] = curve - 0.5 * width * across
        vertices[:, 2 * index + 1] = curve + 0.5 * width * across
        arc = np.concatenate([[0.0], np.cumsum(norms(np.diff(curve[0], axis=0)))])
        v = arc / max(arc[-1], 1e-12)
        uvs[2 * index] = np.column_stack([np.zeros_like(v), v])
        uvs[2 * index + 1] = np.column_stack([np.ones_like(v), v])
        left, right = 2 * index[:-1], 2 * index[:-1] + 1
        # left -> right is +across = tangent x normal; (right - left) x (next - left) = across x tangent = normal
        faces.append(np.stack([left, right, right + 2, left + 2], axis=1))
    face_indices = np.concatenate(faces).astype(np.int64)
    return vertices, np.full(len(face_indices), 4, np.int64), face_indices.ravel(), uvs
