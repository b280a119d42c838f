"""The wind path of ch. 6 against the tree rig's known fan wind (6.3.3, eq. 6.1-6.8).

Bounds are set with margin over the figures measured on these scenes
(tools/bench_wind.py prints them for the full 18 s capture).
"""
import numpy as np
import pytest

from nrusd.capture.model import traces_from_labeled_frames
from nrusd.capture.rigs import ArtifactParams, make_scene
from nrusd.errors import CaptureContentError, LayerContentError, ParameterError
from nrusd.tree.dynamics import BranchMaterial, build_branch_modes
from nrusd.tree.procedural import grow_procedural_tree
from nrusd.usd import (
    LayerProvenance,
    check_file,
    open_stage,
    read_tree_structure,
    read_wind_layer,
    write_animation_layer,
    write_wind_layer,
)
from nrusd.usd.tree import branch_curves
from nrusd.wind import (
    EstimateParams,
    GridParams,
    MarkerDynamics,
    ReplayParams,
    TurbulenceParams,
    WindField,
    animate_tree,
    decay_k_epsilon,
    estimate_capture_wind,
    estimate_tip_wind,
    evolve_tke,
    grid_tip_wind,
    sample_field,
    spectral_noise,
    tree_from_chains,
)
from nrusd.wind.estimate import differentiate_traces
from nrusd.wind.metrics import (
    gust_correlation,
    mean_wind_errors,
    spectrum_slope,
    sway_amplitude,
)
from nrusd.wind.turbulence import step_k_epsilon


@pytest.fixture(scope="module")
def scene():
    return make_scene("tree-tips", seed=1, duration=8.0, artifacts=ArtifactParams.none())


@pytest.fixture(scope="module")
def modes(scene):
    return build_branch_modes(scene.tree, None, scene.rate)


@pytest.fixture(scope="module")
def estimate(scene, modes):
    """(tip wind, rest, gridded field with tke) from the truth traces and the tree model."""
    tip_wind, rest = estimate_capture_wind(scene.truth.positions, scene.rate, modes=modes, marker_node=scene.marker_node)
    return tip_wind, rest, evolve_tke(grid_tip_wind(scene.truth.positions, tip_wind, scene.rate))


def free_wind(scene, positions):
    return np.stack([scene.wind(frame / scene.rate, positions[frame]) for frame in range(len(positions))])


def high_wind_frames(scene):
    return np.flatnonzero(scene.phase == 2)[int(scene.wind.ramp * scene.rate):]  # after the fan's ramp


def windward_tips(scene):
    along = scene.tree.nodes[scene.marker_node] @ scene.wind_direction
    return along < np.median(along)


# ---- estimate (eq. 6.1-6.5) -------------------------------------------------------------------------------

def test_estimate_with_tree_model_recovers_the_fan_wind(scene, estimate):
    tip_wind, _, field = estimate
    frames = high_wind_frames(scene)
    truth = free_wind(scene, scene.truth.positions)[frames]
    ratio, angle = mean_wind_errors(tip_wind[frames], truth)
    # measured: mean 0.996, [0.94, 1.04], median 7.3 deg, max 20.1 deg
    assert abs(ratio.mean() - 1) < 0.1
    assert ratio.min() > 0.8 and ratio.max() < 1.25
    assert np.median(angle) < 12 and angle.max() < 30
    # frame by frame the gusts come through too (measured along-wind correlation 0.94 per tip)
    assert gust_correlation(tip_wind[frames], truth, scene.wind_direction).mean() > 0.85
    # the grid keeps it (Fig. 6.3): sampled back at the moving tips
    gridded = np.stack([sample_field(field.velocity[f], field, scene.truth.positions[f]) for f in frames])
    grid_ratio, grid_angle = mean_wind_errors(gridded, truth)
    assert abs(grid_ratio.mean() - 1) < 0.1 and np.median(grid_angle) < 12
    # still phase: no wind
    still = np.arange(20, scene.stationary_frames - 20)
    assert np.nanmax(np.linalg.norm(tip_wind[still], axis=-1)) < 0.05


