"""Particle-flow crowns (ch. 4): stationary tips, wind by PCA, trunk, extra tips, flow, pipe radii, leaves, similarity."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay, cKDTree

from nrusd.capture.model import CaptureMeta, UnlabeledFrames
from nrusd.errors import CaptureContentError, ParameterError
from nrusd.eval.crown import branch_statistics, chamfer_distance, compare_crowns, hull_iou, tip_nodes
from nrusd.tree.crown import (
    SHAPE_PRESETS,
    FlowParams,
    TipParams,
    add_extra_tips,
    estimate_wind_direction,
    find_stationary_tips,
    grow_crown,
    make_trunk,
    preset_params,
)
from nrusd.tree.leaves import LeafParams, bake_instances, place_leaves
from nrusd.tree.model import TreeStructure
from nrusd.tree.pipe import PipeParams, pipe_radii, with_pipe_radii
from nrusd.tree.procedural import grow_procedural_tree

WIND = np.array([0.6, 0.0, 0.8])
N_STATIONARY = 200


def true_tree() -> TreeStructure:
    return grow_procedural_tree(seed=1)


def true_tips(tree: TreeStructure | None = None) -> np.ndarray:
    tree = tree or true_tree()
    return tree.nodes[tip_nodes(tree)]


def make_tip_capture(seed: int = 0, n_frames: int = 400, rare_cluster_share: float = 0.0, wind=WIND):
    """Unlabeled tip capture: a stationary prefix with 0.4 mm jitter, then sway along WIND.

    5 % dropouts, random ghost points in 10 % of the frames, and optionally a
    spurious cluster present in ``rare_cluster_share`` of the stationary frames.
    Returns (frames, true rest tips, rare cluster position).
    """
    tips = true_tips()
    rng = np.random.default_rng(seed)
    rare = np.array([1.5, 1.0, 1.5])
    frames = []
    for f in range(n_frames):
        points = tips + rng.normal(scale=0.0004, size=tips.shape)
        if f >= N_STATIONARY:
            points = points + wind * 0.015 * tips[:, 1:2] * (1 + np.sin(2 * np.pi * (f - N_STATIONARY) / 50))
        points = points[rng.uniform(size=len(points)) > 0.05]
        if rng.uniform() < 0.1:
            points = np.vstack([points, rng.uniform([-1, 0, -1], [1, 2, 1], size=(2, 3))])
        if f < N_STATIONARY and f < rare_cluster_share * N_STATIONARY:
            points = np.vstack([points, rare + rng.normal(scale=0.0004, size=(1, 3))])
        frames.append(rng.permutation(points))
    return UnlabeledFrames.from_frames(frames, CaptureMeta(rate=100.0, source_format="synthetic")), tips, rare


@pytest.fixture(scope="module")
def capture():
    return make_tip_capture()


@pytest.fixture(scope="module")
def crown():
    return grow_crown(true_tips(), FlowParams(n_tips=150), wind_direction=WIND, seed=3)


# --- 4.4 stationary clustering and averaging ---------------------------------------------------

def test_stationary_tips_match_truth(capture):
    frames, tips, _ = capture
    found = find_stationary_tips(frames)
    assert found.n_tips == len(tips)
    error, _ = cKDTree(found.positions).query(tips)
    assert error.max() < 0.001  # averaging beats the 0.4 mm jitter of single frames
    assert abs(found.n_stationary_frames - N_STATIONARY) <= 15
    assert found.n_noise_points > 0 and len(found.noise) > 0


@pytest.mark.parametrize("share, kept", [(0.35, True), (0.15, False)])
def test_quarter_presence_rule(share, kept):
    frames, tips, rare = make_tip_capture(rare_cluster_share=share, n_frames=N_STATIONARY)
    found = find_stationary_tips(frames, TipParams(stationary_frames=N_STATIONARY))
    is_kept = bool(np.any(np.linalg.norm(found.positions - rare, axis=1) < 0.005))
    assert is_kept == kept
    assert found.n_tips == len(tips) + int(kept)


def test_wind_direction_by_pca(capture):
    frames, _, _ = capture
    wind = estimate_wind_direction(frames, find_stationary_tips(frames))
    assert np.degrees(np.arccos(np.clip(wind @ WIND, -1, 1))) < 5


def test_wind_sign_follows_the_mean_displacement():
    """The sway axis alone has no sign; the tips' mean downwind offset gives it."""
    upwind = -np.array([0.8, 0.0, -0.6])
    frames, _, _ = make_tip_capture(wind=upwind)
    wind = estimate_wind_direction(frames, find_stationary_tips(frames))
    assert wind @ upwind > 0.99


