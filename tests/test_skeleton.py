"""Skeleton estimation (2.4.1) against rig truth and real branched wires; branch tubes (2.4.2)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from nrusd.capture.model import CaptureMeta, LabeledTraces, traces_from_labeled_frames
from nrusd.capture.rigs import ArtifactParams, make_scene
from nrusd.errors import CaptureContentError, ParameterError
from nrusd.eval.skeleton import direction_accuracy, edge_accuracy
from nrusd.tree.model import TreeStructure
from nrusd.tree.pipe import pipe_radii
from nrusd.tree.skeleton import (
    SkeletonParams,
    deduplicate_frames,
    estimate_skeleton,
    merge_duplicate_traces,
    merge_split_duplicates,
    minimum_spanning_skeleton,
    paper_cost,
    prim_skeleton,
)
from nrusd.tree.tubes import sweep_tubes

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))


@pytest.fixture(scope="module")
def branch_rigs():
    """Two tree-branches rigs (about 100 markers, default artifacts) as deduplicated labeled traces."""
    rigs = []
    for seed in (0, 1):
        scene = make_scene("tree-branches", seed=seed)
        frames = deduplicate_frames(scene.frames, SkeletonParams().duplicate_distance)
        rigs.append((scene, traces_from_labeled_frames(frames, scene.n_markers)))
    return rigs


def test_split_duplicates_merge_into_one_point_per_marker():
    rng = np.random.default_rng(3)
    markers = rng.uniform(-1, 1, (30, 3))
    duplicates = markers[:6] + rng.normal(0, 0.002, (6, 3))
    merged, cluster = merge_split_duplicates(np.concatenate([markers, duplicates]), 0.01)
    assert len(merged) == 30
    assert np.array_equal(cluster[30:], cluster[:6])
    assert np.abs(merged[cluster[:30]] - markers).max() < 0.003


def test_deduplicated_rig_frames_hold_each_marker_once(branch_rigs):
    scene = make_scene("tree-branches", seed=0, duration=4.0, artifacts=ArtifactParams(split_rate=0.5, ghost_rate=0.0))
    frame_of = scene.frames.frame_of_point()
    labels = scene.frames.labels
    assert any(len(np.unique(labels[frame_of == f])) < np.sum(frame_of == f) for f in range(0, 400, 10))
    clean = deduplicate_frames(scene.frames, 0.01)
    clean_frame = clean.frame_of_point()
    for frame in range(clean.n_frames):
        frame_labels = clean.labels[clean_frame == frame]
        assert len(np.unique(frame_labels)) == len(frame_labels)
        assert len(frame_labels) == len(np.unique(labels[frame_of == frame]))


def test_a_split_trace_is_merged_back():
    rng = np.random.default_rng(1)
    positions = np.cumsum(rng.normal(0, 0.001, (200, 5, 3)), axis=0) + np.arange(5)[None, :, None] * 0.2
    split = np.concatenate([positions, positions[:, 2:3] + 0.003], axis=1)
    split[:100, 5] = np.nan  # the tracker opened a second trace for marker 2 half-way
    split[100:, 2] = np.nan
    traces = LabeledTraces.from_positions(split, CaptureMeta(rate=100.0))
    merged, cluster = merge_duplicate_traces(traces, 0.01)
    assert merged.n_markers == 6  # never seen together: the tracker's job, not a duplicate
    both = split.copy()
    both[:, 5] = positions[:, 2] + 0.003
    merged, cluster = merge_duplicate_traces(LabeledTraces.from_positions(both, CaptureMeta(rate=100.0)), 0.01)
    assert merged.n_markers == 5 and cluster[2] == cluster[5]
    column = cluster[2]
    assert np.allclose(merged.positions[:100, column], positions[:100, 2] + 0.0015)  # the mean of both
    assert np.allclose(merged.positions[100:, column], positions[100:, 2] + 0.003)  # the one still seen


def test_straight_chain_is_recovered_by_every_cost():
    rng = np.random.default_rng(0)
    rest = np.stack([np.zeros(12), np.arange(12) * 0.1, np.zeros(12)], axis=1)
    sway = np.sin(np.arange(300) / 20)[:, None, None] * (rest[None, :, 1:2] ** 2) * np.array([1.0, 0, 0]) * 0.1
    positions = rest + sway + rng.normal(0, 0.0005, (300, 12, 3))
    positions[:30] = rest  # a still rest pose first
    traces = LabeledTraces.from_positions(positions[:, rng.permutation(12)], CaptureMeta(rate=100.0))
    truth = np.full(12, -1)
    order = np.argsort(np.nanmean(traces.positions[:30, :, 1], axis=0))
    truth[order[1:]] = order[:-1]
    for params in (SkeletonParams(), SkeletonParams(cost="improved")):
        skeleton = estimate_skeleton(traces, params)
        assert skeleton.root == order[0]
        assert edge_accuracy(skeleton.parent, truth) == 1.0
        assert direction_accuracy(skeleton.parent, truth) == 1.0
    tree = skeleton.joint_tree()  # joints run base to tip along the chain
    assert np.array_equal(tree.parent, np.arange(-1, 11))
    assert np.array_equal(tree.nodes, skeleton.rest[order])


def test_prim_from_the_root_is_the_minimum_spanning_tree_for_symmetric_costs():
    rng = np.random.default_rng(5)
    points = rng.uniform(0, 1, (40, 3))
    cost = paper_cost({"rest": points, "mean": points, "sigma": np.zeros_like(points)}, 1.0, 0.0, 0.0)
    mst = minimum_spanning_skeleton(cost, root=7)
    prim = prim_skeleton(cost, root=7)
    assert np.array_equal(mst, prim) and mst[7] == -1


def test_paper_ablation_and_improved_cost_on_rigs(branch_rigs):
    scores = {name: [] for name in ("variance", "position", "paper", "improved")}
    for scene, traces in branch_rigs:
        assert 80 <= scene.n_markers <= 130
        for name, params in (("variance", SkeletonParams(alpha=0, beta=0, gamma=1)),
                             ("position", SkeletonParams(alpha=1, beta=0, gamma=0)),
                             ("paper", SkeletonParams()), ("improved", SkeletonParams(cost="improved"))):
            skeleton = estimate_skeleton(traces, params)
            assert skeleton.root == int(np.flatnonzero(scene.marker_parent < 0)[0])  # the trunk base is lowest
            scores[name].append(edge_accuracy(skeleton.parent, scene.marker_parent))
    mean = {name: float(np.mean(values)) for name, values in scores.items()}
    # Fig. 2.3: variance alone links tips to tips; position is far better; the paper reports 66% for all terms
    assert mean["variance"] < 0.5 < mean["position"]
    assert 0.55 < mean["paper"] < 0.8
    assert mean["improved"] >= 0.9 > mean["paper"]


def test_edge_accuracy_is_undirected_and_checks_shapes():
    truth = np.array([-1, 0, 1, 1])
    assert edge_accuracy(truth, truth) == 1.0
    flipped = np.array([1, -1, 1, 1])  # the same edges rooted elsewhere
    assert edge_accuracy(flipped, truth) == 1.0 and direction_accuracy(flipped, truth) < 1.0
    assert edge_accuracy(np.array([-1, 0, 0, 0]), truth) == pytest.approx(1 / 3)
    assert np.isnan(edge_accuracy(truth, np.full(4, -1)))
    with pytest.raises(ParameterError):
        edge_accuracy(truth, truth[:3])
    with pytest.raises(ParameterError):
        direction_accuracy(truth, truth[:3])


def test_real_branched_wires(shared_data):
    from eval_skeleton import deft_cases

    cases = list(deft_cases(shared_data))
    assert len(cases) == 4
    for name, traces, parent in cases:
        assert traces.n_markers == len(parent) and np.sum(parent < 0) == 1
        paper = edge_accuracy(estimate_skeleton(traces, SkeletonParams(), root=0).parent, parent)
        no_turn = edge_accuracy(estimate_skeleton(traces, SkeletonParams(cost="improved", turn=0.0), root=0).parent, parent)
        assert paper >= 0.9, name
        assert no_turn >= 0.9, name


@pytest.mark.parametrize("change", [{"cost": "best"}, {"alpha": -1.0}, {"alpha": 0, "beta": 0, "gamma": 0},
                                    {"representative": "median"}, {"duplicate_distance": 0.0}])
def test_bad_skeleton_parameters_name_the_field(change):
    with pytest.raises(ParameterError, match=next(iter(change)) if len(change) == 1 else "cannot all be 0"):
        SkeletonParams(**change)


def test_traces_without_samples_or_markers_are_refused():
    meta = CaptureMeta(rate=100.0)
    one = LabeledTraces.from_positions(np.zeros((10, 1, 3)), meta)
    with pytest.raises(CaptureContentError, match="at least 2 markers"):
        estimate_skeleton(one)
    gap = np.zeros((10, 3, 3))
    gap[:, 2] = np.nan
    with pytest.raises(CaptureContentError, match="no samples"):
        estimate_skeleton(LabeledTraces.from_positions(gap, meta))


def test_tubes_follow_the_tree_with_taper_normals_uvs_and_weights():
    tree = TreeStructure(nodes=[[0, 0, 0], [0, 0.5, 0], [0, 1, 0], [0.3, 0.8, 0], [-0.2, 1.3, 0.1]],
                         parent=[-1, 0, 1, 1, 2])
    n_sides, n_between = 6, 2
    tubes = sweep_tubes(tree, n_sides=n_sides, n_between=n_between, tip_radius=0.004)
    radii = pipe_radii(tree, type("P", (), {"tip_radius": 0.004, "pipe_exponent": 2.0})())
    chains = tree.branches()
    rings = sum((len(c) - 1) * (n_between + 1) + 1 for c in chains)
    assert tubes.n_vertices == rings * (n_sides + 1)
    assert tubes.n_faces == (rings - len(chains)) * n_sides
    points, quads = tubes.points, tubes.face_vertex_indices.reshape(-1, 4)
    face_normal = np.cross(points[quads[:, 1]] - points[quads[:, 0]], points[quads[:, 2]] - points[quads[:, 1]])
    assert np.all(np.einsum("ij,ij->i", face_normal, tubes.normals[quads[:, 0]]) > 0)  # outward winding
    assert np.allclose(np.linalg.norm(tubes.normals, axis=1), 1)
    assert np.allclose(tubes.joint_weights.sum(axis=1), 1)
    # a vertex fully bound to a node lies on the ring of that node's radius around it
    at_node = tubes.joint_weights[:, 0] == 1
    node = tubes.joint_indices[at_node, 0]
    distance = np.linalg.norm(points[at_node] - tree.nodes[node], axis=1)
    assert np.allclose(distance, radii[node], rtol=1e-5)
    assert tubes.uvs[:, 0].min() == 0 and tubes.uvs[:, 0].max() == 1
    for chain in range(len(chains)):
        v = tubes.uvs[tubes.chain_of_vertex == chain, 1]
        assert np.all(np.diff(v[:: n_sides + 1]) > 0)
    with pytest.raises(ParameterError):
        sweep_tubes(tree, n_sides=2)
