"""The USD adapter: layer metadata, provenance, atomic saves, bulk Points round trips, nrusd check."""
import json

import numpy as np
import pytest

from nrusd.capture import CaptureMeta, LabeledTraces, Provenance, frames_from_traces
from nrusd.errors import LayerContentError, ParameterError
from nrusd.usd import (
    LayerProvenance,
    check_file,
    create_stage,
    define_curves,
    define_markers,
    define_traces,
    open_stage,
    read_capture_meta,
    read_curves,
    read_markers,
    read_per_trace,
    read_traces,
    save_stage,
    write_markers_layer,
    write_traces_layer,
)

META = CaptureMeta(rate=120.0, source_format="synthetic", marker_names=("a", "b", "c", "d"),
                   original_units="mm", original_up_axis="Z", conversions=("converted mm to m",))


def traces_with_gaps(n_frames=30, seed=1):
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-2, 2, size=(n_frames, 4, 3))
    positions[rng.random((n_frames, 4)) < 0.3] = np.nan
    positions[5] = np.nan  # an empty frame
    traces = LabeledTraces.from_positions(positions, META, names=META.marker_names, ids=np.array([7, 3, 11, 2]))
    provenance = traces.provenance.copy()
    provenance[(provenance == Provenance.MEASURED) & (rng.random(provenance.shape) < 0.2)] = Provenance.LINEAR
    return traces.replace(provenance=provenance)


@pytest.mark.parametrize("suffix", [".usda", ".usdc", ".usd"])
def test_markers_and_traces_round_trip(tmp_path, suffix):
    traces = traces_with_gaps()
    frames = frames_from_traces(traces, measured_only=False)
    provenance = LayerProvenance("test", parameters={"meta": META, "alpha": 0.12}, inputs=())
    markers_path = write_markers_layer(tmp_path / f"markers{suffix}", frames, provenance)
    traces_path = write_traces_layer(tmp_path / f"traces{suffix}", traces, provenance, sublayers=(str(markers_path),),
                                     per_trace={"ropeIndex": np.array([0, 0, 1, 1])})
    stage = open_stage(traces_path)
    back_frames = read_markers(stage, "/Capture/Markers")  # composed from the sublayer
    np.testing.assert_array_equal(back_frames.frame_offsets, frames.frame_offsets)
    np.testing.assert_allclose(back_frames.positions, frames.positions, atol=1e-6)
    back = read_traces(stage, "/Capture/Traces")
    np.testing.assert_array_equal(back.provenance, traces.provenance)
    np.testing.assert_array_equal(back.ids, traces.ids)
    assert back.names == traces.names
    np.testing.assert_allclose(back.positions, traces.positions, atol=1e-6)
    np.testing.assert_array_equal(read_per_trace(stage, "/Capture/Traces")["ropeIndex"], [0, 0, 1, 1])
    assert back.meta == META
    for path in (markers_path, traces_path):
        assert [str(p) for p in check_file(path) if p.severity == "error"] == []


def test_layer_metadata_and_provenance(tmp_path):
    source = tmp_path / "input.bin"
    source.write_bytes(b"capture")
    stage = create_stage(tmp_path / "out.usda", rate=100.0, start=0, end=9,
                         provenance=LayerProvenance("ingest", {"gamma": (0.01, 0.02, 0.01)}, inputs=(str(source),),
                                                    command_line=("nrusd", "ingest", "input.bin")))
    save_stage(stage, tmp_path / "out.usda")
    stage = open_stage(tmp_path / "out.usda")
    layer = stage.GetRootLayer()
    assert stage.GetTimeCodesPerSecond() == 100.0 and stage.GetEndTimeCode() == 9
    assert stage.GetDefaultPrim().GetName() == "Capture"
    from nrusd.usd.layer import file_sha256
    record = layer.customLayerData["nrusd"]
    assert record["tool"] == "ingest" and record["commandLine"] == "nrusd ingest input.bin"
    assert json.loads(record["parameters"]["gamma"]) == [0.01, 0.02, 0.01]
    assert record["inputs"]["input0"]["sha256"] == file_sha256(source)


def test_failed_save_leaves_nothing_and_keeps_existing_file(tmp_path, monkeypatch):
    target = tmp_path / "out.usda"
    target.write_text("previous content")
    stage = create_stage(target, rate=100.0, start=0, end=0, provenance=LayerProvenance("test"))
    from pxr import Sdf

    monkeypatch.setattr(Sdf.Layer, "Export", lambda self, path, *a, **k: False)
    with pytest.raises(LayerContentError, match="could not write"):
        save_stage(stage, target)
    assert target.read_text() == "previous content"
    assert [p.name for p in tmp_path.iterdir()] == ["out.usda"]