def test_capture_in_millimetres_is_an_error(capture):
    frames, _, _ = capture
    in_mm = UnlabeledFrames(frames.positions * 1000, frames.frame_offsets, frames.meta)
    with pytest.raises(CaptureContentError, match="millimetres"):
        find_stationary_tips(in_mm)


def test_empty_capture_is_an_error():
    frames = UnlabeledFrames.from_frames([np.zeros((0, 3))] * 5, CaptureMeta(rate=100.0))
    with pytest.raises(CaptureContentError, match="no marker"):
        find_stationary_tips(frames)


# --- 4.5 trunk, extra tips, flow ---------------------------------------------------------------

def test_trunk_follows_4_5():
    tips = true_tips()
    params = FlowParams()
    trunk = make_trunk(tips, params, np.random.default_rng(0))
    crown_height = tips[:, 1].max() - tips[:, 1].min()
    assert len(trunk) == params.n_trunk_nodes
    assert trunk[0, 1] == pytest.approx(0.0)
    assert trunk[-1, 1] == pytest.approx(min(params.trunk_scale * crown_height, tips[:, 1].max()))
    centre = (tips.min(0) + tips.max(0)) / 2
    offsets = np.linalg.norm(trunk[:, [0, 2]] - centre[[0, 2]], axis=1)
    assert offsets[0] == 0 and 0 < offsets[1:].max() < 0.1


def test_extra_tips_inside_hull():
    tips = true_tips()
    starts = add_extra_tips(tips, FlowParams(n_tips=500), np.random.default_rng(1))
    assert len(starts) == 500 and np.array_equal(starts[: len(tips)], tips)
    assert np.all(Delaunay(tips).find_simplex(starts[len(tips):]) >= 0)


def test_extra_tips_per_box_follow_recorded_tips():
    tips = true_tips()
    n_boxes = 4
    starts = add_extra_tips(tips, FlowParams(n_tips=329, bounding="boxes", n_boxes=n_boxes), np.random.default_rng(1))
    edges = np.linspace(tips[:, 1].min(), tips[:, 1].max(), n_boxes + 1)
    box = lambda y: np.clip(np.searchsorted(edges, y, side="right") - 1, 0, n_boxes - 1)  # noqa: E731
    recorded = np.bincount(box(tips[:, 1]), minlength=n_boxes)
    extra = np.bincount(box(starts[len(tips):, 1]), minlength=n_boxes)
    assert extra.sum() == 300
    assert np.all(np.abs(extra - 300 * recorded / recorded.sum()) <= 1)


def test_flow_builds_one_tree_from_every_tip(crown):
    tree = crown.tree
    assert crown.n_forced == 0
    assert crown.n_recorded == len(true_tips())
    start_nodes = np.arange(crown.n_trunk_nodes, crown.n_trunk_nodes + len(crown.tips))
    # every particle start is a tip of the grown tree, at its exact start position
    assert np.all(np.bincount(tree.parent[1:], minlength=tree.n_nodes)[start_nodes] == 0)
    assert np.array_equal(tree.nodes[start_nodes], crown.tips)
    assert np.all(tree.depth() >= 0)
    # the trunk is a chain from the base at node 0
    assert np.array_equal(tree.parent[: crown.n_trunk_nodes], np.arange(-1, crown.n_trunk_nodes - 1))
    # merging makes branch points off the trunk
    assert branch_statistics(tree).n_branch_points > crown.n_trunk_nodes


