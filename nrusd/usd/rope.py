"""Rope and ribbon layers: time-sampled ``BasisCurves`` (catmullRom) and an optional textured Mesh strip.

Prims: ``/Capture/Ropes`` -- one BasisCurves prim holding every rope,
``basis = catmullRom``, ``wrap = pinned``, time-sampled ``points`` and
``widths`` (and ``normals`` for ribbons); ``/Capture/RibbonStrip`` -- a Mesh
strip with ``primvars:st`` for lace / fish-flag textures (3.5), bound to a
UsdPreviewSurface material when a texture file is given.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdShade, Vt

from nrusd.capture.model import CaptureMeta, LabeledTraces, UnlabeledFrames
from nrusd.errors import LayerContentError
from nrusd.usd.capture_api import apply_capture_meta
from nrusd.usd.curves import define_curves, read_curves
from nrusd.usd.layer import LayerProvenance, create_stage, save_stage
from nrusd.usd.layers import CAPTURE_PATH, TRACES_PATH, UNUSED_PATH
from nrusd.usd.points import define_markers, define_traces

ROPES_PATH = "/Capture/Ropes"
RIBBON_STRIP_PATH = "/Capture/RibbonStrip"
ACTOR_PATH = "/Capture/Actor"
MATERIAL_PATH = "/Capture/Looks/RibbonMaterial"


def define_rope_curves(
    stage: Usd.Stage,
    prim_path: str,
    points: np.ndarray,
    curve_vertex_counts: np.ndarray,
    widths: np.ndarray,
    normals: np.ndarray | None = None,
) -> UsdGeom.BasisCurves:
    """Author rope curves: catmullRom, pinned, time-sampled points and widths (and normals for ribbons).

    Parameters
    ----------
    points : (F, P, 3) float
        Curve vertices per frame (``nrusd.rope.curves.rope_curves``), metres.
    curve_vertex_counts : (C,) int
    widths : (C,) float
        Rope diameter or ribbon width of each curve, metres; authored per vertex and frame.
    normals : (F, P, 3) float or None
        Ribbon normals.
    """
    points = np.asarray(points, dtype=np.float64)
    counts = np.asarray(curve_vertex_counts, dtype=np.int64)
    widths = np.asarray(widths, dtype=np.float64)
    if widths.shape != counts.shape or not (np.isfinite(widths) & (widths > 0)).all():
        raise LayerContentError(f"{prim_path}: need one positive width per curve ({counts.shape}), got {widths.shape}")
    per_vertex = np.broadcast_to(np.repeat(widths, counts)[None], points.shape[:2]) if points.ndim == 3 else None
    return define_curves(stage, prim_path, points, counts, widths=per_vertex, normals=normals,
                         basis=UsdGeom.Tokens.catmullRom, wrap=UsdGeom.Tokens.pinned, time_sampled=True)


def _bind_texture(stage: Usd.Stage, mesh: UsdGeom.Mesh, texture: str) -> None:
    """A UsdPreviewSurface material reading ``texture`` through ``primvars:st``, bound to ``mesh``."""
    material = UsdShade.Material.Define(stage, MATERIAL_PATH)
    surface = UsdShade.Shader.Define(stage, MATERIAL_PATH + "/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    reader = UsdShade.Shader.Define(stage, MATERIAL_PATH + "/StReader")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    image = UsdShade.Shader.Define(stage, MATERIAL_PATH + "/Texture")
    image.CreateIdAttr("UsdUVTexture")
    image.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(texture)
    image.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
    image.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    image.CreateOutput("a", Sdf.ValueTypeNames.Float)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(image.ConnectableAPI(), "rgb")
    surface.CreateInput("opacity", Sdf.ValueTypeNames.Float).ConnectToSource(image.ConnectableAPI(), "a")
    surface.CreateInput("opacityThreshold", Sdf.ValueTypeNames.Float).Set(0.5)  # lace: holes cut out, not blended
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def define_ribbon_strip(
    stage: Usd.Stage,
    prim_path: str,
    vertices: np.ndarray,
    face_vertex_counts: np.ndarray,
    face_vertex_indices: np.ndarray,
    uvs: np.ndarray,
    texture: str | None = None,
) -> UsdGeom.Mesh:
    """Author a time-sampled, double-sided Mesh strip with vertex ``primvars:st``.

    ``vertices (F, V, 3)``, ``face_vertex_counts (Q,)``, ``face_vertex_indices (sum counts,)``,
    ``uvs (V, 2)`` as returned by ``nrusd.rope.curves.ribbon_strip``.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    counts = np.asarray(face_vertex_counts, dtype=np.int64)
    indices = np.asarray(face_vertex_indices, dtype=np.int64)
    uvs = np.asarray(uvs, dtype=np.float64)
    n_vertices = vertices.shape[1] if vertices.ndim == 3 else -1
    if vertices.ndim != 3 or vertices.shape[2] != 3 or not np.isfinite(vertices).all():
        raise LayerContentError(f"{prim_path}: strip vertices must be finite (F, V, 3), got {vertices.shape}")
    if counts.sum() != len(indices) or (len(indices) and (indices.min() < 0 or indices.max() >= n_vertices)):
        raise LayerContentError(f"{prim_path}: face counts and indices do not describe faces over {n_vertices} vertices")
    if uvs.shape != (n_vertices, 2):
        raise LayerContentError(f"{prim_path}: uvs must have shape ({n_vertices}, 2), got {uvs.shape}")
    mesh = UsdGeom.Mesh.Define(stage, prim_path)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateDoubleSidedAttr(True)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts.astype(np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(indices.astype(np.int32)))
    attr = mesh.CreatePointsAttr()
    layer, start = stage.GetEditTarget().GetLayer(), stage.GetStartTimeCode()
    with Sdf.ChangeBlock():
        for i, frame in enumerate(vertices):
            layer.SetTimeSample(attr.GetPath(), start + i, Vt.Vec3fArray.FromNumpy(frame))
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
    st.Set(Vt.Vec2fArray.FromNumpy(uvs.astype(np.float32)))
    flat = vertices.reshape(-1, 3)
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([flat.min(0), flat.max(0)])))
    if texture:
        _bind_texture(stage, mesh, texture)
    return mesh


