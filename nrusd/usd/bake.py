"""Game-engine bake layers: skinned tubes (UsdSkel) or point caches from rope and tree curves.

Read: the time-sampled curves of a rope layer (``/Capture/Ropes``,
catmullRom, 'nrusd rope') or an animated tree (``/Tree/Branches``, linear,
'nrusd animate'). Write (default prim first):

ropes, ``skel`` mode::

    /Ropes                 Xform, kind component
      Rope0                SkelRoot, extent time-sampled over the skinned motion
        Skeleton           UsdSkel.Skeleton: a joint chain j0/j1/..., bind and rest pose = frame 0
          Motion           UsdSkel.Animation: time-sampled joint-local translations and rotations
        Tube               Mesh bound to the Skeleton (skel:skeleton; jointIndices / jointWeights
                           primvars, 2 per vertex, elementSize 2; geomBindTransform identity)

ropes, ``points`` mode: ``/Ropes/Rope<i>`` is a Mesh with time-sampled
``points`` and ``extent`` (a point cache).

trees: ``/Tree`` is the SkelRoot holding ``Skeleton``, ``Skeleton/Motion`` and
the ``Branches`` mesh, as 'nrusd skeleton' lays it out (one joint per node); in
``points`` mode ``/Tree`` is an Xform and ``/Tree/Branches`` the point cache.
Point caches carry no normals: a renderer or engine recomputes them per frame.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

from nrusd.deliver.bake import (
    N_INFLUENCES,
    SkinnedTube,
    local_joint_transforms,
    rotation_quaternions,
    skinned_extent,
    skinned_vertices,
)
from nrusd.errors import LayerContentError
from nrusd.usd.layer import LayerProvenance, create_stage, open_stage, save_stage
from nrusd.usd.rope import ROPES_PATH
from nrusd.usd.tree import define_mesh
from nrusd.usd.wind import ANIMATION_PATH

TREE_CURVES_PATH = f"{ANIMATION_PATH}/Branches"
ROPES_BAKE_PATH = "/Ropes"
TREE_BAKE_PATH = "/Tree"
MODES = ("skel", "points")
POINT_CACHE_CHUNK = 32  # frames skinned at once for a tree point cache: bounded memory on big trees


@dataclass(frozen=True)
class BakeSource:
    """Time-sampled curves to bake.

    Parameters
    ----------
    kind : str
        ``"ropes"`` (catmullRom rope curves) or ``"tree"`` (linear branch curves).
    prim_path : str
    points : (F, P, 3) float64
        Curve vertices per time sample, metres.
    curve_vertex_counts : (C,) int64
    widths : (P,) float64 or None
        Curve widths at the first time sample, metres.
    times : (F,) float64
        The time codes of the samples.
    rate : float
        timeCodesPerSecond.
    """

    kind: str
    prim_path: str
    points: np.ndarray
    curve_vertex_counts: np.ndarray
    widths: np.ndarray | None
    times: np.ndarray
    rate: float


def read_bake_source(stage: Usd.Stage) -> BakeSource:
    """The time-sampled rope or branch curves of ``stage``; a LayerContentError naming the layer if there are none."""
    where = stage.GetRootLayer().identifier
    found = []
    for kind, prim_path, curve_type in (("ropes", ROPES_PATH, UsdGeom.Tokens.cubic),
                                        ("tree", TREE_CURVES_PATH, UsdGeom.Tokens.linear)):
        prim = stage.GetPrimAtPath(prim_path)
        if prim and prim.IsA(UsdGeom.BasisCurves):
            found.append((kind, prim_path, curve_type, UsdGeom.BasisCurves(prim)))
    if not found:
        raise LayerContentError(f"{where}: no curves to bake: neither {ROPES_PATH} nor {TREE_CURVES_PATH} "
                                "is BasisCurves")
    if len(found) > 1:
        raise LayerContentError(f"{where}: holds both {ROPES_PATH} and {TREE_CURVES_PATH}; "
                                "bake each from its own layer")
    kind, prim_path, curve_type, curves = found[0]
    times = np.asarray(curves.GetPointsAttr().GetTimeSamples(), dtype=np.float64)
    if len(times) == 0:
        raise LayerContentError(f"{where}: {prim_path} holds static curves only (no time samples), so there is no "
                                "motion to bake")
    if curves.GetTypeAttr().Get() != curve_type or (
            kind == "ropes" and curves.GetBasisAttr().Get() != UsdGeom.Tokens.catmullRom):
        raise LayerContentError(f"{where}: {prim_path} must be {'catmullRom cubic' if kind == 'ropes' else 'linear'} "
                                f"curves, got {curves.GetTypeAttr().Get()} {curves.GetBasisAttr().Get()}")
    counts = np.asarray(curves.GetCurveVertexCountsAttr().Get(), dtype=np.int64)
    frames = [np.asarray(curves.GetPointsAttr().Get(time), dtype=np.float64) for time in times]
    if len(counts) == 0 or any(frame.shape != (int(counts.sum()), 3) for frame in frames):
        raise LayerContentError(f"{where}: {prim_path}: the points do not match the curve vertex counts at every time")
    points = np.stack(frames)
    if not np.isfinite(points).all():
        raise LayerContentError(f"{where}: {prim_path}: curve points contain NaN or inf")
    widths = curves.GetWidthsAttr().Get(times[0])
    widths = None if widths is None or len(widths) != points.shape[1] else np.asarray(widths, dtype=np.float64)
    return BakeSource(kind, prim_path, points, counts, widths, times, float(stage.GetTimeCodesPerSecond()))


def _matrices(rotations: np.ndarray, translations: np.ndarray) -> Vt.Matrix4dArray:
    """Gf matrices (row vectors, translation in the last row) of column-convention rotations and positions."""
    matrices = np.zeros(rotations.shape[:-2] + (4, 4))
    matrices[..., :3, :3] = np.swapaxes(rotations, -1, -2)
    matrices[..., 3, :3] = translations
    matrices[..., 3, 3] = 1.0
    return Vt.Matrix4dArray.FromNumpy(matrices)


def _joint_paths(parent: np.ndarray) -> list[str]:
    """UsdSkel joint paths ``j0/j1/...`` from the parents (each parent listed before its children)."""
    paths: list[str] = []
    for joint, up in enumerate(parent):
        paths.append(f"j{joint}" if up < 0 else f"{paths[up]}/j{joint}")
    return paths


def _set_samples(layer: Sdf.Layer, attr: Usd.Attribute, times: np.ndarray, values, to_vt) -> None:
    with Sdf.ChangeBlock():
        for time, value in zip(times, values):
            layer.SetTimeSample(attr.GetPath(), float(time), to_vt(value))


def _check_tube(root_path: str, tube: SkinnedTube, times: np.ndarray) -> None:
    """Refuse a bake whose arrays disagree, before anything is authored."""
    mesh = tube.mesh
    if mesh.n_vertices == 0:
        raise LayerContentError(f"{root_path}: the tube has no vertices")
    motion_shape = (len(times), tube.n_joints, 3)
    if tube.rotations.shape != motion_shape + (3,) or tube.translations.shape != motion_shape:
        raise LayerContentError(f"{root_path}: joint motion must cover {len(times)} frames of {tube.n_joints} joints")
    if mesh.joint_indices.shape != (mesh.n_vertices, N_INFLUENCES) or mesh.joint_indices.min() < 0 \
            or mesh.joint_indices.max() >= tube.n_joints:
        raise LayerContentError(f"{root_path}: joint indices reach outside the {tube.n_joints} joints")
    if np.any(tube.parent >= np.arange(tube.n_joints)):
        raise LayerContentError(f"{root_path}: every joint's parent must come before it")
    if not (np.isfinite(tube.rotations).all() and np.isfinite(tube.translations).all()):
        raise LayerContentError(f"{root_path}: joint motion contains NaN or inf")


def _define_tube_mesh(stage: Usd.Stage, mesh_path: str, tube: SkinnedTube, with_normals: bool) -> UsdGeom.Mesh:
    mesh = tube.mesh
    prim = define_mesh(stage, mesh_path, mesh.points, mesh.face_vertex_counts, mesh.face_vertex_indices,
                       normals=mesh.normals if with_normals else None)
    UsdGeom.PrimvarsAPI(prim).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
        Vt.Vec2fArray.FromNumpy(mesh.uvs))
    return prim


def define_skinned_tube(stage: Usd.Stage, root_path: str, mesh_name: str, tube: SkinnedTube,
                        times: np.ndarray) -> UsdSkel.Root:
    """Author a SkelRoot with Skeleton, SkelAnimation and the skinned tube Mesh (layout in the module notes).

    Parameters
    ----------
    root_path : str
        The SkelRoot prim (defined here unless it is already one).
    mesh_name : str
        Name of the Mesh under the SkelRoot.
    tube : SkinnedTube
        ``nrusd.deliver.bake.bake_rope`` / ``bake_tree`` output; frame 0 is the bind pose.
    times : (F,) float
        Time code of every frame.
    """
    _check_tube(root_path, tube, times)
    layer = stage.GetEditTarget().GetLayer()
    root = UsdSkel.Root.Define(stage, root_path)
    joints = _joint_paths(tube.parent)
    local_rotations, local_translations = local_joint_transforms(tube.rotations, tube.translations, tube.parent)

    skeleton = UsdSkel.Skeleton.Define(stage, f"{root_path}/Skeleton")
    skeleton.CreateJointsAttr(joints)
    skeleton.CreateJointNamesAttr([path.rsplit("/", 1)[-1] for path in joints])
    skeleton.CreateBindTransformsAttr(_matrices(tube.rotations[0], tube.translations[0]))
    skeleton.CreateRestTransformsAttr(_matrices(local_rotations[0], local_translations[0]))
    positions = tube.translations.reshape(-1, 3)
    skeleton.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([positions.min(0), positions.max(0)])))

    animation = UsdSkel.Animation.Define(stage, f"{root_path}/Skeleton/Motion")
    animation.CreateJointsAttr(joints)
    animation.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * tube.n_joints))
    _set_samples(layer, animation.CreateTranslationsAttr(), times, local_translations, Vt.Vec3fArray.FromNumpy)
    quaternions = rotation_quaternions(local_rotations).astype(np.float32)
    _set_samples(layer, animation.CreateRotationsAttr(), times, quaternions, Vt.QuatfArray.FromNumpy)
    UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets([animation.GetPath()])

    mesh = _define_tube_mesh(stage, f"{root_path}/{mesh_name}", tube, with_normals=True)
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
    indices, weights = tube.mesh.joint_indices.reshape(-1), tube.mesh.joint_weights.reshape(-1)
    binding.CreateJointIndicesPrimvar(False, N_INFLUENCES).Set(Vt.IntArray.FromNumpy(indices))
    binding.CreateJointWeightsPrimvar(False, N_INFLUENCES).Set(Vt.FloatArray.FromNumpy(weights))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    _set_samples(layer, root.CreateExtentAttr(), times, skinned_extent(tube), Vt.Vec3fArray.FromNumpy)
    return root


def define_point_cache(stage: Usd.Stage, mesh_path: str, tube: SkinnedTube, times: np.ndarray) -> UsdGeom.Mesh:
    """Author the tube as a Mesh with time-sampled points and extent.

    The points are the exact per-frame sweep where the bake has one (ropes),
    else the linear-blend-skinned tube (trees), so a point cache plays what
    the skeleton would.
    """
    _check_tube(mesh_path, tube, times)
    layer = stage.GetEditTarget().GetLayer()
    mesh = _define_tube_mesh(stage, mesh_path, tube, with_normals=False)
    points_attr, extent_attr = mesh.GetPointsAttr(), mesh.GetExtentAttr()
    points_attr.Clear()
    extent_attr.Clear()
    for start in range(0, len(times), POINT_CACHE_CHUNK):
        frames = slice(start, start + POINT_CACHE_CHUNK)
        points = tube.swept[frames] if tube.swept is not None else skinned_vertices(tube, frames)
        _set_samples(layer, points_attr, times[frames], points, Vt.Vec3fArray.FromNumpy)
        _set_samples(layer, extent_attr, times[frames], np.stack([points.min(axis=1), points.max(axis=1)], axis=1),
                     Vt.Vec3fArray.FromNumpy)
    return mesh


def write_bake_layer(output_path: str | os.PathLike, kind: str, tubes: list[SkinnedTube], mode: str,
                     times: np.ndarray, rate: float, provenance: LayerProvenance) -> Path:
    """Write the bake of ``tubes`` (one per rope, or the one tree) atomically; returns the path.

    Parameters
    ----------
    kind : str
        ``"ropes"`` or ``"tree"`` (see the module notes for each layout).
    mode : str
        ``"skel"`` (UsdSkel) or ``"points"`` (point cache).
    times : (F,) float
        Time codes of the frames (those of the source curves).
    """
    if mode not in MODES or kind not in ("ropes", "tree") or not tubes or (kind == "tree" and len(tubes) != 1):
        raise LayerContentError(f"cannot bake {len(tubes)} {kind} tube(s) in mode {mode!r}")
    root_path = ROPES_BAKE_PATH if kind == "ropes" else TREE_BAKE_PATH
    root_type = "SkelRoot" if kind == "tree" and mode == "skel" else "Xform"
    stage = create_stage(output_path, rate=rate, start=float(times[0]), end=float(times[-1]), provenance=provenance,
                         default_prim=root_path.strip("/"), root_type=root_type)
    for index, tube in enumerate(tubes):
        if kind == "tree" and mode == "skel":
            define_skinned_tube(stage, root_path, "Branches", tube, times)
        elif kind == "tree":
            define_point_cache(stage, f"{root_path}/Branches", tube, times)
        elif mode == "skel":
            define_skinned_tube(stage, f"{root_path}/Rope{index}", "Tube", tube, times)
        else:
            define_point_cache(stage, f"{root_path}/Rope{index}", tube, times)
    return save_stage(stage, output_path)


def skinned_mesh_paths(stage: Usd.Stage) -> list[str]:
    """Paths of every Mesh with a bound skeleton (UsdSkel.BindingAPI with skel:skeleton)."""
    return [str(prim.GetPath()) for prim in stage.Traverse()
            if prim.IsA(UsdGeom.Mesh) and prim.HasAPI(UsdSkel.BindingAPI)
            and UsdSkel.BindingAPI(prim).GetSkeletonRel().GetTargets()]


def skinning_gap(path: str | os.PathLike, tubes: list[SkinnedTube], times: np.ndarray, frames: list[int]) -> float:
    """Largest distance (m) between UsdSkel's skinning of a written bake and :func:`nrusd.deliver.bake.skin_points`.

    ``tubes`` are in the order their meshes were written, ``times`` the time
    codes of their frames; ``frames`` index the frames to compare.
    """
    stage = open_stage(path)
    paths = skinned_mesh_paths(stage)
    if len(paths) != len(tubes):
        raise LayerContentError(f"{path}: {len(paths)} skinned meshes for {len(tubes)} bakes")
    return max(float(np.abs(compute_skinned_points(stage, mesh_path, np.asarray(times)[frames])
                            - skinned_vertices(tube, frames)).max()) for mesh_path, tube in zip(paths, tubes))


def compute_skinned_points(stage: Usd.Stage, mesh_path: str, times) -> np.ndarray:
    """(T, V, 3) points of a skinned Mesh as UsdSkel evaluates them (UsdSkel.Cache), in world space.

    The independent check of :func:`nrusd.deliver.bake.skin_points`.
    """
    prim = stage.GetPrimAtPath(mesh_path)
    root = UsdSkel.Root.Find(prim) if prim else None
    if not root:
        raise LayerContentError(f"{stage.GetRootLayer().identifier}: {mesh_path} is not a mesh under a SkelRoot")
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    skinning = cache.GetSkinningQuery(prim)
    skeleton = UsdSkel.BindingAPI(prim).GetSkeletonRel().GetTargets()
    if not skinning or not skeleton:
        raise LayerContentError(f"{stage.GetRootLayer().identifier}: {mesh_path} has no skinning binding")
    skeleton_query = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath(skeleton[0])))
    xform_cache = UsdGeom.XformCache()
    result = []
    for time in times:
        xform_cache.SetTime(time)
        points = UsdGeom.Mesh(prim).GetPointsAttr().Get(time)
        transforms = skeleton_query.ComputeSkinningTransforms(time)
        if not skinning.ComputeSkinnedPoints(transforms, points, time):
            raise LayerContentError(f"{mesh_path}: UsdSkel could not skin the points at time {time}")
        to_world = np.array(xform_cache.GetLocalToWorldTransform(skeleton_query.GetPrim()))
        result.append(np.asarray(points, dtype=np.float64) @ to_world[:3, :3] + to_world[3, :3])
    return np.stack(result)
