"""``nrusd rope``: the whole chain from a markers layer to repaired traces, unused points and rope curves."""
from __future__ import annotations

import json

import numpy as np
from pxr import Usd, UsdGeom, Vt

from nrusd.capture.model import Provenance, UnlabeledFrames
from nrusd.usd import TRACES_PATH, UNUSED_PATH, LayerProvenance, check_file, open_stage, read_markers, read_per_trace, read_traces, write_markers_layer
from nrusd.usd.rope import ROPES_PATH, read_rope_curves
from nrusd.eval.track_scenes import swinging_ropes
from test_track import measured_count


def test_rope_writes_traces_unused_and_curves_that_pass_check(tmp_path, run_cli):
    frames, truth, ropes = swinging_ropes(30, 4.0, gap_rate=0.3, ghost_rate=10.0, jitter=0.0005)
    source = tmp_path / "markers.usdc"
    write_markers_layer(source, frames, LayerProvenance(tool="test"))
    out = tmp_path / "rope.usdc"
    code, stdout, stderr = run_cli("rope", source, "-o", out, "-q", "--max-rounds", "2", "--swap-alpha", "0.1",
                                   "--gap-small-gap", "4", "--rope-width", "0.02")
    assert code == 0, stderr
    assert [p for p in check_file(out) if p.severity == "error"] == []
    for rope in range(len(ropes)):
        assert f"rope {rope} (4 markers) converged" in stderr
    stage = open_stage(out)
    traces = read_traces(stage, TRACES_PATH)
    unused = read_markers(stage, UNUSED_PATH)
    assert traces.present.all() and measured_count(traces) + unused.n_points == frames.n_points
    points, counts = read_rope_curves(stage, ROPES_PATH)
    assert counts.tolist() == [4, 4, 4] and points.shape == (frames.n_frames, 12, 3)
    # curve vertices are the repaired rope markers, rope after rope from the anchor
    per_trace = read_per_trace(stage, TRACES_PATH)
    rope_of, order = per_trace["rope"], per_trace["orderAlongRope"]
    columns = np.lexsort((order, rope_of))
    np.testing.assert_allclose(points, traces.positions[:, columns], atol=1e-5)
    # every rope converged, and the rest lengths the chain worked with are stored (0 at the ropes' ends):
    # the rig's 0.15 m spacing, raised to the chords in motion
    assert (per_trace["ropeConverged"][rope_of >= 0] == 1).all()
    rest = per_trace["restLengthToNext"][columns].reshape(len(ropes), 4)
    assert (rest[:, -1] == 0).all() and np.all((rest[:, :-1] >= 0.15 - 1e-3) & (rest[:, :-1] < 0.15 * 1.05))
    widths = np.asarray(UsdGeom.BasisCurves(stage.GetPrimAtPath(ROPES_PATH)).GetWidthsAttr().Get(0))
    np.testing.assert_allclose(widths, 0.02)  # --rope-width, on every vertex
    assert widths.shape == (12,)
    recorded = stage.GetRootLayer().customLayerData["nrusd"]["parameters"]
    assert recorded["rope"]["max_rounds"] == 2 and json.loads(recorded["rope"]["swaps"])["alpha"] == 0.1
    assert json.loads(recorded["rope"]["gaps"])["small_gap"] == 4
    convergence = json.loads(recorded["convergence"])
    assert convergence["converged"] == [True, True, True]


def test_rope_with_actor_and_user_ropes(tmp_path, run_cli):
    frames, truth, ropes = swinging_ropes(31, 4.0, gap_rate=0.2, n_actor=6)
    source = tmp_path / "markers.usdc"
    write_markers_layer(source, frames, LayerProvenance(tool="test"))
    rest = truth.positions[0, :12]
    region = [*(rest.min(0) - 0.05), *(rest.max(0) + 0.05)]
    out = tmp_path / "rope.usda"
    code, _, stderr = run_cli("rope", source, "-o", out, "-q", "--rope-region", *region)
    assert code == 0, stderr
    assert [p for p in check_file(out) if p.severity == "error"] == []
    stage = open_stage(out)
    actor = read_traces(stage, "/Capture/Actor")
    assert actor.n_markers == 6 and not (read_traces(stage, TRACES_PATH).provenance == Provenance.TEMPORARY).any()
    # ropes from a file: the ids of a plain track run
    tracked = tmp_path / "tracked.usda"
    assert run_cli("track", source, "-o", tracked, "-q")[0] == 0
    ids = read_traces(open_stage(tracked), TRACES_PATH).ids
    ropes_file = tmp_path / "ropes.json"
    ropes_file.write_text(json.dumps({"ropes": [ids[:12].tolist()]}))
    mine = tmp_path / "mine.usda"
    code, _, stderr = run_cli("rope", source, "-o", mine, "-q", "--ropes", ropes_file)
    assert code == 0, stderr
    assert read_rope_curves(open_stage(mine), ROPES_PATH)[1].tolist() == [12]


