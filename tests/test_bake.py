"""nrusd bake: ropes and animated trees as UsdSkel skinned tubes or point caches, scored against the curves."""
from __future__ import annotations

import numpy as np
import pytest
from pxr import UsdGeom, UsdSkel

from nrusd.deliver.bake import (
    BakeParams,
    bake_rope,
    bake_tree,
    joint_frames,
    measure_fidelity,
    skinned_vertices,
)
from nrusd.errors import ParameterError
from nrusd.tree.model import TreeStructure
from nrusd.usd import (
    LayerProvenance,
    check_file,
    create_stage,
    define_curves,
    open_stage,
    save_stage,
)
from nrusd.usd.bake import compute_skinned_points, read_bake_source
from nrusd.usd.rope import ROPES_PATH, define_rope_curves
from nrusd.usd.wind import write_animation_layer

RADIUS = 0.006  # m: the rope diameter nrusd rope writes is 12 mm
N_FRAMES = 60
ROPE_LENGTH = 1.0


def bending_rope(n_markers: int, n_frames: int = N_FRAMES, amplitude: float = 1.2, tilt: float = 0.0) -> np.ndarray:
    """(F, M, 3) markers on a rope hanging from (0, 1.5, 0): straight for 10 frames, then swinging and bending.

    The bend angle grows with the square of the arc length (a whip); ``tilt``
    turns the bending plane about the vertical over time (3D motion).
    """
    s = np.linspace(0, ROPE_LENGTH, 401)
    phase = np.clip(np.arange(n_frames) - 10, 0, None) / n_frames * 2 * np.pi
    theta = amplitude * np.sin(phase)[:, None] * (s / ROPE_LENGTH) ** 2
    ds = s[1] - s[0]
    across = np.concatenate([np.zeros((n_frames, 1)), np.cumsum(np.sin(theta[:, 1:]) * ds, axis=1)], axis=1)
    down = np.concatenate([np.zeros((n_frames, 1)), np.cumsum(np.cos(theta[:, 1:]) * ds, axis=1)], axis=1)
    azimuth = tilt * phase[:, None]
    curve = np.stack([across * np.cos(azimuth), 1.5 - down, across * np.sin(azimuth)], axis=-1)
    return curve[:, np.linspace(0, len(s) - 1, n_markers).astype(int)]


def provenance() -> LayerProvenance:
    return LayerProvenance(tool="test")


def write_ropes(path, ropes: list[np.ndarray], start: int = 0) -> None:
    stage = create_stage(path, rate=100.0, start=start, end=start + len(ropes[0]) - 1, provenance=provenance())
    define_rope_curves(stage, ROPES_PATH, np.concatenate(ropes, axis=1), np.array([r.shape[1] for r in ropes]),
                       np.full(len(ropes), 2 * RADIUS))
    save_stage(stage, path)


def swaying_tree() -> tuple[TreeStructure, np.ndarray]:
    """A trunk of 6 nodes with two side branches, swaying about its base; (tree at rest, (F, N, 3) motion)."""
    nodes = [[0, 0, 0], [0, 0.3, 0], [0, 0.6, 0], [0, 0.9, 0], [0, 1.2, 0], [0, 1.5, 0],
             [0.2, 0.75, 0], [0.4, 0.9, 0.05], [-0.2, 1.05, 0.1], [-0.35, 1.2, 0.15]]
    parent = [-1, 0, 1, 2, 3, 4, 2, 6, 3, 8]
    tree = TreeStructure(np.array(nodes, float), np.array(parent), np.linspace(0.04, 0.005, 10))
    height = tree.nodes[:, 1]
    angle = 0.25 * np.sin(np.linspace(0, 3 * np.pi, N_FRAMES))[:, None] * (height / 1.5) ** 1.5  # (F, N)
    cos, sin = np.cos(angle), np.sin(angle)
    x, y = tree.nodes[:, 0], tree.nodes[:, 1]
    positions = np.stack([x * cos + y * sin, -x * sin + y * cos, np.broadcast_to(tree.nodes[:, 2], cos.shape)], axis=-1)
    return tree, positions


def no_errors(path) -> bool:
    return not [p for p in check_file(path) if p.severity == "error"]