def test_flow_steps_follow_eq_4_1():
    """With one particle and no merging partner, every step is beta x the distance to the nearest trunk node."""
    tips = true_tips()
    params = FlowParams(n_tips=1, beta=0.25, trunk_merge_distance=0.01)
    crown = grow_crown(tips[:1], params, seed=0)
    tree = crown.tree
    trunk = tree.nodes[: crown.n_trunk_nodes]
    node = crown.n_trunk_nodes
    n_checked = 0
    while node >= crown.n_trunk_nodes:
        parent = tree.parent[node]
        if parent < crown.n_trunk_nodes:
            break
        expected = params.beta * np.min(np.linalg.norm(trunk - tree.nodes[node], axis=1))
        assert np.linalg.norm(tree.nodes[parent] - tree.nodes[node]) == pytest.approx(expected, rel=1e-9)
        node = parent
        n_checked += 1
    assert n_checked >= 3


def test_flow_is_deterministic_by_seed():
    tips = true_tips()
    a = grow_crown(tips, FlowParams(n_tips=100), seed=5)
    b = grow_crown(tips, FlowParams(n_tips=100), seed=5)
    c = grow_crown(tips, FlowParams(n_tips=100), seed=6)
    assert np.array_equal(a.tree.nodes, b.tree.nodes) and np.array_equal(a.tree.parent, b.tree.parent)
    assert a.tree.n_nodes != c.tree.n_nodes or not np.array_equal(a.tree.nodes, c.tree.nodes)


def _flow_nodes(crown):
    return crown.tree.nodes[crown.n_trunk_nodes + len(crown.tips):]


def test_presets_change_the_shape_as_figs_4_13_to_4_15():
    tips = true_tips()
    base = FlowParams(n_tips=150)
    grown = {name: grow_crown(tips, preset_params(base, name), wind_direction=WIND, seed=3) for name in SHAPE_PRESETS}
    reconstruction = _flow_nodes(grown["reconstruction"])
    # willow: negative gravity lifts the paths above the reconstruction's
    assert _flow_nodes(grown["willow"])[:, 1].mean() > reconstruction[:, 1].mean() + 0.05
    # wind-bent: the paths lean downwind
    lean = lambda nodes: float(np.mean(nodes @ WIND))  # noqa: E731
    assert lean(_flow_nodes(grown["wind-bent"])) > lean(reconstruction) + 0.02
    # excurrent: branches join the leader all along its height, not low down
    def junction_heights(crown):
        child = np.flatnonzero(crown.tree.parent >= 0)
        joins = child[(crown.tree.parent[child] < crown.n_trunk_nodes) & (child >= crown.n_trunk_nodes)]
        return crown.tree.nodes[crown.tree.parent[joins], 1]
    assert np.median(junction_heights(grown["excurrent"])) > np.median(junction_heights(grown["reconstruction"])) + 0.2
    # decurrent: the short trunk ends below the reconstruction's
    assert grown["decurrent"].tree.nodes[grown["decurrent"].n_trunk_nodes - 1, 1] < \
        grown["reconstruction"].tree.nodes[grown["reconstruction"].n_trunk_nodes - 1, 1] - 0.3


@pytest.mark.parametrize("name, value", [("beta", 0.0), ("beta", 1.5), ("alpha", -0.1), ("bounding", "sphere"),
                                         ("n_trunk_nodes", 1)])
def test_bad_flow_parameters_name_the_parameter(name, value):
    with pytest.raises(ParameterError, match=name):
        FlowParams(**{name: value})


def test_flat_tips_cannot_make_a_hull():
    flat = np.column_stack([np.linspace(0, 1, 10), np.ones(10), np.zeros(10)])
    with pytest.raises(CaptureContentError, match="flat"):
        grow_crown(flat, FlowParams(n_tips=40))


# --- pipe model -------------------------------------------------------------------------------

