"""The tree layer: branches as curves and tubes, leaves as instanced prototypes, shape variants.

Layout (``/Tree`` is the default prim, an Xform of kind component)::

    /Tree                      variant set "shape" = reconstruction | excurrent | ...
      Branches                 BasisCurves, one curve per chain base -> tip, widths = 2 r
      BranchMesh               Mesh tubes swept along the same chains (nrusd.tree.tubes)
      Leaves                   PointInstancer (or a plain Mesh per prototype with mesh_leaves)
        Prototypes/<name>      leaf Mesh prototypes, each with its display colour
      Flowers, Fruits          more PointInstancers (ch. 5 growth levels), when given
      CapturedTips             Points (purpose guide): the recorded tips the crown grew from

Every variant holds the whole tree, so one selection switches the shape
(Figs. 4.13-4.16: excurrent, decurrent, willow, wind-bent from one capture).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

import numpy as np
from pxr import Sdf, Usd, UsdGeom, Vt

from nrusd.errors import LayerContentError, ParameterError
from nrusd.tree.leaves import BARK_BROWN, Instances, bake_instances
from nrusd.tree.model import TreeStructure
from nrusd.tree.tubes import TubeMesh
from nrusd.usd.curves import define_curves, read_curves
from nrusd.usd.layer import LayerProvenance, create_stage, save_stage

TREE_PATH = "/Tree"
SHAPE_VARIANT_SET = "shape"
TIP_WIDTH = 0.014  # m: the 14 mm markers on the tips
MIN_WIDTH = 1e-4  # m: a curve width must be positive to render


@dataclass(frozen=True)
class TreeGeometry:
    """Everything one shape variant of a tree holds.

    Parameters
    ----------
    tree : TreeStructure
        Nodes in metres, radii in metres (0 gets ``MIN_WIDTH``).
    instances : dict of str -> Instances
        PointInstancer prim name (``Leaves``, ``Flowers``, ``Fruits``) to instances.
    tubes : TubeMesh or None
        Branch tube mesh (``nrusd.tree.tubes.sweep_tubes``) for ``BranchMesh``.
    curve_colours : (C, 3) float or None
        Display colour per chain of ``tree.branches()`` (growth level, 5.3.4); default bark brown.
    captured_tips : (K, 3) float or None
        The recorded tips, written as guide points.
    """

    tree: TreeStructure
    instances: dict[str, Instances] = field(default_factory=dict)
    tubes: TubeMesh | None = None
    curve_colours: np.ndarray | None = None
    captured_tips: np.ndarray | None = None


def _check_name(name: str, what: str, pattern: str = r"[A-Za-z_][A-Za-z0-9_]*") -> None:
    if not re.fullmatch(pattern, name):
        raise ParameterError(f"{what} {name!r} is not a valid USD prim name")


def _colour(prim_schema, colours, interpolation=UsdGeom.Tokens.constant) -> None:
    primvar = UsdGeom.PrimvarsAPI(prim_schema).CreatePrimvar(
        "displayColor", Sdf.ValueTypeNames.Color3fArray, interpolation)
    primvar.Set(Vt.Vec3fArray.FromNumpy(np.asarray(colours, dtype=np.float32).reshape(-1, 3)))


def define_mesh(stage: Usd.Stage, prim_path: str, points, counts, indices, colour=None, *, normals=None,
                double_sided: bool = False) -> UsdGeom.Mesh:
    """Author a polygon Mesh (no subdivision) with its extent; nothing is authored if ``points`` are bad.

    Parameters
    ----------
    points : (P, 3) float
        Vertex positions, metres; must be non-empty and finite.
    counts : (K,) int
        Vertices of each face.
    indices : (sum(counts),) int
        Face vertex indices into ``points``.
    colour : (3,) float or None
        Constant ``displayColor``; None authors none (a skinned mesh takes its look downstream).
    normals : (P, 3) float or None
        Vertex-interpolated normals.
    double_sided : bool
        Leaves are seen from both sides.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0 or not np.isfinite(points).all():
        raise LayerContentError(f"{prim_path}: mesh points are empty or not finite")
    mesh = UsdGeom.Mesh.Define(stage, prim_path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(indices, dtype=np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    if normals is not None:
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(normals, dtype=np.float64)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(0), points.max(0)])))
    if colour is not None:
        _colour(mesh, colour)
    if double_sided:
        mesh.CreateDoubleSidedAttr(True)
    return mesh


