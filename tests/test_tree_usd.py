"""The tree layer: branch curves base -> tip, tubes, instanced leaves, shape variants, checks."""
from __future__ import annotations

import numpy as np
import pytest
from pxr import Usd, UsdGeom
from scipy.spatial.transform import Rotation

from nrusd.errors import LayerContentError, ParameterError
from nrusd.tree.crown import FlowParams, grow_crown
from nrusd.tree.leaves import place_leaves
from nrusd.tree.lsystem import LSystemParams, grow_combined
from nrusd.tree.model import TreeStructure
from nrusd.tree.pipe import with_pipe_radii
from nrusd.tree.procedural import grow_procedural_tree
from nrusd.tree.tubes import sweep_tubes
from nrusd.usd import LayerProvenance, check_file, check_stage, open_stage
from nrusd.usd.tree import (
    SHAPE_VARIANT_SET,
    TREE_PATH,
    TreeGeometry,
    branch_curves,
    read_tree,
    select_shape,
    shape_variants,
    write_tree_layer,
)

PROVENANCE = LayerProvenance(tool="test", parameters={"seed": 0})


def _errors(problems):
    return [p for p in problems if p.severity == "error"]


@pytest.fixture(scope="module")
def geometries():
    truth = grow_procedural_tree(seed=1)
    kids = np.bincount(truth.parent[1:], minlength=truth.n_nodes)
    tips = truth.nodes[kids == 0]
    grown = {}
    for name, params in (("reconstruction", FlowParams(n_tips=80)), ("willow", FlowParams(n_tips=80, gravity_weight=-0.3))):
        tree = with_pipe_radii(grow_crown(tips, params, seed=0).tree)
        grown[name] = TreeGeometry(tree=tree, instances={"Leaves": place_leaves(tree, seed=0)},
                                   tubes=sweep_tubes(tree, radii=tree.radius, n_sides=5, n_between=0),
                                   captured_tips=tips)
    return grown


@pytest.fixture(scope="module")
def tree_file(geometries, tmp_path_factory):
    path = tmp_path_factory.mktemp("tree") / "tree.usda"
    write_tree_layer(path, geometries, PROVENANCE, selection="willow", rate=100.0)
    return path


def test_layer_passes_check_in_every_variant(tree_file):
    assert _errors(check_file(tree_file)) == []
    stage = open_stage(tree_file)
    names, selection = shape_variants(stage)
    assert names == ["reconstruction", "willow"] and selection == "willow"
    for name in names:
        select_shape(stage, name)
        assert _errors(check_stage(stage)) == []


def test_layer_metadata(tree_file):
    stage = open_stage(tree_file)
    root = stage.GetDefaultPrim()
    assert root.GetPath() == TREE_PATH and root.IsA(UsdGeom.Xform)
    assert Usd.ModelAPI(root).GetKind() == "component"
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 100.0
    assert stage.GetRootLayer().customLayerData["nrusd"]["tool"] == "test"
    assert root.GetVariantSets().HasVariantSet(SHAPE_VARIANT_SET)


@pytest.mark.parametrize("shape", ["reconstruction", "willow"])
def test_branch_curves_run_from_base_to_tip(tree_file, geometries, shape):
    tree = geometries[shape].tree
    read = read_tree(open_stage(tree_file), shape)
    points, counts, widths = branch_curves(tree)
    assert np.array_equal(read.curve_vertex_counts, counts)
    assert np.allclose(read.points, points, atol=1e-6)
    assert np.allclose(read.widths, 2 * tree.radius[np.concatenate(tree.branches())], rtol=1e-6)
    kids = np.bincount(tree.parent[1:], minlength=tree.n_nodes)
    chains = tree.branches()
    for chain, count in zip(chains, counts):
        assert len(chain) == count
        assert kids[chain[-1]] == 0  # every curve ends at a tip
        assert chain[0] == 0 or kids[chain[0]] >= 2  # and starts at the root or a junction
    assert sum(kids[c[-1]] == 0 for c in chains) == int((kids == 0).sum())  # one curve per tip