def test_estimate_with_default_constants_is_within_its_calibration(scene):
    tip_wind, _ = estimate_capture_wind(scene.truth.positions, scene.rate)
    frames = high_wind_frames(scene)
    ratio, angle = mean_wind_errors(tip_wind[frames], free_wind(scene, scene.truth.positions)[frames])
    # measured: mean 1.17, median 16.5 deg; one scalar m, k, A for every tip is much rougher than the tree model
    assert 0.8 < ratio.mean() < 1.4
    assert np.median(angle) < 25


def test_estimate_from_observed_traces_with_gaps_and_jitter(modes):
    observed_scene = make_scene("tree-tips", seed=1, duration=8.0)
    positions = traces_from_labeled_frames(observed_scene.frames, observed_scene.truth.n_markers).positions
    assert np.isnan(positions).any()
    tip_wind, _ = estimate_capture_wind(positions, observed_scene.rate, modes=modes,
                                        marker_node=observed_scene.marker_node)
    assert np.isnan(tip_wind[np.isnan(positions)]).all()  # nothing is estimated inside a gap
    frames = high_wind_frames(observed_scene)
    ratio, angle = mean_wind_errors(tip_wind[frames], free_wind(observed_scene, observed_scene.truth.positions)[frames])
    assert abs(np.nanmean(ratio) - 1) < 0.15 and np.nanmedian(angle) < 15  # measured 0.992, 7.1 deg


def test_a_still_tree_gives_zero_wind(scene, modes):
    still = np.repeat(scene.tree.nodes[scene.marker_node][None], 300, axis=0)
    tip_wind, rest = estimate_capture_wind(still, scene.rate, modes=modes, marker_node=scene.marker_node)
    assert np.allclose(rest, still[0])
    finite = tip_wind[np.isfinite(tip_wind)]
    # rounding of the rest mean (1e-16 m) comes out of the square root of eq. 6.5 as ~1e-5 m/s
    assert finite.size == tip_wind.size and np.abs(finite).max() < 1e-4


def test_a_marker_on_the_clamped_root_gives_no_estimate(scene, modes):
    nodes = np.concatenate([[0], scene.marker_node[:5]])
    positions = np.concatenate([np.repeat(scene.tree.nodes[:1][None], scene.n_frames, axis=0),
                                scene.truth.positions[:, :5]], axis=1)
    tip_wind, _ = estimate_capture_wind(positions, scene.rate, modes=modes, marker_node=nodes)
    assert np.isnan(tip_wind[:, 0]).all()
    assert np.isfinite(tip_wind[50:-50, 1:]).all()


def test_a_marker_drifting_freely_moves_with_the_wind():
    """Eq. 6.5 gives the wind relative to the moving branch: with no spring, damper or acceleration
    a marker drifting at constant velocity feels no drag, so the wind is its own velocity (DESIGN.md)."""
    rate, drift = 100.0, np.array([0.8, 0.0, -0.3])
    positions = (np.arange(300)[:, None, None] / rate) * drift + [[0.0, 1.0, 0.0]]
    free = MarkerDynamics(mass=np.ones(1), damping=np.zeros(1), stiffness=np.zeros(1), area=np.eye(3)[None] * 0.01,
                          drag_coefficient=0.5, air_density=1.2, is_free_wind=True)
    tip_wind = estimate_tip_wind(positions, positions[0], rate, free)
    assert np.allclose(tip_wind[15:-15, 0], drift, atol=1e-4)


def test_derivatives_are_exact_on_a_cubic_and_nan_near_gaps():
    rate = 100.0
    t = np.arange(200) / rate
    positions = np.zeros((200, 1, 3))
    positions[:, 0, 0] = 0.5 * t**3 - t**2 + 0.2 * t
    positions[100:105] = np.nan
    velocity, acceleration = differentiate_traces(positions, rate, 21)
    ok = np.isfinite(velocity[:, 0, 0])
    assert not ok[100:105].any() and ok[:100].all() and ok[105:].all()
    assert np.allclose(velocity[ok, 0, 0], 1.5 * t[ok] ** 2 - 2 * t[ok] + 0.2, atol=1e-9)
    assert np.allclose(acceleration[ok, 0, 0], 3 * t[ok] - 2, atol=1e-7)


