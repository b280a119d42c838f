"""``nrusd track``: markers layer in, traces layer out (3.4.1, 3.4.5); bad input gives one line and exit 2."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

from nrusd.capture.model import Provenance
from nrusd.usd import (
    DISPUTED_PATH,
    TRACES_PATH,
    UNUSED_PATH,
    LayerProvenance,
    check_file,
    open_stage,
    read_markers,
    read_per_trace,
    read_traces,
    write_markers_layer,
)
from nrusd.eval.track_scenes import swinging_ropes


def markers_layer(path, frames):
    write_markers_layer(path, frames, LayerProvenance(tool="test"))
    return path


@pytest.fixture(scope="module")
def scene():
    return swinging_ropes(21, 4.0, gap_rate=0.3, ghost_rate=10.0, jitter=0.0005, n_actor=6)


def errors_of(path):
    return [p for p in check_file(path) if p.severity == "error"]


def test_track_writes_a_checked_layer_over_its_input(tmp_path, run_cli):
    frames, truth, ropes = swinging_ropes(20, 4.0, gap_rate=0.3, ghost_rate=10.0, jitter=0.0005)
    source = markers_layer(tmp_path / "markers.usdc", frames)
    out = tmp_path / "traces.usda"
    code, stdout, stderr = run_cli("track", source, "-o", out, "-q", "--order", "3", "--search-radius", "0.05")
    assert code == 0, stderr
    assert "3 rope(s)" in stderr and str(out) in stdout
    assert errors_of(out) == []
    stage = open_stage(out)
    assert [p.endswith("markers.usdc") for p in stage.GetRootLayer().subLayerPaths] == [True]
    traces = read_traces(stage, TRACES_PATH)
    unused, disputed = read_markers(stage, UNUSED_PATH), read_markers(stage, DISPUTED_PATH)
    assert int((traces.provenance == Provenance.MEASURED).sum()) + unused.n_points + disputed.n_points == frames.n_points
    composed = read_markers(stage, "/Capture/Markers")  # the input composes underneath
    assert composed.n_points == frames.n_points
    per_trace = read_per_trace(stage, TRACES_PATH)
    assert sorted(np.bincount(per_trace["rope"][per_trace["rope"] >= 0])) == [4, 4, 4]
    recorded = stage.GetRootLayer().customLayerData["nrusd"]
    assert recorded["tool"] == "track" and recorded["parameters"]["track"]["order"] == 3
    assert recorded["parameters"]["track"]["search_radius"] == 0.05


def test_track_notes_ropes_of_a_single_marker(tmp_path, run_cli):
    frames, _, _ = swinging_ropes(20, 2.0)
    source = markers_layer(tmp_path / "markers.usdc", frames)
    code, _, stderr = run_cli("track", source, "-o", tmp_path / "traces.usda", "-q")
    assert code == 0 and "single marker" not in stderr
    code, _, stderr = run_cli("track", source, "-o", tmp_path / "linked.usda", "-q", "--rope-link-distance", "0.01")
    assert code == 0, stderr
    # every marker a rope of its own (the anchored ones, never moving, then go as glints)
    assert re.search(r"nrusd track: note: (\d+) of \1 ropes hold a single marker", stderr)


def test_track_parts_ropes_hanging_closer_together_than_their_markers(tmp_path, run_cli):
    from nrusd.capture.rigs import make_scene

    # ropes 0.12 m apart, their markers 0.2 m along them: side by side they link first, into one group
    # whose spanning tree branches; cut where it branches, the group parts into the five ropes
    scene = make_scene("dangling-ropes", seed=1, duration=2.0, rope_spacing=0.12)
    source = markers_layer(tmp_path / "markers.usdc", scene.frames)
    code, _, stderr = run_cli("track", source, "-o", tmp_path / "traces.usda", "-q")
    assert code == 0 and "note:" not in stderr and "5 rope(s) of [5, 5, 5, 5, 5] markers" in stderr, stderr


def test_a_rope_whose_rest_segments_differ_widely_is_noted(capsys):
    from nrusd.cli.track import UNEVEN_REST_RATIO, note_doubtful_ropes
    from nrusd.rope.structure import RopeStructure

    # ropes hung 0.08 m apart with markers 0.2 m along them stay paired: a rope down, across, up
    ropes = (np.arange(5), np.arange(5, 15))
    even, zigzag = np.full(4, 0.2), np.array([0.2, 0.2, 0.2, 0.2, 0.07, 0.2, 0.2, 0.2, 0.2])
    note_doubtful_ropes("track", RopeStructure(ropes, (even, zigzag)))
    assert re.fullmatch(r"nrusd track: note: rope 1's rest segments range 0\.070-0\.200 m, .* --n-ropes, .*\n",
                        capsys.readouterr().err)
    note_doubtful_ropes("track", RopeStructure(ropes, (even, np.full(9, 0.2) * (1 + np.arange(9) / 9))))
    assert capsys.readouterr().err == ""  # within UNEVEN_REST_RATIO
    assert UNEVEN_REST_RATIO < 0.2 / 0.07


def test_track_separates_an_actor_by_region_and_reads_a_params_file(tmp_path, run_cli, scene):
    frames, truth, ropes = scene
    source = markers_layer(tmp_path / "markers.usdc", frames)
    n_rope = sum(len(r) for r in ropes)
    rest = truth.positions[0, :n_rope]
    region = [*(rest.min(0) - 0.05), *(rest.max(0) + 0.05)]
    params = tmp_path / "track.toml"
    params.write_text("[track]\norder = 3\n")
    out = tmp_path / "traces.usdc"
    code, _, stderr = run_cli("track", source, "-o", out, "-q", "--rope-region", *region, "--params", params)
    assert code == 0, stderr
    assert errors_of(out) == []
    stage = open_stage(out)
    traces = read_traces(stage, TRACES_PATH)
    rope_of = read_per_trace(stage, TRACES_PATH)["rope"]
    assert int((rope_of >= 0).sum()) == n_rope and int((rope_of < 0).sum()) == truth.n_markers - n_rope
    assert (traces.provenance[:, rope_of >= 0] == Provenance.TEMPORARY).any()
    recorded = stage.GetRootLayer().customLayerData["nrusd"]["parameters"]
    assert recorded["track"]["order"] == 3 and json.loads(recorded["rope_region"]) == pytest.approx(region)


def test_track_bad_inputs_give_one_line_and_no_output(tmp_path, run_cli, scene):
    frames = scene[0]
    good = markers_layer(tmp_path / "markers.usdc", frames)
    empty = tmp_path / "empty.usda"
    empty.write_text("")
    tracked = tmp_path / "tracked.usda"  # sublayers the markers, so it can be tracked again
    code, _, err = run_cli("track", good, "-o", tracked, "-q")
    assert code == 0, err
    out = tmp_path / "out.usda"
    cases = [
        ((tmp_path / "missing.usd", "-o", out), "no such file"),
        ((empty, "-o", out), "empty"),
        ((tracked, "-o", out), None),
        ((good, "-o", out, "--order", "5"), "order"),
        ((good, "-o", out, "--adaptive-order", "--order-residual-decay", "0"), "order_residual_decay"),
        ((good, "-o", out, "--assignment", "greedy"), "assignment"),
        ((good, "-o", out, "--gamma", "0.1", "0.1"), "gamma"),
        ((good, "-o", out, "--rope-ids", "999"), "rope ids"),
        ((good, "-o", out, "--rest-quantile", "1.5"), "rest_quantile"),
        ((good, "-o", tmp_path / "out.txt"), "must end in"),
    ]
    for args, message in cases:
        out.unlink(missing_ok=True)
        code, _, err = run_cli("track", *args, "-q")
        if message is None:
            assert code == 0, err
            continue
        assert code == 2, (args, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and "Traceback" not in err, (args, err)
        assert not out.exists()


def test_track_refuses_a_layer_without_markers(tmp_path, run_cli):
    from nrusd.capture.model import CaptureMeta, LabeledTraces
    from nrusd.usd import write_traces_layer

    meta = CaptureMeta(rate=100.0)
    traces = LabeledTraces.from_positions(np.zeros((5, 2, 3)) + np.arange(2)[None, :, None], meta)
    layer = tmp_path / "no_markers.usda"
    write_traces_layer(layer, traces, LayerProvenance(tool="test"))
    code, _, err = run_cli("track", layer, "-o", tmp_path / "out.usda", "-q")
    assert code == 2 and "/Capture/Markers" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out.usda").exists()


def test_track_with_adaptive_order_and_conflict_assignment_records_them(tmp_path, run_cli, scene):
    frames = scene[0]
    source = markers_layer(tmp_path / "markers.usdc", frames)
    out = tmp_path / "traces.usdc"
    code, _, stderr = run_cli("track", source, "-o", out, "-q", "--order", "3", "--adaptive-order",
                              "--assignment", "conflicts")
    assert code == 0, stderr
    assert errors_of(out) == []
    stage = open_stage(out)
    recorded = stage.GetRootLayer().customLayerData["nrusd"]["parameters"]["track"]
    assert recorded["adaptive_order"] is True and recorded["assignment"] == "conflicts"
    traces = read_traces(stage, TRACES_PATH)
    left = read_markers(stage, UNUSED_PATH).n_points + read_markers(stage, DISPUTED_PATH).n_points
    assert int((traces.provenance == Provenance.MEASURED).sum()) + left == frames.n_points