def test_leaves_are_instanced_prototypes(tree_file, geometries):
    stage = open_stage(tree_file)
    select_shape(stage, "reconstruction")
    leaves = geometries["reconstruction"].instances["Leaves"]
    instancer = UsdGeom.PointInstancer(stage.GetPrimAtPath(f"{TREE_PATH}/Leaves"))
    assert instancer
    targets = instancer.GetPrototypesRel().GetTargets()
    assert len(targets) == 1 and stage.GetPrimAtPath(targets[0]).IsA(UsdGeom.Mesh)
    prototype = UsdGeom.Mesh(stage.GetPrimAtPath(targets[0]))
    assert prototype.GetDoubleSidedAttr().Get() and prototype.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
    assert np.allclose(prototype.GetDisplayColorAttr().Get()[0], leaves.prototypes[0].colour)
    positions = np.asarray(instancer.GetPositionsAttr().Get())
    assert len(positions) == leaves.n_instances
    assert np.allclose(positions, leaves.positions, atol=1e-6)
    quats = np.array([[*q.GetImaginary(), q.GetReal()] for q in instancer.GetOrientationsAttr().Get()])
    # half-precision quaternions: the blade axis agrees to a fraction of a degree
    a = Rotation.from_quat(quats).apply([1.0, 0, 0])
    b = Rotation.from_quat(leaves.orientations).apply([1.0, 0, 0])
    assert np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1, 1))).max() < 0.5
    read = read_tree(stage)
    assert read.prim_types == {"Branches": "BasisCurves", "BranchMesh": "Mesh", "Leaves": "PointInstancer",
                               "CapturedTips": "Points"}
    tips = UsdGeom.Points(stage.GetPrimAtPath(f"{TREE_PATH}/CapturedTips"))
    assert tips.GetPurposeAttr().Get() == UsdGeom.Tokens.guide


def test_mesh_leaf_fallback(geometries, tmp_path):
    path = tmp_path / "mesh_leaves.usdc"
    geometry = geometries["reconstruction"]
    write_tree_layer(path, {"reconstruction": geometry}, PROVENANCE, mesh_leaves=True)
    assert _errors(check_file(path)) == []
    stage = open_stage(path)
    leaves = geometry.instances["Leaves"]
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"{TREE_PATH}/Leaves/ovate"))
    assert mesh
    assert len(mesh.GetPointsAttr().Get()) == leaves.n_instances * len(leaves.prototypes[0].points)
    assert mesh.GetDoubleSidedAttr().Get()
    assert not stage.GetPrimAtPath(f"{TREE_PATH}/Leaves").IsA(UsdGeom.PointInstancer)


def test_lsystem_tree_with_levels_flowers_and_fruits(tmp_path):
    result = grow_combined(LSystemParams(branch_particles=10), seed=0)
    path = tmp_path / "lsystem.usda"
    geometry = TreeGeometry(tree=result.tree, instances=result.instances, curve_colours=result.curve_colours)
    write_tree_layer(path, {"combined": geometry}, PROVENANCE)
    assert _errors(check_file(path)) == []
    stage = open_stage(path)
    read = read_tree(stage)
    assert set(read.instances) == {"Leaves", "Flowers", "Fruits"}
    assert len(read.instances["Flowers"][0]) == result.instances["Flowers"].n_instances
    colours = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(f"{TREE_PATH}/Branches")).GetPrimvar("displayColor")
    assert colours.GetInterpolation() == UsdGeom.Tokens.uniform
    assert len(colours.Get()) == len(read.curve_vertex_counts)
    prototypes = UsdGeom.PointInstancer(stage.GetPrimAtPath(f"{TREE_PATH}/Leaves")).GetPrototypesRel().GetTargets()
    assert [t.name for t in prototypes] == ["leaf_level2", "leaf_level3"]


def test_bad_input_writes_nothing(geometries, tmp_path):
    path = tmp_path / "bad.usda"
    with pytest.raises(ParameterError, match="variant"):
        write_tree_layer(path, {"not a name": geometries["willow"]}, PROVENANCE)
    with pytest.raises(ParameterError, match="at least one"):
        write_tree_layer(path, {}, PROVENANCE)
    with pytest.raises(ParameterError, match="selection|not one of"):
        write_tree_layer(path, geometries, PROVENANCE, selection="oak")
    lone = TreeGeometry(tree=TreeStructure(np.zeros((1, 3)), np.array([-1])))
    with pytest.raises(LayerContentError, match="no branch"):
        write_tree_layer(path, {"lone": lone}, PROVENANCE)
    with pytest.raises(ParameterError, match="must end in"):
        write_tree_layer(tmp_path / "tree.txt", geometries, PROVENANCE)
    assert list(tmp_path.iterdir()) == []


def test_preview_shows_bark_and_leaves(geometries, tmp_path):
    """nrusd.deliver.preview renders a PNG in which bark-brown and leaf-green pixels both show."""
    pytest.importorskip("pyvista")
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    from nrusd.deliver.preview import render_tree

    geometry = geometries["reconstruction"]
    path = render_tree(geometry.tree, tmp_path / "tree.png", instances=(geometry.instances["Leaves"],),
                       tips=geometry.captured_tips, size=(240, 320))
    reader = vtk.vtkPNGReader()
    reader.SetFileName(str(path))
    reader.Update()
    pixels = vtk_to_numpy(reader.GetOutput().GetPointData().GetScalars())[:, :3].astype(float) / 255
    greenish = (pixels[:, 1] > pixels[:, 0] + 0.05) & (pixels[:, 1] > pixels[:, 2] + 0.05)
    brownish = (pixels[:, 0] > pixels[:, 2] + 0.05) & (pixels[:, 0] < 0.5)
    assert greenish.mean() > 0.01 and brownish.mean() > 0.001