def test_bad_estimate_input_is_refused(scene):
    with pytest.raises(CaptureContentError, match="no finite sample"):
        estimate_capture_wind(np.full((300, 3, 3), np.nan), 100.0)
    gappy = scene.truth.positions.copy()
    gappy[:200, 4] = np.nan
    with pytest.raises(CaptureContentError, match="rest pose"):
        estimate_capture_wind(gappy, scene.rate)
    with pytest.raises(ParameterError, match="derivative_time"):
        EstimateParams(derivative_time=0)


# ---- grid (6.3.3) ------------------------------------------------------------------------------------------

def test_grid_is_exact_for_a_linear_field_and_nearest_outside():
    rng = np.random.default_rng(0)
    n_frames = 9
    positions = np.repeat(rng.uniform(-1, 1, (1, 40, 3)), n_frames, axis=0)
    gradient = np.array([[0.5, 0.0, 0.1], [0.0, -0.3, 0.2], [0.4, 0.1, 0.0]])

    def linear(points, frame):
        return points @ gradient.T + [1.0 + 0.1 * frame, 0.0, 0.0]

    tip_wind = np.stack([linear(positions[f], f) for f in range(n_frames)])
    field = grid_tip_wind(positions, tip_wind, 100.0, GridParams(resolution=6, n_average=5))
    assert field.dimensions == (6, 6, 6) and field.n_frames == n_frames
    cells = field.cell_centres()
    hull = __import__("scipy.spatial", fromlist=["Delaunay"]).Delaunay(positions[0])
    inside = hull.find_simplex(cells) >= 0
    assert inside.any() and (~inside).any()
    frame = 4  # away from the ends, the 5-frame mean of a field linear in time is the field itself
    values = field.velocity[frame].reshape(-1, 3)
    assert np.allclose(values[inside], linear(cells[inside], frame), atol=1e-9)
    nearest = np.argmin(np.linalg.norm(cells[~inside][:, None] - positions[0][None], axis=-1), axis=1)
    assert np.allclose(values[~inside], tip_wind[frame][nearest], atol=1e-9)


def test_frames_without_estimates_take_the_nearest_frame():
    positions = np.random.default_rng(1).uniform(-1, 1, (6, 10, 3))
    tip_wind = np.ones((6, 10, 3))
    tip_wind[2:4] = np.nan
    field = grid_tip_wind(positions, tip_wind, 100.0, GridParams(resolution=4))
    assert np.allclose(field.velocity, 1.0)


# ---- turbulence (eq. 6.6-6.8) ------------------------------------------------------------------------------

def test_eq_6_7_without_production_decays_as_eq_6_8():
    params = TurbulenceParams()
    k0, eps0 = np.array([0.5, 2.0]), np.array([0.2, 0.1])
    k, eps = k0.copy(), eps0.copy()
    for _ in range(5000):  # the implicit eq. 6.7 branch (P > 0 selects it) with a vanishing production
        k, eps = step_k_epsilon(k, eps, np.full(2, 1e-300), 1e-3, params)
    closed_k, closed_eps = decay_k_epsilon(k0, eps0, 5.0, params.c_eps2)
    assert np.allclose(k, closed_k, rtol=2e-3) and np.allclose(eps, closed_eps, rtol=2e-3)
    # eq. 6.8 itself: n = 1/(C_eps2 - 1), t0 = n k0 / eps0, and dk/dt = -eps
    n = 1 / (params.c_eps2 - 1)
    assert np.allclose(decay_k_epsilon(k0, eps0, 0.0)[0], k0)
    h = 1e-6
    slope = (decay_k_epsilon(k0, eps0, 1.0 + h)[0] - decay_k_epsilon(k0, eps0, 1.0 - h)[0]) / (2 * h)
    assert np.allclose(slope, -decay_k_epsilon(k0, eps0, 1.0)[1], rtol=1e-6)
    assert np.allclose(decay_k_epsilon(k0, eps0, n * k0 / eps0)[0], k0 * 2.0**-n)
    # free-decay steps compose: many short steps are one long one
    k_steps, eps_steps = k0.copy(), eps0.copy()
    for _ in range(100):
        k_steps, eps_steps = step_k_epsilon(k_steps, eps_steps, np.zeros(2), 0.01, params)
    assert np.allclose(k_steps, decay_k_epsilon(k0, eps0, 1.0)[0], rtol=1e-10)


