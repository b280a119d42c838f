"""``UsdGeom.BasisCurves`` for ropes, ribbons and branches, static or time-sampled.

Ropes use ``basis = catmullRom`` with ``wrap = pinned`` so the curve passes
through every marker, end markers included (3.4: "a Catmull-Rom spline
connects all marker positions"). Branches may use ``linear`` curves.
"""
from __future__ import annotations

import numpy as np
from pxr import Sdf, Usd, UsdGeom, Vt

from nrusd.errors import LayerContentError


def _check(prim_path: str, points: np.ndarray, counts: np.ndarray, widths, normals, time_sampled: bool) -> None:
    n_points = points.shape[-2]
    if points.shape[-1] != 3 or points.ndim != (3 if time_sampled else 2):
        shape = "(F, P, 3)" if time_sampled else "(P, 3)"
        raise LayerContentError(f"{prim_path}: curve points must have shape {shape}, got {points.shape}")
    if not np.isfinite(points).all():
        raise LayerContentError(f"{prim_path}: curve points contain NaN or inf")
    if counts.ndim != 1 or counts.sum() != n_points or (counts < 2).any():
        raise LayerContentError(f"{prim_path}: curve vertex counts must be >= 2 each and sum to {n_points}")
    for name, values, width in (("widths", widths, None), ("normals", normals, 3)):
        if values is None:
            continue
        expected = points.shape[:-1] if (time_sampled and np.ndim(values) == points.ndim - (width is None)) else (n_points,)
        if width is not None:
            expected = expected + (3,)
        if np.shape(values) != expected:
            raise LayerContentError(f"{prim_path}: {name} must have shape {expected}, got {np.shape(values)}")


def define_curves(
    stage: Usd.Stage,
    prim_path: str,
    points: np.ndarray,
    curve_vertex_counts: np.ndarray,
    *,
    widths: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    basis: str = UsdGeom.Tokens.catmullRom,
    wrap: str = UsdGeom.Tokens.pinned,
    curve_type: str = UsdGeom.Tokens.cubic,
    time_sampled: bool = False,
) -> UsdGeom.BasisCurves:
    """Author BasisCurves at ``prim_path`` after validating every input.

    Parameters
    ----------
    points : (P, 3) float, or (F, P, 3) float with ``time_sampled``
        Curve vertices, curve after curve; frame ``i`` at time code start + i.
    curve_vertex_counts : (C,) int
        Vertices per curve (fixed over time), each >= 2.
    widths : (P,) float, or (F, P) float with ``time_sampled``; vertex interpolation.
    normals : (P, 3) or (F, P, 3) float; ribbons are curves with normals.
    basis, wrap, curve_type : USD tokens; ``curve_type = linear`` ignores ``basis``.
    """
    points = np.asarray(points, dtype=np.float64)
    counts = np.asarray(curve_vertex_counts, dtype=np.int64)
    _check(prim_path, points, counts, widths, normals, time_sampled)
    curves = UsdGeom.BasisCurves.Define(stage, prim_path)
    curves.CreateTypeAttr(curve_type)
    curves.CreateBasisAttr(basis)
    curves.CreateWrapAttr(wrap)
    curves.CreateCurveVertexCountsAttr(Vt.IntArray.FromNumpy(counts.astype(np.int32)))
    layer = stage.GetEditTarget().GetLayer()
    start = stage.GetStartTimeCode()

    def author(attr: Usd.Attribute, values, to_vt) -> None:
        values = np.asarray(values)
        if time_sampled and values.ndim == points.ndim - (values.shape[-1:] != (3,)):
            with Sdf.ChangeBlock():
                for i, frame_values in enumerate(values):
                    layer.SetTimeSample(attr.GetPath(), start + i, to_vt(frame_values))
        else:
            attr.Set(to_vt(values))

    author(curves.CreatePointsAttr(), points, Vt.Vec3fArray.FromNumpy)
    if widths is not None:
        author(curves.CreateWidthsAttr(), np.asarray(widths, dtype=np.float32), Vt.FloatArray.FromNumpy)
        curves.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    if normals is not None:
        author(curves.CreateNormalsAttr(), np.asarray(normals, dtype=np.float32), Vt.Vec3fArray.FromNumpy)
        curves.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    flat = points.reshape(-1, 3)
    pad = 0.0 if widths is None else float(np.max(widths)) / 2
    curves.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([flat.min(0) - pad, flat.max(0) + pad])))
    return curves


def read_curves(stage: Usd.Stage, prim_path: str) -> tuple[np.ndarray, np.ndarray]:
    """(points, curve_vertex_counts): points ``(F, P, 3)`` if time-sampled, else ``(P, 3)``."""
    prim = stage.GetPrimAtPath(prim_path)
    if not prim or not prim.IsA(UsdGeom.BasisCurves):
        raise LayerContentError(f"{stage.GetRootLayer().identifier}: no BasisCurves at {prim_path}")
    curves = UsdGeom.BasisCurves(prim)
    counts = np.asarray(curves.GetCurveVertexCountsAttr().Get(), dtype=np.int64)
    attr = curves.GetPointsAttr()
    times = attr.GetTimeSamples()
    if times:
        return np.stack([np.asarray(attr.Get(t), dtype=np.float64) for t in times]), counts
    return np.asarray(attr.Get(), dtype=np.float64), counts
