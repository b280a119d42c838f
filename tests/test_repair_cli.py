"""nrusd repair on a traces layer: swaps undone, unused data added back, gaps filled; bad input exits 2."""
from __future__ import annotations

import json

import numpy as np
import pytest
from test_repair_stretch import make_swinging_ropes

from nrusd.capture.model import LabeledTraces, Provenance, UnlabeledFrames
from nrusd.usd import (
    TRACES_PATH,
    UNUSED_PATH,
    LayerProvenance,
    check_file,
    open_stage,
    read_markers,
    read_per_trace,
    read_traces,
    write_traces_layer,
)


@pytest.fixture
def traces_layer(tmp_path):
    """A traces layer with one long gap, one gap whose samples sit in /Capture/Unused, and a far ghost."""
    truth, structure = make_swinging_ropes(n_frames=150, seed=2)
    positions = truth.positions.copy()
    positions[40:90, 2] = np.nan
    positions[100:110, 7] = np.nan
    traces = LabeledTraces.from_positions(positions, truth.meta)
    frames = [np.zeros((0, 3)) for _ in range(150)]
    for f in range(100, 110):
        frames[f] = truth.positions[[f], 7]
    frames[5] = np.array([[9.0, 9.0, 9.0]])
    unused = UnlabeledFrames.from_frames(frames, truth.meta)
    rope_of = structure.rope_of_trace(traces.n_markers)
    order = np.concatenate([np.arange(len(r)) for r in structure.ropes])
    path = write_traces_layer(tmp_path / "traces.usda", traces, LayerProvenance(tool="test"), unused=unused,
                              per_trace={"rope": rope_of, "orderAlongRope": order})
    return path, truth, structure


def test_repair_fills_gaps_and_adds_unused_data(run_cli, traces_layer, tmp_path):
    path, truth, structure = traces_layer
    out = tmp_path / "repaired.usdc"
    code, stdout, err = run_cli("repair", path, "-o", out)
    assert code == 0, err
    assert "10 unused location(s) added back" in stdout and "0 still missing" in stdout
    assert "0 stretching sample(s) given up" in stdout  # the true traces keep the rope
    assert [p for p in check_file(out) if p.severity == "error"] == []
    stage = open_stage(out)
    repaired = read_traces(stage, TRACES_PATH)
    assert (repaired.provenance[100:110, 7] == Provenance.RECOVERED_UNUSED).all()
    assert (repaired.provenance[40:90, 2] == Provenance.MIDPOINT).all()
    np.testing.assert_allclose(repaired.positions[100:110, 7], truth.positions[100:110, 7], atol=1e-6)
    error = np.linalg.norm(repaired.positions[40:90, 2] - truth.positions[40:90, 2], axis=-1).mean()
    assert error < 0.02
    remaining = read_markers(stage, UNUSED_PATH)
    assert remaining.n_points == 1 and np.allclose(remaining.positions, 9.0)
    per_trace = read_per_trace(stage, TRACES_PATH)
    np.testing.assert_allclose(per_trace["restLengthToNext"][structure.ropes[0][:-1]], 0.2, atol=1e-6)
    layer_data = stage.GetRootLayer().customLayerData["nrusd"]
    assert layer_data["tool"] == "repair" and "gaps" in layer_data["parameters"]
    assert stage.GetRootLayer().subLayerPaths == ["traces.usda"]


def test_repair_takes_parameters_from_flags(run_cli, traces_layer, tmp_path):
    path, truth, _ = traces_layer
    out = tmp_path / "midpoint.usda"
    code, _, err = run_cli("repair", path, "-o", out, "--gap-method", "midpoint", "--swap-method", "brute",
                           "--unused-max-distance", "0.0001")
    assert code == 0, err
    stage = open_stage(out)
    repaired = read_traces(stage, TRACES_PATH)
    # no unused location is that close to the previous sample: the gap was filled instead
    assert (repaired.provenance[100:110, 7] == Provenance.MIDPOINT).all()
    assert stage.GetRootLayer().customLayerData["nrusd"]["parameters"]["gaps"]["method"] == "midpoint"