def test_tke_stays_between_its_limits_and_grows_under_strain():
    params = TurbulenceParams()
    n_frames, n = 400, 6
    axis = np.linspace(0, 1, n)
    shear = np.zeros((n_frames, n, n, n, 3))
    shear[..., 0] = 2.0 + 3.0 * axis[None, None, :, None]  # u(y): 3 1/s of shear
    uniform = np.zeros_like(shear)
    uniform[..., 0] = 2.0
    fields = {name: evolve_tke(WindField(origin=np.zeros(3), spacing=np.full(3, 0.2), velocity=velocity,
                                         tke=np.zeros(velocity.shape[:-1]), rate=100.0), params)
              for name, velocity in (("shear", shear), ("uniform", uniform))}
    for name, result in fields.items():
        speed = np.linalg.norm(result.velocity, axis=-1)
        assert (result.tke >= 1.5 * (params.min_intensity * speed) ** 2 - 1e-12).all(), name
        assert (result.tke <= 1.5 * (params.max_intensity * speed) ** 2 + 1e-12).all(), name
    background = 1.5 * (params.min_intensity * 2.0) ** 2
    assert np.allclose(fields["uniform"].tke, background)  # no strain, no production
    assert fields["shear"].tke[-1].mean() > 2 * background


def test_noise_has_the_von_karman_inertial_slope_and_unit_variance():
    rate, speed, length = 100.0, 3.0, 1.0
    noise = spectral_noise(2**14, (6,), rate, speed, length, np.random.default_rng(3))
    assert np.allclose(noise.std(axis=0), 1.0) and np.allclose(noise.mean(axis=0), 0.0, atol=1e-9)
    knee = speed / (np.sqrt(70.8) * length)
    slope = spectrum_slope(noise, rate, (5 * knee, 20.0))
    assert abs(slope - (-5 / 3)) < 0.1  # measured -1.66
    again = spectral_noise(2**14, (6,), rate, speed, length, np.random.default_rng(3))
    assert np.array_equal(noise, again)


def test_sonic_anemometer_spectrum_falls_like_the_model(shared_data):
    import io
    import zipfile

    archive = shared_data / "dyco-sonic" / "example_input_file.zip"
    if not archive.is_file():
        pytest.skip("dyco-sonic not present")
    with zipfile.ZipFile(archive) as handle:
        text = handle.read("example_input_file.csv").decode()
    header = text.split("\n", 1)[0].split(",")
    columns = [header.index(name) for name in ("U_[R350-B]", "V_[R350-B]")]
    wind = np.genfromtxt(io.StringIO(text), delimiter=",", skip_header=1, usecols=columns)
    wind = wind[np.isfinite(wind).all(axis=1)]
    mean = wind.mean(axis=0)
    along = (wind - mean) @ (mean / np.linalg.norm(mean))
    # FACTS.md: about -1.5 over 0.05-0.5 Hz and -1.9 over 0.5-5 Hz; the von Karman inertial range is -5/3
    for band in ((0.05, 0.5), (0.5, 5.0)):
        assert abs(spectrum_slope(along, 20.0, band, nperseg=4096) - (-5 / 3)) < 0.35


# ---- replay (6.3.3 wind effects on a tree, tree effects on wind) ---------------------------------------------

def test_replay_on_the_same_tree_sways_like_the_recording(scene, estimate):
    _, rest, field = estimate
    frames = high_wind_frames(scene)
    recorded = sway_amplitude(scene.truth.positions[frames], rest)
    sway = animate_tree(scene.tree, field, ReplayParams(seed=0))
    tips = scene.marker_node
    replayed = sway_amplitude(sway.positions[frames][:, tips], scene.tree.nodes[tips])
    assert 0.85 < replayed.mean() / recorded.mean() < 1.25  # measured 1.04
    assert np.corrcoef(recorded, replayed)[0, 1] > 0.7


def test_leeward_tips_move_less_than_windward_ones(scene, estimate):
    _, _, field = estimate
    frames = high_wind_frames(scene)
    tips = scene.marker_node
    windward = windward_tips(scene)
    ratios = {}
    for coefficient in (BranchMaterial().shelter_coefficient, 0.0):
        sway = animate_tree(scene.tree, field, ReplayParams(turbulence=False),
                            material=BranchMaterial(shelter_coefficient=coefficient))
        amplitude = sway_amplitude(sway.positions[frames][:, tips], scene.tree.nodes[tips])
        ratios[coefficient] = amplitude[~windward].mean() / amplitude[windward].mean()
    sheltered, open_crown = ratios[BranchMaterial().shelter_coefficient], ratios[0.0]
    assert sheltered < 0.95  # measured 0.82 (the recording: 0.84)
    assert open_crown - sheltered > 0.2  # measured 1.23 without sheltering