def test_bad_output_paths_are_rejected(tmp_path):
    with pytest.raises(ParameterError, match="must end in"):
        create_stage(tmp_path / "out.txt", rate=1, start=0, end=0, provenance=LayerProvenance("t"))
    with pytest.raises(ParameterError, match="does not exist"):
        create_stage(tmp_path / "missing" / "out.usd", rate=1, start=0, end=0, provenance=LayerProvenance("t"))


def test_missing_prim_and_unreadable_files(tmp_path):
    stage = create_stage(tmp_path / "empty.usda", rate=100.0, start=0, end=0, provenance=LayerProvenance("t"))
    save_stage(stage, tmp_path / "empty.usda")
    with pytest.raises(LayerContentError, match="no prim at /Capture/Markers"):
        read_markers(open_stage(tmp_path / "empty.usda"), "/Capture/Markers")
    (tmp_path / "junk.usda").write_text("this is not usd")
    with pytest.raises(LayerContentError, match="not a readable USD layer"):
        open_stage(tmp_path / "junk.usda")
    (tmp_path / "zero.usd").write_bytes(b"")
    with pytest.raises(LayerContentError, match="empty"):
        open_stage(tmp_path / "zero.usd")


def test_check_reports_inconsistent_sample_counts(tmp_path):
    traces = traces_with_gaps()
    stage = create_stage(tmp_path / "bad.usda", rate=100.0, start=0, end=traces.n_frames - 1,
                         provenance=LayerProvenance("test"))
    points = define_traces(stage, "/Capture/Traces", traces)
    points.GetIdsAttr().Set([1, 2, 3, 4, 5, 6, 7, 8, 9], 3.0)  # wrong count at one time code
    save_stage(stage, tmp_path / "bad.usda")
    problems = [p for p in check_file(tmp_path / "bad.usda") if p.severity == "error"]
    assert any(p.rule == "nrusd:sampleCounts" and "ids has 9 values" in p.message and "time 3" in p.message
               for p in problems)
    assert str(problems[0]).startswith(f"{tmp_path / 'bad.usda'}: /Capture/Traces: ")


def test_check_reports_missing_metadata_and_unknown_types(tmp_path):
    path = tmp_path / "foreign.usda"
    path.write_text('#usda 1.0\n\ndef NoSuchType "Thing"\n{\n}\n')
    rules = {p.rule for p in check_file(path) if p.severity == "error"}
    assert "nrusd:schemaTypes" in rules
    assert any("StageMetadataChecker" in rule for rule in rules)


def test_capture_meta_on_prim_round_trips(tmp_path):
    frames = frames_from_traces(traces_with_gaps())
    path = write_markers_layer(tmp_path / "m.usda", frames, LayerProvenance("t"))
    stage = open_stage(path)
    assert read_capture_meta(stage.GetPrimAtPath("/Capture/Markers")) == META


def test_curves_static_and_time_sampled(tmp_path):
    rng = np.random.default_rng(2)
    stage = create_stage(tmp_path / "c.usda", rate=100.0, start=0, end=4, provenance=LayerProvenance("t"))
    moving = rng.normal(size=(5, 8, 3))
    define_curves(stage, "/Capture/Rope", moving, [4, 4], widths=np.full((5, 8), 0.01), time_sampled=True)
    define_curves(stage, "/Capture/Branch", moving[0], [3, 5], curve_type="linear")
    with pytest.raises(LayerContentError, match="sum to 8"):
        define_curves(stage, "/Capture/Bad", moving[0], [3, 3])
    assert not stage.GetPrimAtPath("/Capture/Bad")  # validated before authoring
    save_stage(stage, tmp_path / "c.usda")
    back, counts = read_curves(open_stage(tmp_path / "c.usda"), "/Capture/Rope")
    np.testing.assert_allclose(back, moving, atol=1e-6)
    np.testing.assert_array_equal(counts, [4, 4])
    assert [p for p in check_file(tmp_path / "c.usda") if p.severity == "error"] == []


def test_markers_need_matching_frame_span(tmp_path):
    frames = frames_from_traces(traces_with_gaps())
    stage = create_stage(tmp_path / "m.usda", rate=100.0, start=0, end=3, provenance=LayerProvenance("t"))
    with pytest.raises(LayerContentError, match="spans 4 time codes"):
        define_markers(stage, "/Capture/Markers", frames)
