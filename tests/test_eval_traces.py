"""evaluate_traces and 'nrusd eval traces' against known truth."""
from __future__ import annotations

import json

import numpy as np
import pytest

from nrusd.capture.model import LabeledTraces
from nrusd.eval.traces import evaluate_traces
from nrusd.repair.gaps import fill_gaps
from nrusd.usd import LayerProvenance, write_traces_layer
from test_repair_stretch import make_swinging_ropes


@pytest.fixture(scope="module")
def ropes():
    return make_swinging_ropes(n_frames=200, seed=4)


def test_truth_scores_perfectly_even_with_shuffled_ids(ropes):
    truth, structure = ropes
    order = np.random.default_rng(0).permutation(truth.n_markers)
    shuffled = LabeledTraces.from_positions(truth.positions[:, order], truth.meta, ids=np.arange(100, 110))
    scores = evaluate_traces(shuffled, truth)
    assert scores["labeling_accuracy"] == 1.0 and scores["coverage"] == 1.0
    assert scores["swaps_left"] == 0 and scores["n_unmapped_traces"] == 0 and scores["n_fragmented_markers"] == 0
    assert scores["gap_error"] == {}


def test_a_swap_left_in_the_output_is_counted(ropes):
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[150:, [3, 8]] = positions[150:, [8, 3]]  # 50 of 200 frames on the wrong trace, in two traces
    scores = evaluate_traces(LabeledTraces.from_positions(positions, truth.meta), truth, structure)
    assert scores["swaps_left"] == 2
    assert scores["labeling_accuracy"] == pytest.approx(1 - 2 * 50 / (200 * 10))
    assert scores["stretch"]["stretched_where_truth_is_not"] > 0
    assert scores["stretch"]["max_ratio"] > 1.12


def test_ghosts_count_as_wrong_and_gap_error_is_binned_by_length(ropes):
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[20, 1] += 0.5  # a ghost taken by a trace
    positions[30:37, 2] = np.nan
    positions[100:160, 4] = np.nan
    filled = fill_gaps(LabeledTraces.from_positions(positions, truth.meta), structure)
    scores = evaluate_traces(filled, truth, structure)
    n_captured = 200 * 10 - 7 - 60
    assert scores["n_captured_samples"] == n_captured
    assert scores["labeling_accuracy"] == pytest.approx(1 - 1 / n_captured)
    assert set(scores["gap_error"]) == {"5-9", "50-99"}
    assert scores["gap_error"]["50-99"]["n_samples"] == 60
    direct = np.linalg.norm(filled.positions[100:160, 4] - truth.positions[100:160, 4], axis=-1).mean() * 1000
    assert scores["gap_error"]["50-99"]["mean_error_mm"] == pytest.approx(direct)


def test_eval_cli_prints_json_and_text(run_cli, ropes, tmp_path):
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[150:, [3, 8]] = positions[150:, [8, 3]]
    output = LabeledTraces.from_positions(positions, truth.meta)
    rope_of = structure.rope_of_trace(10)
    order = np.concatenate([np.arange(5), np.arange(5)])
    out_path = write_traces_layer(tmp_path / "out.usda", output, LayerProvenance(tool="test"),
                                  per_trace={"rope": rope_of, "orderAlongRope": order})
    truth_path = write_traces_layer(tmp_path / "truth.usda", truth, LayerProvenance(tool="test"))
    code, out, err = run_cli("eval", "traces", out_path, "--truth", truth_path, "--json")
    assert code == 0, err
    scores = json.loads(out)
    assert scores["swaps_left"] == 2 and "stretch" in scores
    code, out, _ = run_cli("eval", "traces", out_path, "--truth", truth_path)
    assert code == 0 and "labeling accuracy" in out and "swaps left         2" in out


def test_eval_cli_bad_input_exits_2(run_cli, ropes, tmp_path):
    truth, _ = ropes
    truth_path = write_traces_layer(tmp_path / "truth.usda", truth, LayerProvenance(tool="test"))
    code, _, err = run_cli("eval", "traces", tmp_path / "missing.usda", "--truth", truth_path)
    assert code == 2 and "missing.usda" in err and err.count("\n") == 1
    short = LabeledTraces.from_positions(truth.positions[:50], truth.meta)
    short_path = write_traces_layer(tmp_path / "short.usda", short, LayerProvenance(tool="test"))
    code, _, err = run_cli("eval", "traces", short_path, "--truth", truth_path)
    assert code == 2 and "frames" in err
    code, _, err = run_cli("eval", "traces", short_path)
    assert code == 2 and "--truth" in err