def test_replay_is_deterministic_with_a_seed_and_turbulence_varies_it(scene, estimate):
    _, _, field = estimate
    short = 250
    first = animate_tree(scene.tree, field, ReplayParams(seed=4), n_frames=short).positions
    again = animate_tree(scene.tree, field, ReplayParams(seed=4), n_frames=short).positions
    other = animate_tree(scene.tree, field, ReplayParams(seed=5), n_frames=short).positions
    calm = animate_tree(scene.tree, field, ReplayParams(turbulence=False), n_frames=short).positions
    assert np.array_equal(first, again)
    assert not np.allclose(first, other) and not np.allclose(first, calm)
    assert first.shape == (short, scene.tree.n_nodes, 3) and np.isfinite(first).all()


def test_any_tree_can_be_animated_in_the_field(estimate):
    _, _, field = estimate
    other = grow_procedural_tree(None, seed=11)
    sway = animate_tree(other, field, ReplayParams(seed=0), n_frames=field.n_frames + 50)
    assert sway.positions.shape == (field.n_frames + 50, other.n_nodes, 3)
    moved = np.linalg.norm(sway.positions[-200:] - other.nodes[None], axis=-1).max()
    assert 0.002 < moved < 0.5  # it sways, and stays a tree


# ---- trees from curves, USD layers -------------------------------------------------------------------------

def test_tree_from_chains_rebuilds_the_branches(scene):
    points, counts, widths = branch_curves(scene.tree)
    rebuilt = tree_from_chains(points, counts, widths)
    assert rebuilt.n_nodes == scene.tree.n_nodes
    again, again_counts, again_widths = branch_curves(rebuilt)
    assert np.array_equal(again_counts, counts) and np.allclose(again, points) and np.allclose(again_widths, widths)
    broken = points.copy()
    broken[counts[0]] += 0.3  # the second curve no longer starts on the first
    with pytest.raises(LayerContentError, match="does not start on an earlier branch"):
        tree_from_chains(broken, counts, widths)


def test_wind_layer_round_trip_passes_check(tmp_path, estimate):
    _, _, field = estimate
    short = WindField(origin=field.origin, spacing=field.spacing, velocity=field.velocity[:40], tke=field.tke[:40],
                      rate=field.rate)
    path = write_wind_layer(tmp_path / "wind.usda", short, LayerProvenance("test"))
    assert [p for p in check_file(path) if p.severity == "error"] == []
    back = read_wind_layer(open_stage(path))
    assert back.dimensions == short.dimensions and back.n_frames == 40 and back.rate == short.rate
    assert np.allclose(back.velocity, short.velocity, atol=1e-5) and np.allclose(back.tke, short.tke, rtol=1e-6)
    assert np.allclose(back.origin, short.origin, atol=1e-6) and np.allclose(back.spacing, short.spacing, atol=1e-6)
    # x-fastest order as the schema says: cell (1, 0, 0) is the second value
    stage = open_stage(path)
    vel = stage.GetPrimAtPath("/Wind").GetAttribute("vel").Get(3)
    assert np.allclose(vel[1], short.velocity[3, 1, 0, 0], atol=1e-5)


def test_animation_layer_plays_and_reads_back_as_the_tree(tmp_path, scene):
    positions = scene.node_positions[:30]
    path = write_animation_layer(tmp_path / "anim.usda", scene.tree, positions, scene.rate, LayerProvenance("test"))
    assert [p for p in check_file(path) if p.severity == "error"] == []
    stage = open_stage(path)
    assert len(stage.GetPrimAtPath("/Tree/Branches").GetAttribute("points").GetTimeSamples()) == 30
    rebuilt = read_tree_structure(stage)  # first frame, the rest pose
    assert rebuilt.n_nodes == scene.tree.n_nodes
    assert np.allclose(np.sort(rebuilt.nodes, axis=0), np.sort(positions[0], axis=0), atol=1e-6)
