"""Tree motion repair (2.5) against the truth of a swaying branch whose motion is known."""
import numpy as np
import pytest

from nrusd.capture import CaptureMeta, LabeledTraces, Provenance
from nrusd.errors import ParameterError
from nrusd.repair.tree_motion import (
    TreeRepairParams,
    detect_spikes,
    fill_large_gaps,
    fill_small_gaps,
    repair_tree_motion,
    replace_spikes,
    topological_neighbour,
)

RATE = 100.0


def swaying_branch(n_frames=3000, n_markers=8, seed=0):
    """A cantilever branch of markers 10 cm apart swaying in gusty wind, low wind then high wind.

    Amplitude grows with distance from the base and the phase lags along the branch,
    as for the first bending mode of a tapered branch (2.5.3: tips move most).
    Returns (truth (F, M, 3), parent (M,), low-wind frames (F,) bool).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / RATE
    ramp = np.clip((t - t[-1] / 2) / 2.0 + 0.5, 0, 1)  # low wind to high wind over 2 s
    wind = (0.3 + 0.7 * ramp) * (1 + 0.3 * np.sin(2 * np.pi * 0.07 * t))
    s = np.arange(n_markers) / (n_markers - 1)  # 0 at base, 1 at tip
    amplitude = 0.08 * s ** 1.5
    phase = 0.4 * s
    sway = np.sin(2 * np.pi * 1.1 * t[:, None] - phase) + 0.3 * np.sin(2 * np.pi * 2.7 * t[:, None] - 2 * phase)
    truth = np.zeros((n_frames, n_markers, 3))
    truth[..., 0] = 0.7 * s * 1.0 + wind[:, None] * amplitude * sway
    truth[..., 1] = 1.0 + 0.6 * s - 0.2 * (wind[:, None] * amplitude * sway) ** 2
    truth[..., 2] = 0.3 * wind[:, None] * amplitude * np.cos(2 * np.pi * 0.8 * t[:, None] - phase)
    truth += rng.normal(scale=2e-4, size=truth.shape)  # marker jitter
    parent = np.arange(-1, n_markers - 1)
    return truth, parent, t < t[-1] / 2 - 1.0


def as_traces(positions):
    return LabeledTraces.from_positions(positions, CaptureMeta(rate=RATE))


def test_spikes_are_found_and_bridged():
    truth, _, _ = swaying_branch()
    rng = np.random.default_rng(1)
    popped = truth.copy()
    frames = rng.choice(np.arange(10, len(truth) - 10), size=40, replace=False)
    columns = rng.integers(0, truth.shape[1], size=40)
    popped[frames, columns] += rng.choice([-1, 1], size=(40, 3)) * 0.04
    traces = as_traces(popped)
    spikes = detect_spikes(traces)
    true_spikes = np.zeros_like(spikes)
    true_spikes[frames, columns] = True
    recall = (spikes & true_spikes).sum() / true_spikes.sum()
    precision = (spikes & true_spikes).sum() / max(spikes.sum(), 1)
    assert recall >= 0.95 and precision >= 0.9, (recall, precision)
    repaired = replace_spikes(traces, spikes)
    assert (repaired.provenance[spikes] == Provenance.SPIKE_REPLACED).all()
    error = np.linalg.norm(repaired.positions[true_spikes & spikes] - truth[true_spikes & spikes], axis=1)
    assert error.mean() < 0.002  # 2 mm after removing 40 mm pops


def test_clean_trace_has_no_spikes():
    truth, _, _ = swaying_branch(n_frames=1500)
    assert detect_spikes(as_traces(truth)).sum() <= 2


@pytest.mark.parametrize("gap_length", [10, 40, 90])
def test_small_gaps_follow_neighbours_better_than_linear(gap_length):
    truth, _, _ = swaying_branch()
    rng = np.random.default_rng(gap_length)
    holed = truth.copy()
    gaps = []
    for column in (2, 4, 6):
        for start in rng.choice(np.arange(100, len(truth) - 200, 200), size=5, replace=False):
            holed[start:start + gap_length, column] = np.nan
            gaps.append((column, start))
    traces = as_traces(holed)
    filled = fill_small_gaps(traces)
    assert not np.isnan(filled.positions).any()
    assert set(np.unique(filled.provenance[np.isnan(holed[..., 0])])) == {Provenance.NEIGHBOUR}
    ours, linear = [], []
    for column, start in gaps:
        span = slice(start, start + gap_length)
        ours.append(np.linalg.norm(filled.positions[span, column] - truth[span, column], axis=1).mean())
        a, b = truth[start - 1, column], truth[start + gap_length, column]
        u = (np.arange(1, gap_length + 1) / (gap_length + 1))[:, None]
        linear.append(np.linalg.norm((1 - u) * a + u * b - truth[span, column], axis=1).mean())
    assert np.mean(ours) < 0.5 * np.mean(linear), (np.mean(ours), np.mean(linear))


def test_gap_at_trace_start_holds_neighbour_offset():
    truth, _, _ = swaying_branch(n_frames=800)
    holed = truth.copy()
    holed[:30, 3] = np.nan
    filled = fill_small_gaps(as_traces(holed))
    error = np.linalg.norm(filled.positions[:30, 3] - truth[:30, 3], axis=1)
    assert error.max() < 0.01


@pytest.mark.parametrize("sort_by_displacement", [True, False])
def test_large_gap_regression_beats_holding_still(sort_by_displacement):
    truth, parent, low_wind = swaying_branch()
    holed = truth.copy()
    tip = truth.shape[1] - 1
    holed[~low_wind, tip] = np.nan  # the tip is lost for the whole high-wind half (2.5.3)
    params = TreeRepairParams(sort_by_displacement=sort_by_displacement)
    filled = fill_large_gaps(as_traces(holed), parent, low_wind, params)
    target = ~low_wind
    assert (filled.provenance[target, tip] == Provenance.REGRESSION).all()
    error = np.linalg.norm(filled.positions[target, tip] - truth[target, tip], axis=1).mean()
    hold = np.linalg.norm(truth[low_wind, tip].mean(0) - truth[target, tip], axis=1).mean()
    assert error < 0.35 * hold, (error, hold)


def test_topological_neighbour_prefers_base_side():
    parent = np.array([-1, 0, 1, 2, 1])  # 0-1-2-3 with 4 off node 1
    usable = np.array([True, True, True, False, True])
    assert topological_neighbour(parent, 3, usable) == 2
    assert topological_neighbour(parent, 2, np.array([True, True, False, True, True])) == 1
    assert topological_neighbour(parent, 0, np.zeros(5, bool)) is None


def test_whole_chain_reports_and_nothing_measured_changes():
    truth, parent, low_wind = swaying_branch()
    holed = truth.copy()
    holed[~low_wind, -1] = np.nan
    holed[500:520, 3] = np.nan
    holed[700, 2] += 0.05
    traces = as_traces(holed)
    repaired, report = repair_tree_motion(traces, parent, low_wind)
    assert report.n_spikes >= 1 and report.n_regression_samples == (~low_wind).sum()
    assert report.n_still_missing == 0
    kept = repaired.provenance == Provenance.MEASURED
    np.testing.assert_array_equal(repaired.positions[kept], traces.positions[kept])


def test_bad_parameters_name_themselves():
    with pytest.raises(ParameterError, match="spike_window"):
        TreeRepairParams(spike_window=4)
    with pytest.raises(ParameterError, match="large_gap_share"):
        TreeRepairParams(large_gap_share=1.5)
    truth, parent, low_wind = swaying_branch(n_frames=200)
    with pytest.raises(ParameterError, match="parent"):
        fill_large_gaps(as_traces(truth), parent[:-1], low_wind)


def test_skeleton_cli_repairs_a_gappy_rig_capture(run_cli, tmp_path):
    from nrusd.capture import traces_from_labeled_frames
    from nrusd.capture.rigs import make_scene
    from nrusd.tree.skeleton import merge_duplicate_traces
    from nrusd.usd import LayerProvenance, check_file, open_stage, read_traces, write_traces_layer

    scene = make_scene("tree-branches", 2, duration=8.0)
    observed = traces_from_labeled_frames(scene.frames, n_markers=scene.truth.n_markers)
    observed = observed.replace(names=scene.truth.names)
    source = write_traces_layer(tmp_path / "observed.usda", observed, LayerProvenance("test"))
    code, out, err = run_cli("skeleton", source, "-o", tmp_path / "sk.usda", "--repair")
    assert code == 0, err
    repaired = read_traces(open_stage(tmp_path / "sk_repaired.usda"), "/Capture/Traces")
    merged, _ = merge_duplicate_traces(observed, 0.01)
    assert repaired.present.sum() > merged.present.sum()
    filled = np.isin(repaired.provenance, [Provenance.NEIGHBOUR, Provenance.LINEAR, Provenance.REGRESSION])
    truth = scene.truth.positions[:, [scene.truth.names.index(n) for n in repaired.names]]
    error = np.linalg.norm(repaired.positions[filled] - truth[filled], axis=1)
    assert filled.sum() > 100 and np.median(error) < 0.01, (filled.sum(), np.median(error))
    for path in (tmp_path / "sk.usda", tmp_path / "sk_repaired.usda"):
        assert [p for p in check_file(path) if p.severity == "error"] == []


def test_skeleton_cli_rejects_bad_training_frames(run_cli, tmp_path):
    truth, _, _ = swaying_branch(n_frames=100, n_markers=4)
    from nrusd.usd import LayerProvenance, write_traces_layer

    source = write_traces_layer(tmp_path / "t.usda", as_traces(truth), LayerProvenance("test"))
    code, _, err = run_cli("skeleton", source, "-o", tmp_path / "sk.usda", "--repair", "--train-frames", "50", "500")
    assert code == 2 and "--train-frames" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "sk.usda").exists()
