"""The captured tree as UsdSkel: a Skeleton from the marker MST, its SkelAnimation, skinned branch tubes (2.4, 2.5).

Layout under the ``SkelRoot`` default prim ``/Tree``:

* ``/Tree/Skeleton`` -- ``UsdSkel.Skeleton``, one joint per marker named
  after the marker (made a valid identifier; the original names are kept in
  ``nrusd:markerNames``), parents before children. ``bindTransforms`` are
  world-space translations to the markers' representative positions,
  ``restTransforms`` the same pose in joint-local space.
* ``/Tree/Skeleton/Motion`` -- ``UsdSkel.Animation`` replaying the capture:
  time-sampled joint-local translations per frame, identity rotations and
  unit scales. The markers give positions, not orientations, so joints
  translate only; the tubes bend because each ring is skinned to the two
  markers around it (:mod:`nrusd.tree.tubes`). A marker's gaps are filled for
  playback by linear interpolation in time between its nearest samples and
  held constant before its first and after its last sample; the
  ``nrusd:filledSamples`` count says how many were filled.
* ``/Tree/Branches`` -- the tube ``Mesh`` with ``UsdSkel.BindingAPI``:
  ``skel:skeleton``, joint indices and weights (2 per vertex), normals and
  ``primvars:st``.
"""
from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt

from nrusd.errors import LayerContentError
from nrusd.tree.skeleton import joint_order
from nrusd.tree.tubes import N_INFLUENCES, TubeMesh
from nrusd.usd.tree import define_mesh

SKEL_ROOT_PATH = "/Tree"
SKELETON_PATH = "/Tree/Skeleton"
ANIMATION_PATH = "/Tree/Skeleton/Motion"
BRANCHES_PATH = "/Tree/Branches"


def _joint_paths(names: list[str], parent: np.ndarray, order: np.ndarray) -> list[str]:
    """UsdSkel joint paths ``root/child/...`` with every element a valid, sibling-unique identifier."""
    element = [Tf.MakeValidIdentifier(name) for name in names]
    seen: dict[str, int] = {}
    for index, name in enumerate(element):  # two markers with one sanitised name would make one joint path
        count = seen.get(name, 0)
        seen[name] = count + 1
        if count:
            element[index] = f"{name}_{count}"
    paths: dict[int, str] = {}
    for column in order:
        paths[int(column)] = element[column] if parent[column] < 0 else f"{paths[int(parent[column])]}/{element[column]}"
    return [paths[int(column)] for column in order]


def fill_for_playback(positions: np.ndarray) -> tuple[np.ndarray, int]:
    """Gaps filled by linear interpolation in time, held before the first / after the last sample.

    Parameters
    ----------
    positions : (F, M, 3) float, NaN gaps; every marker has at least one sample.

    Returns
    -------
    (F, M, 3) float64 without NaN, and the number of filled samples.
    """
    filled = positions.copy()
    frames = np.arange(len(positions))
    missing = np.isnan(positions[..., 0])
    for column in np.flatnonzero(missing.any(axis=0)):
        seen = ~missing[:, column]
        if not seen.any():
            raise LayerContentError(f"marker column {column} has no sample to animate")
        for axis in range(3):
            filled[:, column, axis] = np.interp(frames, frames[seen], positions[seen, column, axis])
    return filled, int(missing.sum())


def _translations(matrix_positions: np.ndarray) -> Vt.Matrix4dArray:
    matrices = []
    for position in matrix_positions:
        matrix = Gf.Matrix4d(1.0)
        matrix.SetTranslateOnly(Gf.Vec3d(*map(float, position)))
        matrices.append(matrix)
    return Vt.Matrix4dArray(matrices)


