"""``nrusd grow``: particle flow from a raw tip capture, L-system growth, exit codes and bad input."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from nrusd.capture.model import UnlabeledFrames
from nrusd.usd import LayerProvenance, check_file, check_stage, open_stage, write_markers_layer
from nrusd.usd.tree import TREE_PATH, read_tree, select_shape, shape_variants

from test_crown import WIND, make_tip_capture


def _errors(problems):
    return [p for p in problems if p.severity == "error"]


@pytest.fixture(scope="module")
def markers(tmp_path_factory):
    frames, tips, _ = make_tip_capture()
    path = tmp_path_factory.mktemp("grow") / "tips_markers.usda"
    write_markers_layer(path, frames, LayerProvenance(tool="test"))
    return path, tips


@pytest.fixture(scope="module")
def grown(markers, tmp_path_factory):
    """One particle-flow run shared by the read-only checks."""
    from nrusd.cli.main import main

    path, _ = markers
    output = tmp_path_factory.mktemp("grown") / "tree.usda"
    assert main(["grow", str(path), "-o", str(output), "--n-tips", "120", "--shape", "willow", "-q"]) == 0
    return output


def test_particle_flow_writes_every_preset(grown, markers):
    _, tips = markers
    stage = open_stage(grown)
    names, selection = shape_variants(stage)
    assert sorted(names) == sorted(["reconstruction", "excurrent", "decurrent", "willow", "wind-bent"])
    assert selection == "willow"
    for name in names:
        select_shape(stage, name)
        assert _errors(check_stage(stage)) == []
        read = read_tree(stage)
        # every recorded tip is the end of a branch curve
        ends = read.points[np.cumsum(read.curve_vertex_counts) - 1]
        assert cKDTree(ends).query(tips)[0].max() < 0.001
        assert set(read.prim_types) == {"Branches", "BranchMesh", "Leaves", "CapturedTips"}
    assert _errors(check_file(grown)) == []


def test_provenance_records_parameters_and_wind(grown, markers):
    stage = open_stage(grown)  # keep the stage alive while its layer is read
    data = stage.GetRootLayer().customLayerData["nrusd"]
    assert data["tool"] == "grow"
    parameters = data["parameters"]
    assert parameters["flow"]["n_tips"] == 120 and parameters["seed"] == 0
    assert parameters["n_recorded_tips"] == len(markers[1])
    wind = np.array(json.loads(parameters["wind"]))
    assert np.degrees(np.arccos(np.clip(wind @ WIND, -1, 1))) < 5
    assert data["inputs"]["input0"]["sha256"]


def test_same_seed_same_tree(run_cli, markers, tmp_path):
    path, _ = markers
    outputs = []
    for name, seed in (("a", 4), ("b", 4), ("c", 5)):
        output = tmp_path / f"{name}.usdc"
        code, out, err = run_cli("grow", path, "-o", output, "--seed", seed, "--n-tips", 60, "--no-leaves", "--no-tubes", "-q")
        assert code == 0, err
        assert "recorded tips" in out
        outputs.append(read_tree(open_stage(output)).points)
    assert np.array_equal(outputs[0], outputs[1])
    assert outputs[0].shape != outputs[2].shape or not np.array_equal(outputs[0], outputs[2])


def test_fan_direction_and_mesh_leaves(run_cli, markers, tmp_path):
    path, _ = markers
    output = tmp_path / "fan.usda"
    code, _, err = run_cli("grow", path, "-o", output, "--wind", 0, 0, 1, "--mesh-leaves", "--bounding", "boxes",
                           "--leaf-pattern", "opposite", "--n-tips", 60, "-q")
    assert code == 0, err
    stage = open_stage(output)
    assert json.loads(stage.GetRootLayer().customLayerData["nrusd"]["parameters"]["wind"]) == [0.0, 0.0, 1.0]
    assert stage.GetPrimAtPath(f"{TREE_PATH}/Leaves").GetTypeName() == "Xform"
    assert _errors(check_file(output)) == []


def test_lsystem_method(run_cli, tmp_path):
    output = tmp_path / "lsystem.usda"
    code, out, err = run_cli("grow", "-o", output, "--method", "lsystem", "--branch-particles", 10, "--sun-track",
                             "--obstacle", 0.3, 0, -2, 2, 3, 2, "-q")
    assert code == 0, err
    stage = open_stage(output)
    names, selection = shape_variants(stage)
    assert sorted(names) == ["combined", "dla", "lsystem"] and selection == "combined"
    for name in names:
        select_shape(stage, name)
        assert _errors(check_stage(stage)) == []
        if name != "lsystem":  # the pure L-system ignores obstacles, as in the comparison of Fig. 5.11
            assert read_tree(stage).points[:, 0].max() < 0.3
    assert "rejected by obstacles" in out


def test_lsystem_fitted_to_markers(run_cli, markers, tmp_path):
    path, tips = markers
    output = tmp_path / "fitted.usda"
    code, _, err = run_cli("grow", path, "-o", output, "--method", "lsystem", "--branch-particles", 10, "--no-leaves", "-q")
    assert code == 0, err
    read = read_tree(open_stage(output))
    # the grown crown spans the recorded one's height range
    assert read.points[:, 1].max() > tips[:, 1].min()


def _nan_markers(path):
    path.write_text("""#usda 1.0
(
    defaultPrim = "Capture"
    endTimeCode = 1
    startTimeCode = 0
    timeCodesPerSecond = 100
    upAxis = "Y"
)
def Xform "Capture"
{
    def Points "Markers"
    {
        point3f[] points.timeSamples = {
            0: [(0, 1, 0), (nan, 1, 0)],
            1: [(0, 1, 0), (1, 1, 0)],
        }
    }
}
""")
    return path


def _millimetre_markers(path):
    frames, _, _ = make_tip_capture(n_frames=100)
    write_markers_layer(path, UnlabeledFrames(frames.positions * 1000, frames.frame_offsets, frames.meta),
                        LayerProvenance(tool="test"))
    return path


@pytest.mark.parametrize("case, message", [
    ("missing", "no such file"),
    ("empty", "empty"),
    ("no_markers_prim", "no prim at /Capture/Markers"),
    ("nan", "NaN"),
    ("millimetres", "millimetres"),
    ("bad_beta", "beta"),
    ("bad_shape", "--shape"),
    ("no_markers_arg", "needs the MARKERS"),
    ("bad_rules", "SYMBOL=REPLACEMENT"),
])
def test_bad_input_is_one_line_and_exit_2(run_cli, markers, grown, tmp_path, case, message):
    path, _ = markers
    output = tmp_path / "out.usda"
    arguments = {
        "missing": [tmp_path / "absent.usda", "-o", output],
        "empty": [tmp_path / "empty.usda", "-o", output],
        "no_markers_prim": [grown, "-o", output],
        "nan": [_nan_markers(tmp_path / "nan.usda"), "-o", output],
        "millimetres": [_millimetre_markers(tmp_path / "mm.usda"), "-o", output],
        "bad_beta": [path, "-o", output, "--beta", 2.0],
        "bad_shape": [path, "-o", output, "--shape", "oak"],
        "no_markers_arg": ["-o", output],
        "bad_rules": ["-o", output, "--method", "lsystem", "--rules", "F F"],
    }[case]
    (tmp_path / "empty.usda").write_text("")
    code, out, err = run_cli("grow", *arguments)
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not output.exists()


def test_help_lists_examples(run_cli):
    code, out, _ = run_cli("grow", "--help")
    assert code == 0 and "examples:" in out and "--method" in out and "--leaf-start" in out