# --- numpy: frames, skinning, fidelity against the truth ---

def test_frames_of_a_planar_rope_do_not_twist():
    rope = bending_rope(9)
    tube = bake_rope(rope, RADIUS, BakeParams(joints_per_rope=12))
    rotations = tube.rotations
    assert np.allclose(np.einsum("fjki,fjkl->fjil", rotations, rotations), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(rotations), 1.0)
    # the rope bends in the XY plane, so a twist-free frame keeps its out-of-plane axis fixed on Z throughout
    out_of_plane = rotations[..., :, 1] if abs(rotations[0, 0, 2, 1]) > 0.5 else rotations[..., :, 2]
    assert np.allclose(out_of_plane, out_of_plane[0, 0], atol=1e-9)
    assert np.allclose(np.abs(out_of_plane[0, 0]), [0, 0, 1])


def test_time_transport_keeps_a_spinning_root_frame_continuous():
    # the tangent sweeps a cone: without transport in time the normal would be rebuilt from a helper axis each frame
    angle = np.linspace(0, 4 * np.pi, 400)
    tangents = np.stack([0.5 * np.cos(angle), np.full_like(angle, -1.0), 0.5 * np.sin(angle)], axis=-1)[:, None]
    frames = joint_frames(tangents / np.linalg.norm(tangents, axis=-1, keepdims=True), [np.array([0])])
    normal_step = np.linalg.norm(np.diff(frames[:, 0, :, 1], axis=0), axis=-1)
    tangent_step = np.linalg.norm(np.diff(frames[:, 0, :, 0], axis=0), axis=-1)
    assert normal_step.max() < 1.5 * tangent_step.max()


def test_bind_pose_and_rigid_motion_are_reproduced_exactly():
    rope = bending_rope(7)[:1].repeat(20, axis=0)  # the still, straight rope
    turn = np.linspace(0, 1.0, 20)
    rotation = np.stack([np.stack([np.cos(turn), -np.sin(turn), 0 * turn], -1),
                         np.stack([np.sin(turn), np.cos(turn), 0 * turn], -1),
                         np.stack([0 * turn, 0 * turn, 1 + 0 * turn], -1)], axis=1)  # (F, 3, 3) about Z
    moved = np.einsum("fab,fmb->fma", rotation, rope) + np.linspace(0, 0.5, 20)[:, None, None] * [1, 0, 0]
    tube = bake_rope(moved, RADIUS, BakeParams(joints_per_rope=5))
    skinned = skinned_vertices(tube, slice(None))
    assert np.allclose(skinned[0], tube.mesh.points, atol=1e-12)
    # linear blend skinning of a rigidly moving rope is that rigid motion: skinned == swept everywhere
    assert np.abs(skinned - tube.swept).max() < 1e-6  # float32 weights (as UsdSkel stores them)
    assert measure_fidelity(tube).max_error < 1e-6


def test_centreline_error_falls_as_the_square_of_the_joint_spacing():
    rope = bending_rope(9, tilt=0.5)  # a whip bent up to 2.4 rad/m, its bending plane turning
    errors = {k: measure_fidelity(bake_rope(rope, RADIUS, BakeParams(joints_per_rope=k))) for k in (6, 12, 24, 48)}
    # linear blend between two joint frames departs from the curve by O(spacing^2): halving it divides by ~4
    for coarse, fine in ((12, 24), (24, 48)):
        assert errors[coarse].max_error > 3 * errors[fine].max_error
        assert errors[coarse].mean_error > 3 * errors[fine].mean_error
    assert errors[24].max_error < 0.15 * RADIUS and errors[48].max_error < 0.05 * RADIUS
    assert errors[24].mean_error < 0.02 * RADIUS
    # the still first frames are the bind pose: no error there beyond float32 weights
    assert errors[6].frame_max[:10].max() < 1e-6
    # the exact sweep (point cache) follows the curve to within the chord of the ring spacing
    exact = measure_fidelity(bake_rope(rope, RADIUS, BakeParams()), skinned=False)
    assert exact.max_error < 0.02 * RADIUS