def test_repair_runs_the_rope_chains_rounds_and_loses_no_location(run_cli, tmp_path):
    from test_repair_unused import _jumping_end_scene

    # a rope end's trace jumps at frame 41 to another marker for 40 frames while its own marker goes on
    # in the unused data: 'nrusd repair' switches back as 'nrusd rope' does, and the other marker's run
    # is unused data again
    traces, unused, structure, true_end = _jumping_end_scene(other_seen_before=0)
    rope_of = structure.rope_of_trace(traces.n_markers)
    path = write_traces_layer(tmp_path / "jumped.usda", traces, LayerProvenance(tool="test"), unused=unused,
                              per_trace={"rope": rope_of, "orderAlongRope": np.arange(3),
                                         "restLengthToNext": np.array([0.2, 0.2, 0.0])})
    out = tmp_path / "repaired.usda"
    code, stdout, err = run_cli("repair", path, "-o", out, "--max-rounds", "2")
    assert code == 0, err
    assert "rope 0 (3 markers) converged" in err and "1 converged" in stdout
    stage = open_stage(out)
    repaired, left = read_traces(stage, TRACES_PATH), read_markers(stage, UNUSED_PATH)
    np.testing.assert_allclose(repaired.positions[:, 2], true_end, atol=1e-6)
    np.testing.assert_allclose(left.positions, traces.positions[41:81, 2], atol=1e-6)
    assert traces.present.sum() + unused.n_points == repaired.present.sum() + left.n_points
    result = stage.GetRootLayer().customLayerData["nrusd"]["parameters"]
    assert result["max_rounds"] == 2 and json.loads(result["result"])["switched_at_jumps"] == 1


@pytest.mark.parametrize("content", [None, "", "#usda 1.0\n(\n", "not usd at all"])
def test_unreadable_input_is_one_line_and_exit_2(run_cli, tmp_path, content):
    path = tmp_path / "in.usda"
    if content is not None:
        path.write_text(content)
    out = tmp_path / "out.usda"
    code, _, err = run_cli("repair", path, "-o", out)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()


def test_traces_without_rope_structure_exit_2(run_cli, tmp_path):
    truth, _ = make_swinging_ropes(n_frames=20)
    path = write_traces_layer(tmp_path / "plain.usda", truth, LayerProvenance(tool="test"))
    code, _, err = run_cli("repair", path, "-o", tmp_path / "out.usda")
    assert code == 2 and "rope structure" in err
    assert not (tmp_path / "out.usda").exists()


def test_bad_parameter_exits_2_before_reading(run_cli, traces_layer, tmp_path):
    path, _, _ = traces_layer
    code, _, err = run_cli("repair", path, "-o", tmp_path / "out.usda", "--swap-alpha", "2")
    assert code == 2 and "alpha" in err and err.count("\n") == 1
    for flag, value, name in (("--max-rounds", "0", "max_rounds"), ("--swap-method", "fast", "swap_method")):
        code, _, err = run_cli("repair", path, "-o", tmp_path / "out.usda", flag, value)
        assert code == 2 and name in err and err.count("\n") == 1
    assert not (tmp_path / "out.usda").exists()
    code, _, err = run_cli("repair", path, "-o", tmp_path / "out.txt")
    assert code == 2 and "out.txt" in err


def test_rope_structure_round_trips_through_per_trace_arrays():
    from nrusd.errors import ParameterError
    from nrusd.rope.structure import (
        RopeStructure,
        structure_from_per_trace,
        structure_to_per_trace,
    )

    structure = RopeStructure((np.array([4, 0, 2]), np.array([1, 3])), (np.array([0.1, 0.2]), np.array([0.3])))
    per_trace = structure_to_per_trace(structure, 6)
    assert per_trace["rope"].tolist() == [0, 1, 0, 1, 0, -1]
    back = structure_from_per_trace(per_trace)
    assert [r.tolist() for r in back.ropes] == [[4, 0, 2], [1, 3]]
    np.testing.assert_allclose(np.concatenate(back.rest_lengths), [0.1, 0.2, 0.3])
    with pytest.raises(ParameterError, match="positions are needed"):
        structure_from_per_trace({"rope": per_trace["rope"], "orderAlongRope": per_trace["orderAlongRope"]})
