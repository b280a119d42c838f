"""L-system modeling (ch. 5): rules, 3D turtle, hemisphere, growth levels, obstacles, baselines."""
from __future__ import annotations

import numpy as np
import pytest

from nrusd.errors import ParameterError
from nrusd.tree.lsystem import (
    FIG_5_1,
    Hemisphere,
    LSystemParams,
    LSystemRules,
    default_hemisphere,
    expand,
    fit_hemisphere,
    grow_combined,
    grow_comparison,
    grow_dla,
    grow_pure_lsystem,
    interpret,
    sun_track_probabilities,
)

SMALL = LSystemParams(branch_particles=12, levels=3)


@pytest.fixture(scope="module")
def combined():
    return grow_combined(SMALL, seed=1)


def test_fig_5_1_rewrites():
    assert expand(FIG_5_1) == "F[-F][+F][-F]F[++F]F"
    for iterations in (1, 2, 3):
        rules = LSystemRules(FIG_5_1.axiom, FIG_5_1.rules, FIG_5_1.angle, iterations)
        assert interpret(expand(rules), rules.angle).n_segments == 7**iterations


def test_rules_parse_from_text():
    rules = LSystemRules.parse("X", "X -> F[+X]F[-X]+X; F=FF", 20, 2)
    assert dict(rules.rules) == {"X": "F[+X]F[-X]+X", "F": "FF"}
    assert expand(rules) == "FF[+F[+X]F[-X]+X]FF[-F[+X]F[-X]+X]+F[+X]F[-X]+X"
    with pytest.raises(ParameterError, match="SYMBOL=REPLACEMENT"):
        LSystemRules.parse("F", "F F[+F]", 25, 1)


def test_turtle_turns_and_brackets():
    turtle = interpret("F[+F]F", 25.0)
    assert np.array_equal(turtle.parent, [-1, 0, 1, 1])
    assert np.allclose(turtle.nodes[1], [0, 1, 0])
    assert np.allclose(np.linalg.norm(np.diff(turtle.nodes[[1, 2]], axis=0)), 1)
    branch = turtle.nodes[2] - turtle.nodes[1]
    assert np.degrees(np.arccos(branch @ [0, 1, 0])) == pytest.approx(25.0)
    assert np.allclose(turtle.nodes[3], [0, 2, 0])  # ']' restored position and heading
    assert np.array_equal(turtle.order, [0, 0, 1, 0])


@pytest.mark.parametrize("symbol, moved_axis", [("+", 0), ("-", 0), ("&", 2), ("^", 2)])
def test_turtle_turns_in_3d(symbol, moved_axis):
    """+ and - yaw in the X-Y plane, & and ^ pitch into Z; rolls alone do not move the heading."""
    step = interpret("F" + symbol + "F", 90.0).nodes[2] - [0, 1, 0]
    assert abs(step[moved_axis]) == pytest.approx(1.0)
    rolled = interpret("F/F\\F", 90.0).nodes
    assert np.allclose(rolled[-1], [0, 3, 0])
    # a roll then a yaw turns into the roll's new plane
    assert abs((interpret("F/+F", 90.0).nodes[2] - [0, 1, 0])[2]) == pytest.approx(1.0)


def test_unbalanced_bracket_is_an_error():
    with pytest.raises(ParameterError, match="bracket"):
        interpret("F]F", 25)


def test_hemisphere_samples_follow_region_probabilities():
    probabilities = np.zeros((2, 4))
    probabilities[1, 2] = 0.75
    probabilities[0, 0] = 0.25
    hemisphere = Hemisphere(np.array([0.0, 1.0, 0.0]), 2.0, probabilities)
    points = hemisphere.sample(4000, np.random.default_rng(0))
    offsets = points - hemisphere.centre
    assert np.allclose(np.linalg.norm(offsets, axis=1), 2.0) and offsets[:, 1].min() >= 0
    regions = hemisphere.region_of(offsets / 2.0)
    share = np.bincount(regions, minlength=8) / len(regions)
    assert share.reshape(2, 4)[1, 2] == pytest.approx(0.75, abs=0.03)
    assert share.reshape(2, 4)[0, 0] == pytest.approx(0.25, abs=0.03)


def test_photokinesis_grows_towards_the_sun():
    """5.3.6: the sun's track peaks over +Z; a sun-track crown leans there, a uniform one does not."""
    probabilities = sun_track_probabilities(3, 8, 0.9)
    assert probabilities.sum() == pytest.approx(1.0)
    lean = {}
    for sun in (False, True):
        result = grow_combined(LSystemParams(sun_track=sun, branch_particles=20), seed=2)
        crown = result.tree.nodes[result.level >= 2]
        lean[sun] = float(crown[:, 2].mean())
    assert lean[True] > 0.1
    assert abs(lean[False]) < lean[True] / 2


def test_growth_levels_size_and_colour(combined):
    assert set(np.unique(combined.level)) == {1, 2, 3}
    assert combined.n_particles == 12 + 30
    # younger branch units are smaller: level-3 twigs are shorter than level-2 ones
    tree = combined.tree
    child = np.arange(1, tree.n_nodes)
    length = np.linalg.norm(tree.nodes[child] - tree.nodes[tree.parent[child]], axis=1)
    assert np.median(length[combined.level[child] == 3]) < np.median(length[combined.level[child] == 2])
    leaves = combined.instances["Leaves"]
    leaf_level = combined.level[leaves.node]
    assert leaf_level.min() >= 2  # none on the trunk
    assert leaves.scales[leaf_level == 2, 0].mean() > leaves.scales[leaf_level == 3, 0].mean()
    brightness = [np.mean(proto.colour) for proto in leaves.prototypes]
    assert brightness == sorted(brightness)  # older (lower level) leaves are darker
    flowers = combined.instances["Flowers"]
    fruits = combined.instances["Fruits"]
    assert flowers.n_instances > 0 and np.all(combined.level[flowers.node] == 3)
    assert np.all(combined.level[fruits.node] < 3)
    kids = np.bincount(tree.parent[1:], minlength=tree.n_nodes)
    assert np.all(kids[flowers.node] == 0) and np.all(kids[fruits.node] == 0)