def test_rope_joints_at_markers_or_evenly_spaced_stations():
    rope = bending_rope(9)
    at_markers = bake_rope(rope, RADIUS, BakeParams())
    assert at_markers.n_joints == 9
    assert np.allclose(at_markers.translations, rope, atol=1e-3)  # joints sit on the markers (arc length kept)
    stations = bake_rope(rope, RADIUS, BakeParams(joints_per_rope=5))
    assert stations.n_joints == 5
    spans = np.linalg.norm(np.diff(stations.translations[0], axis=0), axis=1)
    assert np.allclose(spans, ROPE_LENGTH / 4, rtol=1e-3)
    assert np.allclose(stations.mesh.joint_weights.sum(axis=1), 1.0)
    assert np.array_equal(stations.parent, [-1, 0, 1, 2, 3])


def test_tree_bake_follows_the_branch_curves():
    tree, positions = swaying_tree()
    exact = bake_tree(tree, positions, BakeParams())
    assert exact.n_joints == tree.n_nodes
    assert np.allclose(exact.translations, positions)
    # rings only at the nodes (the default): each moves rigidly with its joint, so the centreline is the curve
    assert measure_fidelity(exact).max_error < 1e-6
    # rings between nodes bow by t (1 - t) |(A - B) d0| <= |A - B| |d0| / 4 (A, B: the two joints' motions)
    tube = bake_tree(tree, positions, BakeParams(n_between=2))
    relative = np.einsum("fjab,jcb->fjac", tube.rotations, tube.rotations[0])
    child = np.arange(1, tree.n_nodes)
    spread = np.linalg.norm(relative[:, child] - relative[:, tree.parent[child]], ord=2, axis=(-2, -1))
    bound = (0.25 * spread * np.linalg.norm(tree.nodes[child] - tree.nodes[tree.parent[child]], axis=1)).max()
    fidelity = measure_fidelity(tube)
    assert 0.5 * bound < fidelity.max_error <= bound + 1e-6


def test_bake_params_are_validated():
    for bad in ({"n_sides": 2}, {"joints_per_rope": 1}, {"radius": -1.0}, {"ring_spacing": 0.0}):
        with pytest.raises(ParameterError):
            BakeParams(**bad)


def test_dropping_rope_rig_bake_against_its_truth(run_cli, tmp_path):
    """The synthetic dropping rope (3.5) folds sharply: a stated error budget at its vertices and with more joints."""
    code, _, err = run_cli("synth", "dropping-rope", "--seed", "1", "--duration", "3", "--no-artifacts", "-o", tmp_path)
    assert code == 0, err
    source = read_bake_source(open_stage(tmp_path / "curves.usd"))  # the true centrelines, 49 vertices
    radius = source.widths[0] / 2
    at_vertices = measure_fidelity(bake_rope(source.points, radius, BakeParams()))
    assert at_vertices.mean_error < 0.03 * radius and at_vertices.max_error < 1.5 * radius
    dense = measure_fidelity(bake_rope(source.points, radius, BakeParams(joints_per_rope=96)))
    assert dense.mean_error < 0.005 * radius and dense.max_error < 0.5 * radius
    code, out, err = run_cli("bake", tmp_path / "curves.usd", "-o", tmp_path / "bake.usdc")
    assert code == 0, err
    assert "49 joints" in out and no_errors(tmp_path / "bake.usdc")


# --- USD: layers, UsdSkel metadata, UsdSkel's own skinning ---