def test_pipe_model_areas_add_up(crown):
    tree = crown.tree
    radius = pipe_radii(tree, PipeParams(tip_radius=0.003))
    kids = np.bincount(tree.parent[1:], minlength=tree.n_nodes)
    area_of_children = np.zeros(tree.n_nodes)
    np.add.at(area_of_children, tree.parent[1:], radius[1:] ** 2)
    inner = kids > 0
    assert np.allclose(radius[inner] ** 2, area_of_children[inner])
    assert np.allclose(radius[~inner], 0.003)
    n_tips = int((~inner).sum())
    assert radius[0] == pytest.approx(0.003 * np.sqrt(n_tips))


def test_pipe_model_on_a_fork():
    """Root - a - (b, c) with c forking into (d, e): r_a^2 = r_b^2 + r_c^2 = 3 r_tip^2; exponent 3 sums cubes."""
    nodes = np.array([[0, 0, 0], [0, 1, 0], [-1, 2, 0], [1, 2, 0], [1, 3, 0], [2, 3, 0]], dtype=float)
    tree = TreeStructure(nodes, np.array([-1, 0, 1, 1, 3, 3]))
    radius = pipe_radii(tree, PipeParams(tip_radius=0.01))
    assert np.allclose(radius, 0.01 * np.sqrt([3, 3, 1, 2, 1, 1]))
    cubic = pipe_radii(tree, PipeParams(tip_radius=0.01, pipe_exponent=3))
    assert np.allclose(cubic, 0.01 * np.cbrt([3, 3, 1, 2, 1, 1]))


# --- 4.6 leaves -------------------------------------------------------------------------------

def test_leaves_start_at_the_leaf_starting_point():
    chain = TreeStructure(np.column_stack([np.zeros(11), np.linspace(0, 1, 11), np.zeros(11)]),
                          np.arange(-1, 10))
    params = LeafParams(leaf_density=200, leaf_start=0.3, twig_radius=0)
    leaves = place_leaves(chain, params, seed=2)
    assert leaves.n_instances == round(200 * 0.7)
    assert leaves.positions[:, 1].min() >= 0.3 and leaves.positions[:, 1].max() <= 1.0
    assert np.allclose(leaves.positions[:, [0, 2]], 0)
    # orientations are unit quaternions; the blade (+X) leaves the branch at leaf_angle
    assert np.allclose(np.linalg.norm(leaves.orientations, axis=1), 1)
    from scipy.spatial.transform import Rotation
    blade = Rotation.from_quat(leaves.orientations).apply([1.0, 0.0, 0.0])
    assert np.allclose(np.degrees(np.arccos(blade[:, 1])), params.leaf_angle)
    again = place_leaves(chain, params, seed=2)
    assert np.array_equal(leaves.positions, again.positions)


def test_leaves_stay_off_thick_branches(crown):
    tree = with_pipe_radii(crown.tree)
    leaves = place_leaves(tree, LeafParams(twig_radius=0.006), seed=0)
    assert leaves.n_instances > 100
    assert np.all(tree.radius[leaves.node] <= 0.006 + 1e-12)
    baked = bake_instances(leaves)
    proto, points, counts, indices = baked[0]
    assert len(points) == leaves.n_instances * len(proto.points)
    assert indices.max() < len(points) and counts.sum() == len(indices)


# --- crown similarity -------------------------------------------------------------------------

def test_hull_iou_and_chamfer_on_known_shapes():
    rng = np.random.default_rng(0)
    cube = rng.uniform(0, 1, size=(400, 3))
    cube = np.vstack([cube, np.array(np.meshgrid([0, 1], [0, 1], [0, 1])).reshape(3, -1).T])
    half = cube.copy()
    half[:, 0] *= 0.5
    assert hull_iou(cube, cube) == pytest.approx(1.0)
    assert hull_iou(cube, half, n_samples=100_000) == pytest.approx(0.5, abs=0.01)
    assert hull_iou(cube, cube + [5, 0, 0]) == 0.0
    assert chamfer_distance(cube, cube) == 0.0
    grid = np.array(np.meshgrid(*[np.arange(3.0)] * 3)).reshape(3, -1).T  # spacing 1: a 0.1 shift keeps partners
    assert chamfer_distance(grid, grid + [0, 0.1, 0]) == pytest.approx(0.1, abs=1e-9)


