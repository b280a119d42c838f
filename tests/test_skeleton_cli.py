"""nrusd skeleton: rig truth -> UsdSkel skeleton, animation and skinned tubes; bad input."""
from __future__ import annotations

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdSkel, Vt

from nrusd.capture.rigs import make_scene
from nrusd.eval.skeleton import edge_accuracy
from nrusd.tree.skeleton import SkeletonParams
from nrusd.usd import check_file, open_stage, read_traces
from nrusd.usd.skel import read_skeleton


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """A short tree-branches rig written by nrusd synth, and its scene."""
    from nrusd.cli.main import main

    out = tmp_path_factory.mktemp("rig") / "rig"
    assert main(["synth", "tree-branches", "--seed", "2", "--duration", "4", "-o", str(out)]) == 0
    return out, make_scene("tree-branches", seed=2, duration=4.0)


def skinned_points(stage: Usd.Stage, time: float) -> np.ndarray:
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath("/Tree"))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    binding = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)[0]
    query = cache.GetSkelQuery(binding.GetSkeleton())
    points = Vt.Vec3fArray(UsdGeom.Mesh(stage.GetPrimAtPath("/Tree/Branches")).GetPointsAttr().Get())
    assert binding.GetSkinningTargets()[0].ComputeSkinnedPoints(query.ComputeSkinningTransforms(time), points, time)
    return np.array(points)


@pytest.mark.parametrize("cost", ["paper", "improved"])
def test_skeleton_from_rig_truth(run_cli, rig, tmp_path, cost):
    out, scene = rig
    output = tmp_path / f"skeleton_{cost}.usda"
    code, stdout, err = run_cli("skeleton", out / "truth.usd", "-o", output, "--cost", cost)
    assert code == 0, err
    assert not [p for p in check_file(output) if p.severity == "error"]  # incl. the UsdSkel validators
    stage = open_stage(output)
    assert stage.GetDefaultPrim().GetPath() == "/Tree" and stage.GetDefaultPrim().GetTypeName() == "SkelRoot"
    names, parent_joint, bind = read_skeleton(stage)
    truth = read_traces(open_stage(out / "truth.usd"), "/Capture/Traces")
    column = np.array([truth.names.index(name) for name in names])
    assert sorted(names) == sorted(scene.truth.names)  # one joint per marker, named after it
    # bind pose at the rest pose (the rig's stationary prefix)
    assert np.allclose(bind, scene.truth.positions[0, column], atol=SkeletonParams().still_tolerance)
    parent = np.full(len(names), -1)
    parent[column[parent_joint >= 0]] = column[parent_joint[parent_joint >= 0]]
    accuracy = edge_accuracy(parent, scene.marker_parent)
    assert accuracy > (0.85 if cost == "improved" else 0.55)
    # the animation replays the truth: joint world positions = marker positions
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath("/Tree/Skeleton"))
    query = UsdSkel.Cache().GetSkelQuery(skeleton)
    frame = scene.n_frames - 1
    world = np.array([np.array(m.ExtractTranslation())
                      for m in query.ComputeJointWorldTransforms(UsdGeom.XformCache(frame))])
    assert np.allclose(world, scene.truth.positions[frame, column], atol=1e-4)
    # the tubes follow the skinned joints: tube vertices move as much as the markers do
    rest_points = skinned_points(stage, 0)
    moved = np.linalg.norm(skinned_points(stage, frame) - rest_points, axis=1)
    marker_moved = np.linalg.norm(scene.truth.positions[frame] - scene.truth.positions[0], axis=1)
    assert moved.max() == pytest.approx(marker_moved.max(), rel=0.2)
    tubes = UsdGeom.Mesh(stage.GetPrimAtPath("/Tree/Branches"))
    assert tubes.GetNormalsInterpolation() == UsdGeom.Tokens.vertex
    assert len(tubes.GetNormalsAttr().Get()) == len(rest_points)
    assert not tubes.GetDisplayColorAttr().HasAuthoredValue()  # the skinned tubes carry no display colour


def test_skeleton_root_by_name_and_representative_mean(run_cli, rig, tmp_path):
    out, scene = rig
    output = tmp_path / "skeleton.usdc"
    top = scene.truth.names[int(np.argmax(scene.truth.positions[0, :, 1]))]
    code, stdout, err = run_cli("skeleton", out / "truth.usd", "-o", output, "--root", top, "--representative", "mean")
    assert code == 0, err
    names, parent_joint, bind = read_skeleton(open_stage(output))
    assert names[0] == top and parent_joint[0] == -1
    column = np.array([scene.truth.names.index(n) for n in names])
    assert np.allclose(bind, scene.truth.positions[:, column].mean(axis=0), atol=2e-3)


def test_gapped_traces_are_held_or_interpolated(run_cli, tmp_path):
    from nrusd.capture.model import CaptureMeta, LabeledTraces
    from nrusd.usd import LayerProvenance, write_traces_layer

    frames = np.arange(200)
    positions = np.zeros((200, 4, 3))
    positions[:, :, 1] = np.arange(4) * 0.1
    positions[:, 3, 0] = np.where(frames > 50, (frames - 50) * 1e-3, 0.0)
    positions[100:150, 3] = np.nan
    positions[:20, 2] = np.nan
    traces = LabeledTraces.from_positions(positions, CaptureMeta(rate=100.0), names=("a", "b", "c", "d"))
    source = write_traces_layer(tmp_path / "gaps.usd", traces, LayerProvenance(tool="test"))
    output = tmp_path / "out.usda"
    code, stdout, err = run_cli("skeleton", source, "-o", output)
    assert code == 0, err
    stage = open_stage(output)
    query = UsdSkel.Cache().GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath("/Tree/Skeleton")))
    names = read_skeleton(stage)[0]

    def world(frame):
        matrices = query.ComputeJointWorldTransforms(UsdGeom.XformCache(frame))
        return {name: np.array(m.ExtractTranslation()) for name, m in zip(names, matrices)}

    assert world(125)["d"][0] == pytest.approx(0.075, abs=1e-5)  # linear across the gap
    assert world(5)["c"][1] == pytest.approx(0.2, abs=1e-6)  # held before the first sample
    assert stage.GetPrimAtPath("/Tree/Skeleton/Motion").GetAttribute("nrusd:filledSamples").Get() == 70


def test_bad_input_one_line_exit_2_no_output(run_cli, rig, tmp_path):
    out, scene = rig
    empty = tmp_path / "empty.usd"
    empty.write_bytes(b"")
    output = tmp_path / "never.usda"
    cases = [
        (("skeleton", empty, "-o", output), "empty"),
        (("skeleton", tmp_path / "missing.usd", "-o", output), "no such file"),
        (("skeleton", out / "markers.usd", "-o", output), "/Capture/Traces"),
        (("skeleton", out / "truth.usd", "-o", output, "--root", "nobody"), "nobody"),
        (("skeleton", out / "truth.usd", "-o", output, "--cost", "best"), "cost"),
        (("skeleton", out / "truth.usd", "-o", tmp_path / "skeleton.txt"), "must end in"),
        (("skeleton", out / "truth.usd", "-o", output, "--tip-radius", "-1"), "tip-radius"),
    ]
    for argv, needle in cases:
        code, stdout, err = run_cli(*argv)
        assert code == 2, (argv, err)
        assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert not output.exists()