def test_obstacle_box_blocks_growth():
    """5.3.3, Fig. 5.10: no branch enters the box; some particles are cancelled."""
    obstacle = np.array([[[0.25, 0.0, -2.0], [2.0, 3.0, 2.0]]])
    free = grow_combined(SMALL, seed=1)
    blocked = grow_combined(SMALL, obstacles=obstacle, seed=1)
    assert free.tree.nodes[:, 0].max() > 0.25
    assert blocked.tree.nodes[:, 0].max() < 0.25
    assert blocked.n_rejected > 0
    assert blocked.n_particles == free.n_particles
    dla = grow_dla(SMALL, n_particles=200, obstacles=obstacle, seed=1)
    assert dla.tree.nodes[:, 0].max() < 0.25


def test_obstacle_boxes_are_checked():
    with pytest.raises(ParameterError, match="obstacle"):
        grow_combined(SMALL, obstacles=np.array([[[1.0, 0, 0], [0.0, 1, 1]]]))


def test_deterministic_by_seed(combined):
    again = grow_combined(SMALL, seed=1)
    other = grow_combined(SMALL, seed=2)
    assert np.array_equal(again.tree.nodes, combined.tree.nodes)
    assert not np.array_equal(other.tree.nodes[: min(other.tree.n_nodes, combined.tree.n_nodes)],
                              combined.tree.nodes[: min(other.tree.n_nodes, combined.tree.n_nodes)])


def test_comparison_of_figs_5_11_and_5_12():
    results = grow_comparison(SMALL, seed=0)
    combined, pure, dla = results["combined"], results["lsystem"], results["dla"]
    assert pure.n_particles == 0 and pure.n_segments == 7**SMALL.pure_iterations
    # one DLA particle per twig: as many particles as the combined tree has segments, which took
    # one particle per branch unit, so several times fewer
    assert dla.n_particles == combined.n_segments
    assert combined.n_particles * 4 < dla.n_particles
    assert dla.n_segments == dla.n_particles + 11  # the trunk's 11 segments, then every twig attached


def test_pure_lsystem_is_self_similar():
    pure = grow_pure_lsystem(LSystemParams(pure_iterations=3))
    tree = pure.tree
    child = np.arange(1, tree.n_nodes)
    direction = tree.nodes[child] - tree.nodes[tree.parent[child]]
    angles = np.degrees(np.arctan2(direction[:, 0], direction[:, 1]))
    # every segment heads in a multiple of the 25 degree turn angle
    assert np.allclose(np.round(angles / 25) * 25, angles, atol=1e-6)


def test_fit_hemisphere_to_recorded_tips():
    """A crown with extra tips in the quadrant between +X and +Z puts its particles there."""
    rng = np.random.default_rng(0)
    everywhere = Hemisphere(np.zeros(3), 1.0, np.ones((3, 8))).sample(60, rng)
    quadrant = Hemisphere(np.zeros(3), 1.0, np.array([[1.0, 1.0] + [0.0] * 6] * 3)).sample(60, rng)
    tips = np.array([0.0, 1.0, 0.0]) + np.vstack([everywhere, quadrant])
    params = LSystemParams()
    hemisphere = fit_hemisphere(tips, params)
    assert hemisphere.radius > 1.0
    assert abs(hemisphere.centre[1] - tips[:, 1].min()) < 1e-12
    # quadrant regions hold a quarter of the surface but well over a third of the probability
    assert hemisphere.probabilities[:, :2].sum() > 0.4
    grown = grow_combined(LSystemParams(branch_particles=20), hemisphere, seed=0)
    crown = grown.tree.nodes[grown.level >= 2] - hemisphere.centre
    assert crown[:, 0].mean() > 0.05 and crown[:, 2].mean() > 0.05


def test_bad_parameters_name_the_parameter():
    for name, value in (("levels", 1), ("length_ratio", 0.0), ("sun_share", 2.0), ("rules", "F")):
        with pytest.raises(ParameterError, match=name if name != "rules" else "SYMBOL"):
            LSystemParams(**{name: value})


def test_bad_leaf_and_sapling_parameters_name_the_field_and_value():
    from nrusd.tree.leaves import LeafParams
    from nrusd.tree.procedural import ProceduralTreeParams

    for params, name, value in ((LeafParams, "leaf_angle", 120.0), (LeafParams, "leaf_size", 0.0),
                                (ProceduralTreeParams, "n_levels", 4), (ProceduralTreeParams, "node_spacing", 5.0)):
        with pytest.raises(ParameterError, match=f"{name} = {value!r} is out of range"):
            params(**{name: value})


def test_default_hemisphere_is_uniform_over_the_surface():
    hemisphere = default_hemisphere(LSystemParams(n_elevation=3, n_azimuth=4))
    edges = np.linspace(0, np.pi / 2, 4)
    expected = np.diff(np.sin(edges)) / 4
    assert np.allclose(hemisphere.probabilities, expected[:, None].repeat(4, axis=1))
