"""Composed stage geometry at one time code, as plain numpy arrays, for previews.

Points, curves (as polylines through their vertices), meshes,
point-instanced prototypes and wind fields (an arrow per cell, as
polylines), all in world space. Skinned meshes are shown in their rest pose. Nothing here renders: :mod:`nrusd.deliver.preview` does.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pxr import Gf, Usd, UsdGeom

from nrusd.errors import LayerContentError


@dataclass
class StageGeometry:
    """World-space geometry of a stage at one time code.

    ``points``: list of ((P, 3) positions, (P,) widths); ``polylines``: list of
    ((P, 3) vertices, (C,) vertex counts, mean width); ``meshes``: list of
    ((P, 3) points, (K,) face vertex counts, (I,) indices, (3,) colour).
    """

    points: list = field(default_factory=list)
    polylines: list = field(default_factory=list)
    meshes: list = field(default_factory=list)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of everything, (3,) each; a LayerContentError if the stage shows nothing."""
        arrays = [p for p, _ in self.points] + [p for p, _, _ in self.polylines] + [m[0] for m in self.meshes]
        arrays = [a for a in arrays if len(a)]
        if not arrays:
            raise LayerContentError("the stage has no visible points, curves or meshes at this time")
        stacked = np.concatenate(arrays)
        return stacked.min(axis=0), stacked.max(axis=0)


def _to_world(points: np.ndarray, matrix: Gf.Matrix4d) -> np.ndarray:
    m = np.array(matrix, dtype=np.float64)  # row-vector convention: p' = [p, 1] M
    return points @ m[:3, :3] + m[3, :3]


def _colour(prim: Usd.Prim, time: Usd.TimeCode, default: tuple[float, float, float]) -> np.ndarray:
    colours = UsdGeom.Gprim(prim).GetDisplayColorAttr().Get(time) if prim.IsA(UsdGeom.Gprim) else None
    return np.asarray(colours[0] if colours else default, dtype=np.float64)


def _mesh_arrays(mesh: UsdGeom.Mesh, time: Usd.TimeCode):
    points = mesh.GetPointsAttr().Get(time)
    counts = mesh.GetFaceVertexCountsAttr().Get(time)
    indices = mesh.GetFaceVertexIndicesAttr().Get(time)
    if points is None or counts is None or indices is None:
        return None
    return np.asarray(points, np.float64), np.asarray(counts, np.int64), np.asarray(indices, np.int64)


def stage_geometry(stage: Usd.Stage, time_code: float | None = None) -> StageGeometry:
    """Everything imageable on ``stage`` at ``time_code`` (default: the start time code)."""
    time = Usd.TimeCode(stage.GetStartTimeCode() if time_code is None else time_code)
    xforms = UsdGeom.XformCache(time)
    geometry = StageGeometry()
    predicate = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
    iterator = iter(Usd.PrimRange(stage.GetPseudoRoot(), predicate))
    for prim in iterator:
        imageable = UsdGeom.Imageable(prim)
        if prim.IsA(UsdGeom.Imageable) and imageable.ComputeVisibility(time) == UsdGeom.Tokens.invisible:
            iterator.PruneChildren()
            continue
        if prim.IsA(UsdGeom.Imageable) and imageable.ComputePurpose() in (UsdGeom.Tokens.proxy, UsdGeom.Tokens.guide):
            continue
        world = xforms.GetLocalToWorldTransform(prim)
        if prim.IsA(UsdGeom.PointInstancer):
            _add_instances(UsdGeom.PointInstancer(prim), time, world, geometry)
            iterator.PruneChildren()  # prototypes are drawn through their instances only
        elif prim.IsA(UsdGeom.Points):
            points = UsdGeom.Points(prim).GetPointsAttr().Get(time)
            if points is not None and len(points):
                widths = UsdGeom.Points(prim).GetWidthsAttr().Get(time)
                width = np.asarray(widths, np.float64) if widths is not None and len(widths) else np.full(len(points), 0.01)
                geometry.points.append((_to_world(np.asarray(points, np.float64), world), width))
        elif prim.IsA(UsdGeom.Curves):
            curves = UsdGeom.Curves(prim)
            points, counts = curves.GetPointsAttr().Get(time), curves.GetCurveVertexCountsAttr().Get(time)
            if points is not None and counts is not None and len(points):
                widths = curves.GetWidthsAttr().Get(time)
                width = float(np.mean(widths)) if widths is not None and len(widths) else 0.005
                geometry.polylines.append((_to_world(np.asarray(points, np.float64), world),
                                           np.asarray(counts, np.int64), width))
        elif prim.GetTypeName() == "NrWindField":
            _add_wind_arrows(prim, time, world, geometry)
        elif prim.IsA(UsdGeom.Mesh):
            arrays = _mesh_arrays(UsdGeom.Mesh(prim), time)
            if arrays is not None:
                points, counts, indices = arrays
                geometry.meshes.append((_to_world(points, world), counts, indices, _colour(prim, time, (0.6, 0.6, 0.6))))
    return geometry