def define_instances(stage: Usd.Stage, prim_path: str, instances: Instances, *, as_mesh: bool = False) -> Usd.Prim:
    """Author ``instances`` as a PointInstancer with Mesh prototypes, or baked into plain Meshes.

    The PointInstancer's prototypes live under ``<prim_path>/Prototypes``;
    with ``as_mesh`` ``prim_path`` is an Xform holding one Mesh per prototype.
    """
    for proto in instances.prototypes:
        _check_name(proto.name, "prototype")
    n = instances.n_instances
    if not (instances.positions.shape == (n, 3) and instances.orientations.shape == (n, 4)
            and instances.scales.shape == (n, 3) and instances.proto_indices.shape == (n,)):
        raise LayerContentError(f"{prim_path}: instance arrays disagree in length")
    if n and (instances.proto_indices.min() < 0 or instances.proto_indices.max() >= len(instances.prototypes)):
        raise LayerContentError(f"{prim_path}: a prototype index is out of range")
    if as_mesh:
        group = UsdGeom.Xform.Define(stage, prim_path)
        for proto, points, counts, indices in bake_instances(instances):
            define_mesh(stage, f"{prim_path}/{proto.name}", points, counts, indices, proto.colour, double_sided=True)
        return group.GetPrim()
    instancer = UsdGeom.PointInstancer.Define(stage, prim_path)
    UsdGeom.Scope.Define(stage, f"{prim_path}/Prototypes")
    targets = []
    for proto in instances.prototypes:
        path = f"{prim_path}/Prototypes/{proto.name}"
        define_mesh(stage, path, proto.points, proto.face_vertex_counts, proto.face_vertex_indices, proto.colour,
                    double_sided=True)
        targets.append(Sdf.Path(path))
    instancer.CreatePrototypesRel().SetTargets(targets)
    instancer.CreateProtoIndicesAttr(Vt.IntArray.FromNumpy(instances.proto_indices.astype(np.int32)))
    instancer.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(instances.positions))
    instancer.CreateOrientationsAttr(Vt.QuathArray.FromNumpy(instances.orientations.astype(np.float16)))
    instancer.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(instances.scales))
    extent = instancer.ComputeExtentAtTime(Usd.TimeCode.Default(), Usd.TimeCode.Default())
    if extent is not None and len(extent) == 2:
        instancer.CreateExtentAttr(extent)
    return instancer.GetPrim()


def branch_curves(tree: TreeStructure) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (P, 3), curve_vertex_counts (C,), widths (P,)) of every chain, base to tip."""
    chains = [c for c in tree.branches() if len(c) >= 2]
    if not chains:
        raise LayerContentError("the tree has no branch with two nodes")
    order = np.concatenate(chains)
    widths = np.maximum(2 * tree.radius[order], MIN_WIDTH)
    return tree.nodes[order], np.array([len(c) for c in chains], dtype=np.int64), widths


def define_tree(stage: Usd.Stage, prim_path: str, geometry: TreeGeometry, *, mesh_leaves: bool = False) -> None:
    """Author one tree (branches, tubes, instances, guide tips) beneath ``prim_path`` at the edit target."""
    for name in geometry.instances:
        _check_name(name, "instance group")
    points, counts, widths = branch_curves(geometry.tree)
    if geometry.curve_colours is not None and np.shape(geometry.curve_colours) != (len(counts), 3):
        raise LayerContentError(f"{prim_path}: curve_colours must have shape ({len(counts)}, 3)")
    curves = define_curves(stage, f"{prim_path}/Branches", points, counts, widths=widths)
    if geometry.curve_colours is None:
        _colour(curves, BARK_BROWN)
    else:
        _colour(curves, geometry.curve_colours, UsdGeom.Tokens.uniform)
    tubes = geometry.tubes
    if tubes is not None and len(tubes.points):
        define_mesh(stage, f"{prim_path}/BranchMesh", tubes.points, tubes.face_vertex_counts,
                     tubes.face_vertex_indices, BARK_BROWN, normals=tubes.normals)
    for name, instances in geometry.instances.items():
        if instances.n_instances:
            define_instances(stage, f"{prim_path}/{name}", instances, as_mesh=mesh_leaves)
    if geometry.captured_tips is not None and len(geometry.captured_tips):
        tips = np.asarray(geometry.captured_tips, dtype=np.float64)
        guide = UsdGeom.Points.Define(stage, f"{prim_path}/CapturedTips")
        guide.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(tips))
        guide.CreateWidthsAttr(Vt.FloatArray.FromNumpy(np.full(len(tips), TIP_WIDTH, np.float32)))
        guide.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        guide.CreatePurposeAttr(UsdGeom.Tokens.guide)
        guide.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([tips.min(0), tips.max(0)]) + [[-TIP_WIDTH / 2], [TIP_WIDTH / 2]]))
        _colour(guide, (1.0, 1.0, 1.0))


def write_tree_layer(
    output_path: str | os.PathLike,
    variants: dict[str, TreeGeometry],
    provenance: LayerProvenance,
    *,
    selection: str | None = None,
    rate: float = 24.0,
    mesh_leaves: bool = False,
) -> os.PathLike:
    """Write the tree layer with a ``shape`` variant per entry of ``variants`` (atomic).

    ``selection`` (default: the first variant) is the variant shown.
    A single-entry ``variants`` still gets the variant set, so every tree
    layer has the same structure.
    """
    if not variants:
        raise ParameterError("write_tree_layer needs at least one tree variant")
    for name in variants:
        _check_name(name, "variant", r"[A-Za-z0-9_][A-Za-z0-9_-]*")  # variant names may hold '-'

    selection = selection or next(iter(variants))
    if selection not in variants:
        raise ParameterError(f"variant {selection!r} is not one of {', '.join(variants)}")
    stage = create_stage(output_path, rate=rate, start=0, end=0, provenance=provenance,
                         default_prim=TREE_PATH.strip("/"))
    root = stage.GetPrimAtPath(TREE_PATH)
    variant_set = root.GetVariantSets().AddVariantSet(SHAPE_VARIANT_SET)
    for name, geometry in variants.items():
        variant_set.AddVariant(name)
        variant_set.SetVariantSelection(name)
        with variant_set.GetVariantEditContext():
            define_tree(stage, TREE_PATH, geometry, mesh_leaves=mesh_leaves)
    variant_set.SetVariantSelection(selection)
    return save_stage(stage, output_path)


def shape_variants(stage: Usd.Stage) -> tuple[list[str], str]:
    """(variant names, current selection) of the tree's ``shape`` variant set."""
    root = stage.GetPrimAtPath(TREE_PATH)
    if not root or not root.GetVariantSets().HasVariantSet(SHAPE_VARIANT_SET):
        raise LayerContentError(f"{stage.GetRootLayer().identifier}: no {SHAPE_VARIANT_SET!r} variant set on {TREE_PATH}")
    variant_set = root.GetVariantSets().GetVariantSet(SHAPE_VARIANT_SET)
    return list(variant_set.GetVariantNames()), variant_set.GetVariantSelection()


