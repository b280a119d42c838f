"""nrusd synth: three layers that pass check and read back equal to the scene; bad input exits 2."""
from __future__ import annotations

import numpy as np
import pytest

from nrusd.capture.rigs import ArtifactParams, make_scene
from nrusd.usd import TRACES_PATH, MARKERS_PATH, check_file, open_stage, read_markers, read_per_trace, read_traces
from nrusd.usd.truth import CURVES_FILE, MARKERS_FILE, TRUTH_FILE, read_rope_curves

FLOAT32 = dict(rtol=0, atol=2e-6)  # metres: float32 rounding of positions within a few metres


def _errors(path):
    return [problem for problem in check_file(path) if problem.severity == "error"]


def test_synth_writes_three_checked_layers_equal_to_the_scene(tmp_path, run_cli):
    out = tmp_path / "dropping"
    code, stdout, stderr = run_cli("synth", "dropping-rope", "--seed", 3, "--duration", 2.2, "--gap-rate", 0.5,
                                   "-o", out)
    assert code == 0, stderr
    assert sorted(p.name for p in out.iterdir()) == sorted([MARKERS_FILE, TRUTH_FILE, CURVES_FILE])
    for path in out.iterdir():
        assert _errors(path) == []
    scene = make_scene("dropping-rope", seed=3, duration=2.2, artifacts=ArtifactParams(gap_rate=0.5))

    markers = read_markers(open_stage(out / MARKERS_FILE), MARKERS_PATH)
    np.testing.assert_array_equal(markers.frame_offsets, scene.frames.frame_offsets)
    np.testing.assert_allclose(markers.positions, scene.frames.positions, **FLOAT32)
    assert markers.meta.rate == 100.0 and markers.meta.source_format == "synthetic"
    assert markers.meta.conversions == ("synthesized by the 'dropping-rope' rig from seed 3",)

    truth_stage = open_stage(out / TRUTH_FILE)
    truth = read_traces(truth_stage, TRACES_PATH)
    np.testing.assert_allclose(truth.positions, scene.truth.positions, **FLOAT32)
    assert truth.names == scene.truth.names
    per_trace = read_per_trace(truth_stage, TRACES_PATH)
    np.testing.assert_array_equal(per_trace["rope"], scene.rope_of_trace)
    np.testing.assert_array_equal(per_trace["orderAlongRope"], scene.order_along_rope)
    # truth.usd sublayers markers.usd, so the raw capture composes under it
    assert truth_stage.GetPrimAtPath(MARKERS_PATH).IsValid()

    curves, normals = read_rope_curves(out / CURVES_FILE)
    np.testing.assert_allclose(curves, scene.curves, **FLOAT32)
    assert normals is None
    assert str(scene.frames.n_points) in stdout


def test_synth_ribbon_writes_normals(tmp_path, run_cli):
    out = tmp_path / "ribbon"
    code, _, stderr = run_cli("synth", "ribbon", "--seed", 1, "--duration", 2.0, "--no-artifacts", "-o", out)
    assert code == 0, stderr
    scene = make_scene("ribbon", seed=1, duration=2.0, artifacts=ArtifactParams.none())
    curves, normals = read_rope_curves(out / CURVES_FILE)
    np.testing.assert_allclose(curves, scene.curves, **FLOAT32)
    np.testing.assert_allclose(normals, scene.normals, atol=1e-6)
    markers = read_markers(open_stage(out / MARKERS_FILE), MARKERS_PATH)
    assert np.all(markers.counts == scene.n_markers)  # no artifacts: every marker in every frame, nothing else
    assert _errors(out / CURVES_FILE) == []


def test_synth_list_names_the_rope_scenes(run_cli):
    code, stdout, _ = run_cli("synth", "--list")
    assert code == 0
    listed = {line.split()[0] for line in stdout.splitlines() if line.strip()}
    assert {"dangling-ropes", "dropping-rope", "jump-rope", "ribbon"} <= listed