def test_rope_skel_bake_layer(run_cli, tmp_path):
    source, output = tmp_path / "ropes.usd", tmp_path / "ropes_skel.usda"
    write_ropes(source, [bending_rope(9), bending_rope(6, tilt=0.7) + [0.5, 0, 0]])
    code, out, err = run_cli("bake", source, "-o", output, "--joints-per-rope", "10", "--sides", "6")
    assert code == 0, err
    assert "centreline error max" in out and "UsdSkel's skinning agrees" in out
    assert no_errors(output)
    stage = open_stage(output)
    assert stage.GetDefaultPrim().GetPath() == "/Ropes"
    for index, rope in enumerate([bending_rope(9), bending_rope(6, tilt=0.7) + [0.5, 0, 0]]):
        root = stage.GetPrimAtPath(f"/Ropes/Rope{index}")
        assert root.IsA(UsdSkel.Root)
        skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(f"/Ropes/Rope{index}/Skeleton"))
        assert len(skeleton.GetJointsAttr().Get()) == 10
        animation = UsdSkel.Animation(stage.GetPrimAtPath(f"/Ropes/Rope{index}/Skeleton/Motion"))
        assert len(animation.GetRotationsAttr().GetTimeSamples()) == N_FRAMES
        assert len(animation.GetTranslationsAttr().GetTimeSamples()) == N_FRAMES
        mesh_prim = stage.GetPrimAtPath(f"/Ropes/Rope{index}/Tube")
        binding = UsdSkel.BindingAPI(mesh_prim)
        assert mesh_prim.HasAPI(UsdSkel.BindingAPI)
        assert binding.GetSkeletonRel().GetTargets() == [skeleton.GetPath()]
        indices, weights = binding.GetJointIndicesPrimvar(), binding.GetJointWeightsPrimvar()
        assert indices.GetElementSize() == 2 and weights.GetElementSize() == 2
        assert indices.GetInterpolation() == UsdGeom.Tokens.vertex
        n_points = len(UsdGeom.Mesh(mesh_prim).GetPointsAttr().Get())
        assert len(indices.Get()) == len(weights.Get()) == 2 * n_points
        assert np.allclose(np.asarray(weights.Get()).reshape(-1, 2).sum(axis=1), 1.0)
        # UsdSkel's skinning: the tube's ring centres follow the source curve, and the SkelRoot extent bounds them
        times = [0, 30, N_FRAMES - 1]
        skinned = compute_skinned_points(stage, str(mesh_prim.GetPath()), times)
        centres = skinned.reshape(len(times), -1, 7, 3)[:, :, :6].mean(axis=2)
        for t, frame_points, frame_centres in zip(times, skinned, centres):
            extent = np.asarray(UsdGeom.Boundable(root).GetExtentAttr().Get(t))
            assert (frame_points >= extent[0] - 1e-6).all() and (frame_points <= extent[1] + 1e-6).all()
            gap = np.linalg.norm(frame_centres[:, None] - rope[t][None], axis=-1).min(axis=0)  # markers to rings
            assert gap.max() < 0.06  # within a ring spacing-and-a-bit of every marker
    tube = bake_rope(bending_rope(9), RADIUS, BakeParams(n_sides=6, joints_per_rope=10))
    ours = skinned_vertices(tube, [0, 30, N_FRAMES - 1])
    theirs = compute_skinned_points(stage, "/Ropes/Rope0/Tube", [0, 30, N_FRAMES - 1])
    assert np.abs(ours - theirs).max() < 1e-5  # float32 storage


def test_rope_point_cache_layer(run_cli, tmp_path):
    source, output = tmp_path / "ropes.usd", tmp_path / "ropes_points.usdc"
    rope = bending_rope(9, tilt=0.4)
    write_ropes(source, [rope])
    code, _, err = run_cli("bake", source, "-o", output, "--mode", "points", "--radius", "0.01")
    assert code == 0, err
    assert no_errors(output)
    stage = open_stage(output)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Ropes/Rope0"))
    assert len(mesh.GetPointsAttr().GetTimeSamples()) == N_FRAMES
    assert len(mesh.GetExtentAttr().GetTimeSamples()) == N_FRAMES
    assert not stage.GetPrimAtPath("/Ropes/Rope0").HasAPI(UsdSkel.BindingAPI)
    expected = bake_rope(rope, 0.01, BakeParams()).swept
    for t in (0, 25, N_FRAMES - 1):
        assert np.abs(np.asarray(mesh.GetPointsAttr().Get(t)) - expected[t]).max() < 1e-6
        # every ring is 0.01 m from the curve: the vertices' distance to the nearest marker is at least the radius
        points = np.asarray(mesh.GetPointsAttr().Get(t))
        assert np.linalg.norm(points[:, None] - rope[t][None], axis=-1).min() >= 0.01 - 1e-5