def select_shape(stage: Usd.Stage, name: str) -> None:
    """Switch the tree's ``shape`` variant (in the session layer, the file is untouched)."""
    names, _ = shape_variants(stage)
    if name not in names:
        raise ParameterError(f"shape {name!r} is not one of {', '.join(names)}")
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        stage.GetPrimAtPath(TREE_PATH).GetVariantSets().GetVariantSet(SHAPE_VARIANT_SET).SetVariantSelection(name)


@dataclass(frozen=True)
class TreeRead:
    """What :func:`read_tree` gives back for the selected variant.

    ``points`` (P, 3), ``curve_vertex_counts`` (C,), ``widths`` (P,) of the
    branch curves; ``instances`` maps a PointInstancer name to its
    ``(positions (L, 3), proto_indices (L,))``; ``prim_types`` maps child prim
    names to type names.
    """

    points: np.ndarray
    curve_vertex_counts: np.ndarray
    widths: np.ndarray
    instances: dict[str, tuple[np.ndarray, np.ndarray]]
    prim_types: dict[str, str]


def read_tree(stage: Usd.Stage, shape: str | None = None) -> TreeRead:
    """Read the composed tree of the selected (or the given) ``shape`` variant."""
    if shape is not None:
        select_shape(stage, shape)
    root = stage.GetPrimAtPath(TREE_PATH)
    if not root:
        raise LayerContentError(f"{stage.GetRootLayer().identifier}: no prim at {TREE_PATH}")
    points, counts = read_curves(stage, f"{TREE_PATH}/Branches")
    widths = np.asarray(UsdGeom.BasisCurves(stage.GetPrimAtPath(f"{TREE_PATH}/Branches")).GetWidthsAttr().Get())
    instances = {}
    for child in root.GetChildren():
        if child.IsA(UsdGeom.PointInstancer):
            instancer = UsdGeom.PointInstancer(child)
            instances[child.GetName()] = (np.asarray(instancer.GetPositionsAttr().Get(), dtype=np.float64),
                                          np.asarray(instancer.GetProtoIndicesAttr().Get(), dtype=np.int64))
    prim_types = {child.GetName(): str(child.GetTypeName()) for child in root.GetChildren()}
    return TreeRead(points, counts, widths, instances, prim_types)


__all__ = [
    "SHAPE_VARIANT_SET",
    "TREE_PATH",
    "TreeGeometry",
    "TreeRead",
    "branch_curves",
    "define_instances",
    "define_mesh",
    "define_tree",
    "read_tree",
    "select_shape",
    "shape_variants",
    "write_tree_layer",
]
