"""``nrusd wind`` and ``nrusd animate``: round trip through USD, check_file, exit codes and bad input."""
from __future__ import annotations

import numpy as np
import pytest

from nrusd.capture import CaptureMeta, LabeledTraces
from nrusd.capture.rigs import ArtifactParams, make_scene
from nrusd.usd import (
    LayerProvenance,
    check_file,
    open_stage,
    read_tree_structure,
    read_wind_layer,
    write_traces_layer,
)
from nrusd.usd.tree import TreeGeometry, write_tree_layer
from nrusd.usd.tree_truth import write_tree_truth_layer


def _errors(path):
    return [p for p in check_file(path) if p.severity == "error"]


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """A short tree-tips capture: truth traces, the rig's tree.usd and the same tree as a grow layer."""
    scene = make_scene("tree-tips", seed=2, duration=5.0, artifacts=ArtifactParams.none())
    folder = tmp_path_factory.mktemp("wind_rig")
    traces = write_traces_layer(folder / "truth.usda", scene.truth, LayerProvenance("test"))
    rig_tree = write_tree_truth_layer(folder / "tree.usda", scene, LayerProvenance("test"))
    grown = write_tree_layer(folder / "grown.usda", {"reconstruction": TreeGeometry(scene.tree)}, LayerProvenance("test"))
    return scene, folder, traces, rig_tree, grown


@pytest.fixture(scope="module")
def wind_layer(rig):
    from nrusd.cli.main import main

    _, folder, traces, rig_tree, _ = rig
    output = folder / "wind.usda"
    assert main(["wind", str(traces), "--tree", str(rig_tree), "-o", str(output), "-q"]) == 0
    return output


def test_wind_layer_passes_check_and_holds_the_fan_wind(rig, wind_layer):
    scene = rig[0]
    assert _errors(wind_layer) == []
    stage = open_stage(wind_layer)
    assert stage.GetDefaultPrim().GetPath() == "/Wind" and stage.GetTimeCodesPerSecond() == scene.rate
    field = read_wind_layer(stage)
    assert field.dimensions == (10, 10, 10) and field.n_frames == scene.n_frames
    assert (field.tke >= 0).all()
    # the field's mean over the high-wind phase points where the fan blows, at about its speed
    high = np.flatnonzero(scene.phase == 2)[100:]
    mean = field.velocity[high].mean(axis=(0, 1, 2, 3))
    true_mean = scene.wind_velocity[high].mean(axis=0)
    angle = np.degrees(np.arccos(mean @ true_mean / np.linalg.norm(mean) / np.linalg.norm(true_mean)))
    assert angle < 15 and 0.7 < np.linalg.norm(mean) / np.linalg.norm(true_mean) < 1.3


@pytest.mark.parametrize("tree_layer", ["rig", "grown"])
def test_animate_round_trip(run_cli, rig, wind_layer, tree_layer, tmp_path):
    scene, _, _, rig_tree, grown = rig
    source = rig_tree if tree_layer == "rig" else grown
    output = tmp_path / "anim.usda"
    code, out, err = run_cli("animate", source, "--wind", wind_layer, "-o", output, "--frames", "120", "-q")
    assert code == 0, err
    assert "120 frames" in out and output.name in out
    assert _errors(output) == []
    stage = open_stage(output)
    points = stage.GetPrimAtPath("/Tree/Branches").GetAttribute("points")
    assert len(points.GetTimeSamples()) == 120 and stage.GetEndTimeCode() == 119
    animated = read_tree_structure(stage)
    assert animated.n_nodes == scene.tree.n_nodes


def test_wind_without_tree_and_same_seed_same_animation(run_cli, rig, wind_layer, tmp_path):
    _, _, traces, rig_tree, _ = rig
    plain = tmp_path / "wind_plain.usdc"
    code, out, err = run_cli("wind", traces, "-o", plain, "-q", "--resolution", "6")
    assert code == 0, err and "6x6x6 cells" in out
    assert _errors(plain) == [] and read_wind_layer(open_stage(plain)).dimensions == (6, 6, 6)
    runs = []
    for name in ("a.usdc", "b.usdc"):
        code, _, err = run_cli("animate", rig_tree, "--wind", wind_layer, "-o", tmp_path / name, "--frames", "60",
                               "--seed", "3", "-q")
        assert code == 0, err
        stage = open_stage(tmp_path / name)
        runs.append(np.asarray(stage.GetPrimAtPath("/Tree/Branches").GetAttribute("points").Get(59)))
    assert np.array_equal(runs[0], runs[1])


def _other_tree(path):
    from nrusd.tree.model import TreeStructure
    from nrusd.tree.procedural import grow_procedural_tree

    tree = grow_procedural_tree(None, seed=99)
    moved = TreeStructure(tree.nodes + [2.0, 0.0, 0.0], tree.parent, tree.radius)  # a tree two metres away
    return write_tree_layer(path, {"reconstruction": TreeGeometry(moved)}, LayerProvenance("test"))


def _nan_traces(path, n_markers=3):
    traces = LabeledTraces.from_positions(np.full((300, n_markers, 3), np.nan), CaptureMeta(rate=100.0))
    return write_traces_layer(path, traces, LayerProvenance("test"))


@pytest.mark.parametrize("case", ["missing", "no_traces_prim", "nan_only", "short", "bad_parameter", "wrong_tree",
                                  "bad_suffix"])
def test_wind_bad_input_is_one_line_exit_2_and_no_output(run_cli, rig, tmp_path, case):
    scene, _, traces, _, grown = rig
    output = tmp_path / "wind.usda"
    args = {
        "missing": [tmp_path / "none.usda", "-o", output],
        "no_traces_prim": [grown, "-o", output],
        "nan_only": [_nan_traces(tmp_path / "nan.usda"), "-o", output],
        "short": [traces, "-o", output, "--rest-frames", str(scene.n_frames)],
        "bad_parameter": [traces, "-o", output, "--resolution", "1"],
        "wrong_tree": [traces, "--tree", _other_tree(tmp_path / "other.usda"), "-o", output],
        "bad_suffix": [traces, "-o", tmp_path / "wind.txt"],
    }[case]
    code, _, err = run_cli("wind", *args, "-q")
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not output.exists() and not (tmp_path / "wind.txt").exists()


@pytest.mark.parametrize("case", ["no_wind_prim", "no_tree", "missing_wind", "bad_frames", "bad_seed"])
def test_animate_bad_input_is_one_line_exit_2_and_no_output(run_cli, rig, wind_layer, tmp_path, case):
    _, _, traces, rig_tree, _ = rig
    output = tmp_path / "anim.usda"
    args = {
        "no_wind_prim": [rig_tree, "--wind", traces],
        "no_tree": [traces, "--wind", wind_layer],
        "missing_wind": [rig_tree, "--wind", tmp_path / "none.usda"],
        "bad_frames": [rig_tree, "--wind", wind_layer, "--frames", "0"],
        "bad_seed": [rig_tree, "--wind", wind_layer, "--seed", "-1"],
    }[case]
    code, _, err = run_cli("animate", *args, "-o", output, "-q")
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not output.exists()