@pytest.mark.parametrize("mode", ["skel", "points"])
def test_animated_tree_bake(run_cli, tmp_path, mode):
    tree, positions = swaying_tree()
    source, output = tmp_path / "tree_animated.usd", tmp_path / f"tree_{mode}.usd"
    write_animation_layer(source, tree, positions, 50.0, provenance())
    code, _, err = run_cli("bake", source, "-o", output, "--mode", mode)
    assert code == 0, err
    assert no_errors(output)
    stage = open_stage(output)
    assert stage.GetTimeCodesPerSecond() == 50.0
    mesh_prim = stage.GetPrimAtPath("/Tree/Branches")
    assert mesh_prim.IsA(UsdGeom.Mesh)
    if mode == "skel":
        assert stage.GetPrimAtPath("/Tree").IsA(UsdSkel.Root)
        assert len(UsdSkel.Skeleton(stage.GetPrimAtPath("/Tree/Skeleton")).GetJointsAttr().Get()) == tree.n_nodes
        points = compute_skinned_points(stage, "/Tree/Branches", [N_FRAMES - 1])[0]
    else:
        points = np.asarray(UsdGeom.Mesh(mesh_prim).GetPointsAttr().Get(N_FRAMES - 1))
    tube = bake_tree(tree, positions, BakeParams())
    assert np.abs(points - skinned_vertices(tube, [N_FRAMES - 1])[0]).max() < 1e-5
    # the ring at the trunk's tip moves rigidly with its node: it surrounds the swayed tip at the tip's radius
    distance = np.linalg.norm(points - positions[-1, 5], axis=1)
    assert abs(distance.min() - tree.radius[5]) < 1e-5


def test_bake_keeps_the_source_time_codes(run_cli, tmp_path):
    path, output = tmp_path / "ropes.usd", tmp_path / "bake.usd"
    write_ropes(path, [bending_rope(5)], start=100)
    source = read_bake_source(open_stage(path))
    assert source.kind == "ropes" and source.points.shape == (N_FRAMES, 5, 3)
    assert np.allclose(source.widths, 2 * RADIUS)
    assert np.array_equal(source.times, 100 + np.arange(N_FRAMES))
    code, out, err = run_cli("bake", path, "-o", output)
    assert code == 0, err
    assert "UsdSkel's skinning agrees" in out and no_errors(output)
    stage = open_stage(output)
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (100, 100 + N_FRAMES - 1)
    rotations = UsdSkel.Animation(stage.GetPrimAtPath("/Ropes/Rope0/Skeleton/Motion")).GetRotationsAttr()
    assert rotations.GetTimeSamples() == list(100.0 + np.arange(N_FRAMES))


# --- bad input: one line, exit 2, no output ---

def test_bad_input_one_line_exit_2_no_output(run_cli, tmp_path):
    ropes = tmp_path / "ropes.usd"
    write_ropes(ropes, [bending_rope(5)])
    empty = tmp_path / "empty.usd"
    stage = create_stage(empty, rate=100.0, start=0, end=9, provenance=provenance())
    save_stage(stage, empty)
    static = tmp_path / "static.usd"
    stage = create_stage(static, rate=100.0, start=0, end=9, provenance=provenance())
    define_curves(stage, ROPES_PATH, bending_rope(5)[0], np.array([5]), widths=np.full(5, 0.01))
    save_stage(stage, static)
    broken = tmp_path / "broken.usd"
    broken.write_text("#usda 1.0\n(\n")
    cases = [
        ((empty, ), "no curves to bake"),
        ((static, ), "static curves only"),
        ((broken, ), "not a readable USD layer"),
        ((tmp_path / "missing.usd", ), "no such file"),
        ((ropes, "--sides", "2"), "--sides 2"),
        ((ropes, "--joints-per-rope", "1"), "--joints-per-rope 1"),
        ((ropes, "--radius", "nan"), "--radius nan"),
    ]
    for arguments, message in cases:
        output = tmp_path / "out.usd"
        code, _, err = run_cli("bake", *arguments, "-o", output)
        assert code == 2, (arguments, err)
        assert message in err and len(err.strip().splitlines()) == 1, err
        assert not output.exists()
        assert not list(tmp_path.glob(".out*"))  # no temporary left behind
    code, _, err = run_cli("bake", ropes, "-o", tmp_path / "out.txt")
    assert code == 2 and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("bake", ropes, "-o", ropes)
    assert code == 2 and "overwrite the input" in err