def write_rope_layer(
    output_path: str | os.PathLike,
    points: np.ndarray,
    curve_vertex_counts: np.ndarray,
    widths: np.ndarray,
    provenance: LayerProvenance,
    *,
    meta: CaptureMeta,
    normals: np.ndarray | None = None,
    strip: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
    texture: str | None = None,
    sublayers: tuple[str, ...] = (),
    traces: LabeledTraces | None = None,
    per_trace: dict[str, np.ndarray] | None = None,
    unused: UnlabeledFrames | None = None,
    actor_traces: LabeledTraces | None = None,
):
    """Write ``/Capture/Ropes`` (and ``/Capture/RibbonStrip`` with ``strip``) atomically; returns the path.

    ``strip`` is the 4-tuple of ``nrusd.rope.curves.ribbon_strip``; ``texture``
    an image path for its material, relative to the output layer. The rope
    chain's result ('nrusd rope') also goes here: ``traces`` (with its
    ``per_trace`` arrays) as ``/Capture/Traces``, ``unused`` as
    ``/Capture/Unused`` and ``actor_traces`` as ``/Capture/Actor``.
    """
    if texture and not (Path(output_path).resolve().parent / texture).is_file():
        raise LayerContentError(f"{output_path}: texture {texture} not found (paths are relative to the output layer)")
    n_frames = np.asarray(points).shape[0]
    stage = create_stage(output_path, rate=meta.rate, start=0, end=n_frames - 1, provenance=provenance,
                         sublayers=sublayers)
    apply_capture_meta(stage.GetPrimAtPath(CAPTURE_PATH), meta)
    if traces is not None:
        define_traces(stage, TRACES_PATH, traces, per_trace=per_trace)
    if unused is not None:
        define_markers(stage, UNUSED_PATH, unused)
    define_rope_curves(stage, ROPES_PATH, points, curve_vertex_counts, widths, normals)
    if strip is not None:
        define_ribbon_strip(stage, RIBBON_STRIP_PATH, *strip, texture=texture)
    if actor_traces is not None:
        define_traces(stage, ACTOR_PATH, actor_traces)
    return save_stage(stage, output_path)


def read_rope_curves(stage: Usd.Stage, prim_path: str = ROPES_PATH) -> tuple[np.ndarray, np.ndarray]:
    """(points (F, P, 3), curve_vertex_counts (C,)) of a rope layer's curves."""
    return read_curves(stage, prim_path)