@pytest.mark.parametrize("args, word", [
    (["no-such-scene"], "unknown scene"),
    (["ribbon", "--duration", "1.0"], "duration"),
    (["ribbon", "--duration", "-3"], "duration"),
    (["ribbon", "--gap-rate", "-1"], "gap_rate"),
    (["ribbon", "--split-separation", "0.005", "0.001"], "split_separation"),
    (["ribbon", "--no-artifacts", "--ghost-rate", "2"], "--no-artifacts"),
    (["ribbon", "--scene-param", "n_markers"], "NAME=VALUE"),
    (["ribbon", "--scene-param", "n_markers=0"], "n_markers"),
    (["ribbon", "--scene-param", "wings=2"], "wings"),
    (["ribbon", "--seed", "-2"], "seed"),
    (["ribbon", "--no-such-flag"], "unrecognized"),
    ([], "scene"),
])
def test_bad_input_exits_2_with_one_line_and_no_output(tmp_path, run_cli, args, word):
    out = tmp_path / "out"
    code, _, stderr = run_cli("synth", *args, "-o", out)
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and "Traceback" not in stderr
    assert not out.exists()


def test_output_must_be_a_folder_with_an_existing_parent(tmp_path, run_cli):
    code, _, stderr = run_cli("synth", "ribbon", "-o", tmp_path / "missing" / "out")
    assert code == 2 and "does not exist" in stderr
    assert not (tmp_path / "missing").exists()
    a_file = tmp_path / "file.usd"
    a_file.write_text("#usda 1.0\n")
    code, _, stderr = run_cli("synth", "ribbon", "-o", a_file)
    assert code == 2 and "not a folder" in stderr
    code, _, stderr = run_cli("synth", "ribbon")
    assert code == 2 and "-o DIR" in stderr


def test_params_file_sets_the_artifacts_and_flags_win(tmp_path, run_cli):
    params = tmp_path / "clean.toml"
    params.write_text("[artifacts]\ngap_rate = 0.0\nghost_rate = 0.0\nsplit_rate = 0.0\n"
                      "empty_frame_rate = 0.0\njitter_std = 0.01\n")
    out = tmp_path / "clean"
    code, _, stderr = run_cli("synth", "ribbon", "--duration", 1.8, "--params", params,
                              "--jitter-std", 0.0, "-o", out)
    assert code == 0, stderr
    scene = make_scene("ribbon", seed=0, duration=1.8, artifacts=ArtifactParams.none())
    markers = read_markers(open_stage(out / MARKERS_FILE), MARKERS_PATH)
    assert np.all(markers.counts == scene.n_markers)
    # no jitter (the flag overrode the file): each frame's points are the true positions, shuffled
    first = np.sort(markers.frame(scene.stationary_frames + 20), axis=0)
    np.testing.assert_allclose(first, np.sort(scene.truth.positions[scene.stationary_frames + 20], axis=0), **FLOAT32)


def test_write_scene_is_all_or_nothing(tmp_path):
    import dataclasses

    from nrusd.errors import LayerContentError
    from nrusd.usd import LayerProvenance
    from nrusd.usd.truth import write_scene

    scene = make_scene("ribbon", seed=0, duration=1.7, artifacts=ArtifactParams.none())
    broken = dataclasses.replace(scene, curves=np.full_like(scene.curves, np.nan))  # the third layer must fail
    with pytest.raises(LayerContentError, match="NaN"):
        write_scene(broken, tmp_path, LayerProvenance(tool="test"))
    assert list(tmp_path.iterdir()) == []
    written = write_scene(scene, tmp_path, LayerProvenance(tool="test"))
    assert [path.name for path in written] == [MARKERS_FILE, TRUTH_FILE, CURVES_FILE]


def test_synth_of_a_scene_with_an_actor_prints_the_rope_region_to_select(tmp_path, run_cli):
    code, stdout, stderr = run_cli("synth", "jump-rope", "--seed", 1, "--duration", 2.0, "-o", tmp_path / "jump")
    assert code == 0, stderr
    line = next(line for line in stdout.splitlines() if "--rope-region" in line)
    assert "32 of the markers are not on a rope" in line
    region = np.array([float(v) for v in line.split("--rope-region")[1].split()])
    truth = read_traces(open_stage(tmp_path / "jump" / TRUTH_FILE), TRACES_PATH)
    rope_of = read_per_trace(open_stage(tmp_path / "jump" / TRUTH_FILE), TRACES_PATH)["rope"]
    inside = np.all((truth.positions[0] >= region[:3]) & (truth.positions[0] <= region[3:]), axis=1)
    np.testing.assert_array_equal(inside, rope_of >= 0)  # the rope's markers at rest, and no actor marker
    code, stdout, _ = run_cli("synth", "dangling-ropes", "--seed", 1, "--duration", 2.0, "-o", tmp_path / "dangling")
    assert code == 0 and "--rope-region" not in stdout  # ropes alone: nothing to select