def define_skeleton(
    stage: Usd.Stage,
    names: list[str],
    parent: np.ndarray,
    root: int,
    rest: np.ndarray,
    positions: np.ndarray,
    tubes: TubeMesh | None = None,
) -> UsdSkel.Skeleton:
    """Author Skeleton, SkelAnimation and (optionally) the skinned tube mesh under the ``SkelRoot`` ``/Tree``.

    Parameters
    ----------
    stage : Usd.Stage
        Its default prim must be ``/Tree``, typed ``SkelRoot``; its time codes span the frames.
    names : list of M str
        Marker names, one joint each.
    parent : (M,) int
        Parent marker column, -1 for ``root`` only.
    rest : (M, 3) float
        Bind pose: the markers' representative positions, metres.
    positions : (F, M, 3) float
        Captured motion, NaN gaps (filled for playback, see the module notes).
    tubes : TubeMesh, optional
        Geometry whose ``joint_indices`` are **joint** indices (breadth-first order, see :func:`nrusd.tree.skeleton.joint_order`).
    """
    n_markers = len(names)
    parent = np.asarray(parent, dtype=np.int64)
    rest = np.asarray(rest, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64)
    if parent.shape != (n_markers,) or rest.shape != (n_markers, 3) or positions.ndim != 3 or positions.shape[1:] != (n_markers, 3):
        raise LayerContentError(f"{SKELETON_PATH}: names, parent (M,), rest (M, 3) and positions (F, M, 3) disagree")
    if not np.isfinite(rest).all():
        raise LayerContentError(f"{SKELETON_PATH}: representative positions contain NaN or inf")
    start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    if int(round(end - start)) + 1 != len(positions):
        raise LayerContentError(f"{SKELETON_PATH}: stage spans {int(round(end - start)) + 1} time codes, motion has {len(positions)} frames")
    root_prim = stage.GetPrimAtPath(SKEL_ROOT_PATH)
    if not root_prim or root_prim.GetTypeName() != "SkelRoot":
        raise LayerContentError(f"{SKEL_ROOT_PATH} must be a SkelRoot prim")
    if tubes is not None and tubes.n_vertices and (tubes.joint_indices.max() >= n_markers or tubes.joint_indices.min() < 0):
        raise LayerContentError(f"{BRANCHES_PATH}: joint indices reach outside the {n_markers} joints")
    order = joint_order(parent, root)
    motion, n_filled = fill_for_playback(positions)
    joints = _joint_paths(list(names), parent, order)

    skeleton = UsdSkel.Skeleton.Define(stage, SKELETON_PATH)
    skeleton.CreateJointsAttr(joints)
    skeleton.CreateJointNamesAttr([path.rsplit("/", 1)[-1] for path in joints])
    skeleton.CreateBindTransformsAttr(_translations(rest[order]))
    parent_rest = np.where((parent[order] >= 0)[:, None], rest[np.maximum(parent[order], 0)], 0.0)
    skeleton.CreateRestTransformsAttr(_translations(rest[order] - parent_rest))
    skeleton.GetPrim().CreateAttribute("nrusd:markerNames", Sdf.ValueTypeNames.StringArray, custom=False).Set(
        [names[column] for column in order])
    lo, hi = np.minimum(motion.min(axis=(0, 1)), rest.min(0)), np.maximum(motion.max(axis=(0, 1)), rest.max(0))
    skeleton.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([lo, hi])))

    animation = UsdSkel.Animation.Define(stage, ANIMATION_PATH)
    animation.CreateJointsAttr(joints)
    animation.CreateRotationsAttr(Vt.QuatfArray([Gf.Quatf(1.0)] * n_markers))
    animation.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * n_markers))
    translations = animation.CreateTranslationsAttr()
    ordered = motion[:, order]
    parent_motion = np.where((parent[order] >= 0)[None, :, None], motion[:, np.maximum(parent[order], 0)], 0.0)
    local = ordered - parent_motion
    layer = stage.GetEditTarget().GetLayer()
    with Sdf.ChangeBlock():
        for frame, values in enumerate(local):
            layer.SetTimeSample(translations.GetPath(), start + frame, Vt.Vec3fArray.FromNumpy(values))
    animation.GetPrim().CreateAttribute("nrusd:filledSamples", Sdf.ValueTypeNames.Int, custom=False).Set(n_filled)
    UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets([animation.GetPath()])

    if tubes is not None and tubes.n_vertices:
        mesh = define_mesh(stage, BRANCHES_PATH, tubes.points, tubes.face_vertex_counts, tubes.face_vertex_indices,
                           normals=tubes.normals)
        UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
            Vt.Vec2fArray.FromNumpy(tubes.uvs))
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
        binding.CreateJointIndicesPrimvar(False, N_INFLUENCES).Set(Vt.IntArray.FromNumpy(tubes.joint_indices.reshape(-1)))
        binding.CreateJointWeightsPrimvar(False, N_INFLUENCES).Set(Vt.FloatArray.FromNumpy(tubes.joint_weights.reshape(-1)))
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    return skeleton


def read_skeleton(stage: Usd.Stage) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(marker names in joint order, (M,) parent joint index, (M, 3) bind positions) of ``/Tree/Skeleton``."""
    prim = stage.GetPrimAtPath(SKELETON_PATH)
    if not prim or not prim.IsA(UsdSkel.Skeleton):
        raise LayerContentError(f"{stage.GetRootLayer().identifier}: no Skeleton at {SKELETON_PATH}")
    skeleton = UsdSkel.Skeleton(prim)
    topology = UsdSkel.Topology(skeleton.GetJointsAttr().Get())
    bind = np.array([np.array(matrix.ExtractTranslation()) for matrix in skeleton.GetBindTransformsAttr().Get()])
    names = list(prim.GetAttribute("nrusd:markerNames").Get())
    return names, np.asarray(topology.GetParentIndices(), dtype=np.int64), bind