def _add_wind_arrows(prim: Usd.Prim, time: Usd.TimeCode, world: Gf.Matrix4d, geometry: StageGeometry) -> None:
    """One arrow per cell of an NrWindField: from the cell centre along ``vel``; the session's fastest is 0.8 cells long."""
    velocity = prim.GetAttribute("vel").Get(time)
    dimensions, origin, spacing = (prim.GetAttribute(name).Get() for name in ("dimensions", "origin", "spacing"))
    if velocity is None or dimensions is None or origin is None or spacing is None or not len(velocity):
        return
    nx, ny, nz = (int(n) for n in dimensions)
    velocity, spacing = np.asarray(velocity, np.float64), np.asarray(spacing, np.float64)
    if len(velocity) != nx * ny * nz:
        return  # nrusd check reports the mismatch
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")  # x fastest, as the cells
    centres = np.asarray(origin, np.float64) + np.column_stack([i.ravel(), j.ravel(), k.ravel()]) * spacing
    # one scale for the whole session, so calm frames look calm: the fastest cell of up to 50 sampled frames
    samples = prim.GetAttribute("vel").GetTimeSamples()
    chosen = samples[:: max(1, len(samples) // 50)] if samples else []
    fastest = max([float(np.linalg.norm(velocity, axis=1).max())]
                  + [float(np.linalg.norm(np.asarray(prim.GetAttribute("vel").Get(t), np.float64), axis=1).max())
                     for t in chosen])
    scale = 0.8 * float(spacing.min()) / fastest if fastest > 0 else 0.0
    tips = centres + velocity * scale
    vertices = np.stack([centres, tips], axis=1).reshape(-1, 3)
    geometry.polylines.append((_to_world(vertices, world), np.full(len(centres), 2, np.int64), 0.05 * float(spacing.min())))


def _add_instances(instancer: UsdGeom.PointInstancer, time: Usd.TimeCode, world: Gf.Matrix4d,
                   geometry: StageGeometry) -> None:
    """Bake every instance of every Mesh prototype into world-space meshes."""
    stage = instancer.GetPrim().GetStage()
    prototypes = instancer.GetPrototypesRel().GetTargets()
    indices = instancer.GetProtoIndicesAttr().Get(time)
    if not prototypes or indices is None:
        return
    transforms = instancer.ComputeInstanceTransformsAtTime(time, time)
    indices = np.asarray(indices, np.int64)
    for proto_index, proto_path in enumerate(prototypes):
        proto_prim = stage.GetPrimAtPath(proto_path)
        chosen = np.nonzero(indices == proto_index)[0]
        if not proto_prim or not len(chosen):
            continue
        for mesh_prim in Usd.PrimRange(proto_prim):
            if not mesh_prim.IsA(UsdGeom.Mesh):
                continue
            arrays = _mesh_arrays(UsdGeom.Mesh(mesh_prim), time)
            if arrays is None:
                continue
            points, counts, face_indices = arrays
            local = np.array(UsdGeom.XformCache(time).ComputeRelativeTransform(mesh_prim, proto_prim)[0])
            points = points @ local[:3, :3] + local[3, :3]
            matrices = np.array([np.array(transforms[int(i)]) for i in chosen]) @ np.array(world)
            baked = np.einsum("pj,kjl->kpl", points, matrices[:, :3, :3]) + matrices[:, None, 3, :3]
            offsets = (np.arange(len(chosen)) * len(points))[:, None]
            geometry.meshes.append((baked.reshape(-1, 3), np.tile(counts, len(chosen)),
                                    (face_indices[None] + offsets).ravel(),
                                    _colour(mesh_prim, time, (0.3, 0.55, 0.25))))