def test_rope_bad_inputs_give_one_line_and_no_output(tmp_path, run_cli):
    frames, _, _ = swinging_ropes(32, 2.5)
    source = tmp_path / "markers.usdc"
    write_markers_layer(source, frames, LayerProvenance(tool="test"))
    out = tmp_path / "rope.usda"
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{not json")
    no_ropes = tmp_path / "none.json"
    no_ropes.write_text('{"ropes": []}')
    cases = [
        ((tmp_path / "nope.usda",), "no such file"),
        ((source, "--max-rounds", "0"), "max_rounds"),
        ((source, "--swap-method", "magic"), "swap_method"),
        ((source, "--swap-alpha", "-1"), "alpha"),
        ((source, "--ropes", bad_json), "JSON"),
        ((source, "--ropes", no_ropes), "ropes"),
        ((source, "--ropes", tmp_path / "absent.json"), "not found"),
        ((source, "--rope-width", "0"), "rope-width"),
        ((source, "--rope-ids", "1", "--ropes", no_ropes), "ropes"),
    ]
    def spoil_a_point(stage):
        points = UsdGeom.Points(stage.GetPrimAtPath("/Capture/Markers")).GetPointsAttr()
        values = np.array(points.Get(120.0))
        values[0, 1] = np.inf
        points.Set(Vt.Vec3fArray.FromNumpy(values), 120.0)

    # a layer in other units or axes than nrusd's (metres, Y up) is refused, not misread
    for name, edit, message in (("cm", lambda stage: UsdGeom.SetStageMetersPerUnit(stage, 0.01), "metersPerUnit 0.01"),
                                ("zup", lambda stage: UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z), "upAxis Z"),
                                ("inf", spoil_a_point, "NaN or inf, the first at time code 120")):
        path = tmp_path / f"{name}.usda"
        write_markers_layer(path, frames, LayerProvenance(tool="test"))
        stage = Usd.Stage.Open(str(path))
        edit(stage)
        stage.Save()
        cases.append(((path,), message))
    in_mm = tmp_path / "mm.usda"  # millimetres that say they are metres
    write_markers_layer(in_mm, UnlabeledFrames(frames.positions * 1000, frames.frame_offsets, frames.meta),
                        LayerProvenance(tool="test"))
    cases.append(((in_mm,), "wrong units?"))
    for args, message in cases:
        code, _, err = run_cli("rope", *args, "-o", out, "-q")
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and message in lines[0], (args, err)
        assert not out.exists()


def test_track_then_repair_is_the_rope_chain(tmp_path, run_cli):
    from nrusd.capture.rigs import make_scene

    # 'nrusd track' keeps the rest lengths and the disputed locations the chain holds back, so running
    # the stages one by one gives what 'nrusd rope' gives
    frames = make_scene("dangling-ropes", seed=1, duration=3.0).frames
    source = tmp_path / "markers.usdc"
    write_markers_layer(source, frames, LayerProvenance(tool="test"))
    outputs = {name: tmp_path / f"{name}.usdc" for name in ("traces", "repaired", "rope")}
    for args in (("track", source, "-o", outputs["traces"]), ("repair", outputs["traces"], "-o", outputs["repaired"]),
                 ("rope", source, "-o", outputs["rope"])):
        code, _, stderr = run_cli(*args, "-q") if args[0] != "repair" else run_cli(*args)
        assert code == 0, stderr
    staged, chained = (read_traces(open_stage(outputs[name]), TRACES_PATH) for name in ("repaired", "rope"))
    assert read_markers(open_stage(outputs["traces"]), "/Capture/Disputed").n_points > 0
    np.testing.assert_array_equal(staged.provenance, chained.provenance)
    np.testing.assert_allclose(staged.positions, chained.positions, atol=1e-5)
    assert (read_markers(open_stage(outputs["repaired"]), UNUSED_PATH).n_points
            == read_markers(open_stage(outputs["rope"]), UNUSED_PATH).n_points)