def test_grown_crown_resembles_the_true_tree(crown):
    tree = true_tree()
    similarity = compare_crowns(crown.tree, true_tips(tree), tree)
    assert similarity.recorded_tip_error == 0.0  # recorded tips are nodes of the grown tree
    assert similarity.hull_iou > 0.8
    assert similarity.chamfer < 0.1
    # the branches fill the true tree's envelope and run near its branches
    assert similarity.node_hull_iou > 0.8
    assert similarity.node_chamfer < 0.12
    assert similarity.reference.n_tips == len(true_tips(tree))
    assert similarity.grown.n_tips >= 150


def test_crown_from_a_tree_rig():
    rigs = pytest.importorskip("nrusd.capture.rigs")
    scene = rigs.make_scene("tree-tips", 0, duration=8.0)
    found = find_stationary_tips(scene.frames)
    rest = np.nanmean(scene.truth.positions[: scene.stationary_frames], axis=0)
    assert found.n_tips == scene.truth.n_markers
    assert cKDTree(found.positions).query(rest)[0].max() < 0.003
    wind = estimate_wind_direction(scene.frames, found)
    # 8 s of turbulent fan wind: within 15 degrees (the 18 s default scene gives under 1 degree)
    assert np.degrees(np.arccos(np.clip(wind @ np.asarray(scene.wind.direction), -1, 1))) < 15
    grown = grow_crown(found.positions, FlowParams(), wind_direction=wind, seed=0)
    similarity = compare_crowns(grown.tree, true_tips(scene.tree), scene.tree)
    assert similarity.hull_iou > 0.5


def test_mean_turning_angle():
    from nrusd.eval.crown import mean_turning_angle

    straight = TreeStructure(np.column_stack([np.zeros(5), np.arange(5.0), np.zeros(5)]), np.arange(-1, 4))
    assert mean_turning_angle(straight) == 0.0
    bent = TreeStructure(np.array([[0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 2, 0]], dtype=float), np.arange(-1, 3))
    assert mean_turning_angle(bent) == pytest.approx(90.0)


@pytest.mark.parametrize("pattern, per_site", [("alternate", 1), ("opposite", 2), ("whorled", 3)])
def test_leaf_growth_patterns(pattern, per_site):
    """4.6 growth patterns: evenly spaced sites of 1, 2 or 3 leaves spread evenly around the branch."""
    chain = TreeStructure(np.column_stack([np.zeros(11), np.linspace(0, 1, 11), np.zeros(11)]), np.arange(-1, 10))
    leaves = place_leaves(chain, LeafParams(leaf_pattern=pattern, leaf_density=60, leaf_start=0.4, twig_radius=0),
                          seed=0)
    heights, counts = np.unique(np.round(leaves.positions[:, 1], 9), return_counts=True)
    assert np.all(counts == per_site)
    assert np.allclose(np.diff(heights), np.diff(heights)[0])  # evenly spaced sites
    from scipy.spatial.transform import Rotation
    blade = Rotation.from_quat(leaves.orientations).apply([1.0, 0.0, 0.0])
    azimuth = np.arctan2(blade[:, 2], blade[:, 0])
    first_site = azimuth[:per_site]
    if per_site > 1:  # the leaves of one site are 360 / n degrees apart
        gaps = np.sort(np.mod(first_site - first_site[0], 2 * np.pi))
        assert np.allclose(np.diff(np.append(gaps, 2 * np.pi)), 2 * np.pi / per_site)


def test_wind_dominated_flow_stays_bounded():
    """4.7: when wind dominates, particles cannot reach the trunk; they must not run off (eq. 4.1 grows the step)."""
    tips = true_tips()
    params = FlowParams(wind_weight=50.0, gravity_weight=0.0)
    crown = grow_crown(tips, params, wind_direction=np.array([1.0, 0.0, 0.0]), seed=1)
    span = np.ptp(tips, axis=0).max()
    assert np.abs(crown.tree.nodes - tips.mean(axis=0)).max() < 5 * span
    assert crown.n_forced > 0  # the ones carried away joined the trunk and were counted
