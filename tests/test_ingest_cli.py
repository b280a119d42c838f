"""``nrusd ingest``: layers written, checked and read back; value clips for long sessions; real files conserved."""
from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

from nrusd.capture.c3d import write_c3d
from nrusd.capture.model import CaptureMeta, LabeledTraces, Provenance, traces_from_labeled_frames
from nrusd.capture.readers import read_capture
from nrusd.capture.trc import write_trc
from nrusd.usd import MARKERS_PATH, TRACES_PATH, check_file, open_stage, read_markers, read_traces
from nrusd.usd.clips import clip_folder, is_clip_stitched

SHARED_DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
# a few real captures of each format, small to large, for the write-and-read-back check
REAL_SAMPLES = [
    "ezc3d-testFiles/Vicon.c3d", "cmu-mocap/01_01.c3d", "c3d-org-samples/sample_01/Eb015si.c3d",
    "c3d-org-samples/sample_03/gait-pig-nz.c3d", "kineticstoolkit/kinematics_basket_sprint.c3d",
    "btkdata/Gait.trc", "opensim-models/subject02_running.trc", "pyomeca-tests/markers.csv",
    "kineticstoolkit/kinematics_tennis_serve.csv", "tensegrity-optitrack/T5_3A_thirdcomp.csv",
]


def errors_of(path) -> list:
    return [problem for problem in check_file(path) if problem.severity == "error"]


def smooth_traces(n_frames=60, n_markers=6, seed=1) -> LabeledTraces:
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)[:, None, None] / 100.0
    positions = rng.uniform(-1, 1, (1, n_markers, 3)) + [0, 1.2, 0] + 0.1 * np.sin(7 * t + rng.uniform(0, 6, (1, n_markers, 3)))
    positions[rng.random((n_frames, n_markers)) < 0.15] = np.nan
    return LabeledTraces.from_positions(positions, CaptureMeta(rate=100.0), names=tuple(f"m{k}" for k in range(n_markers)))


def assert_layer_holds(path: Path, expected) -> None:
    """The written layer passes check and holds exactly the expected frames (float32 precision)."""
    assert errors_of(path) == []
    written = read_markers(open_stage(path), MARKERS_PATH)
    np.testing.assert_array_equal(written.frame_offsets, expected.frame_offsets)
    np.testing.assert_allclose(written.positions, expected.positions, atol=1e-4, rtol=1e-6)
    assert written.rate == expected.rate and written.meta.conversions == expected.meta.conversions


def test_labeled_c3d_gives_markers_and_ground_truth_traces(tmp_path, run_cli):
    truth = smooth_traces()
    source = write_c3d(tmp_path / "take.c3d", truth)
    out = tmp_path / "take.usda"
    code, stdout, stderr = run_cli("ingest", source, "-o", out, "--labeled", "-q")
    assert code == 0, stderr
    assert "mm -> m" in stderr and "rotated to Y up" in stderr  # the conversions are printed
    traces_path = tmp_path / "take_traces.usda"
    assert errors_of(out) == [] and errors_of(traces_path) == []
    traces = read_traces(open_stage(traces_path), TRACES_PATH)
    assert traces.names == truth.names
    np.testing.assert_array_equal(np.isnan(traces.positions), np.isnan(truth.positions))
    np.testing.assert_allclose(traces.positions, truth.positions, atol=2e-6)
    assert set(np.unique(traces.provenance)) <= {Provenance.MISSING, Provenance.MEASURED}
    markers = read_markers(open_stage(out), MARKERS_PATH)
    assert markers.n_points == int((~np.isnan(truth.positions[..., 0])).sum())
    assert f"{truth.n_frames} frames" in stdout


def test_unlabeled_is_the_default_and_writes_no_traces(tmp_path, run_cli):
    source = write_c3d(tmp_path / "take.c3d", smooth_traces())
    code, _, stderr = run_cli("ingest", source, "-o", tmp_path / "take.usdc")
    assert code == 0, stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take.c3d", "take.usdc"]
    assert_layer_holds(tmp_path / "take.usdc", read_capture(source))


def test_single_frame_is_a_valid_capture(tmp_path, run_cli):
    source = write_trc(tmp_path / "one.trc", smooth_traces(n_frames=1))
    code, _, stderr = run_cli("ingest", source, "-o", tmp_path / "one.usd")
    assert code == 0, stderr
    assert read_markers(open_stage(tmp_path / "one.usd"), MARKERS_PATH).n_frames == 1
    assert_layer_holds(tmp_path / "one.usd", read_capture(source))


@pytest.mark.parametrize("suffix", [".usd", ".usda"])
def test_chunked_ingest_writes_stitched_value_clips(tmp_path, run_cli, suffix):
    source = write_trc(tmp_path / "long.trc", smooth_traces(n_frames=95))
    out = tmp_path / f"long{suffix}"
    code, stdout, stderr = run_cli("ingest", source, "-o", out, "--chunk-frames", "20")
    assert code == 0, stderr
    clips = sorted(p.name for p in clip_folder(out).iterdir())
    assert clips == sorted([f"markers.{k:05d}.usdc" for k in range(5)] + ["manifest.usdc", "topology.usdc"])
    stage = open_stage(out)
    assert is_clip_stitched(stage)
    for clip in clip_folder(out).glob("markers.*.usdc"):  # StitchClips needs both on every clip
        clip_stage = open_stage(clip)  # keep the stage alive while its layer is used
        layer = clip_stage.GetRootLayer()
        assert layer.HasStartTimeCode() and layer.HasEndTimeCode()
    assert_layer_holds(out, read_capture(source))
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(clip_folder(out).stat().st_mode) == 0o777 & ~umask  # readable by the pipeline, not 0700
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~umask
    # extent covers the whole session, not just the first clip
    extent = np.asarray(stage.GetPrimAtPath(MARKERS_PATH).GetAttribute("extent").Get())
    positions = read_capture(source).positions
    assert (extent[0] <= positions.min(axis=0)).all() and (extent[1] >= positions.max(axis=0)).all()
    del stage, clip_stage, layer  # let USD drop the layers it holds, so the re-written files are read afresh
    # a second run with fewer chunks replaces the clip folder, leaving no stale clips or temp folders
    code, _, stderr = run_cli("ingest", source, "-o", out, "--chunk-frames", "50")
    assert code == 0, stderr
    assert len(list(clip_folder(out).glob("markers.*.usdc"))) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["long.trc", out.name, clip_folder(out).name])
    assert_layer_holds(out, read_capture(source))


def test_chunked_labeled_ingest_writes_traces_clips_whose_columns_grow(tmp_path, run_cli):
    source = write_trc(tmp_path / "grow.trc", smooth_traces(n_frames=60, n_markers=3))
    lines = source.read_text().splitlines()
    for k in range(6 + 35, len(lines)):  # an unnamed trajectory appears in frame 36 (Cortex appends them)
        lines[k] += f"\t{0.5 + k / 1000:.6f}\t1500.0\t{-k:.1f}"
    source.write_text("\n".join(lines) + "\n")
    out = tmp_path / "grow.usd"
    code, stdout, stderr = run_cli("ingest", source, "-o", out, "--labeled", "--chunk-frames", "20")
    assert code == 0, stderr
    traces_path = tmp_path / "grow_traces.usd"
    assert errors_of(out) == [] and errors_of(traces_path) == []
    assert is_clip_stitched(open_stage(traces_path), TRACES_PATH)
    truth = traces_from_labeled_frames(read_capture(source, keep_labels=True))
    assert truth.names == ("m0", "m1", "m2", "unnamed_4")
    traces = read_traces(open_stage(traces_path), TRACES_PATH)
    assert traces.names == truth.names
    np.testing.assert_array_equal(np.isnan(traces.positions), np.isnan(truth.positions))
    np.testing.assert_allclose(traces.positions, truth.positions, atol=1e-6)
    assert "4 labeled traces" in stdout


def test_truncated_trc_reads_with_a_warning_when_allowed(tmp_path, run_cli):
    source = write_trc(tmp_path / "cut.trc", smooth_traces(n_frames=30), n_frames=50)
    code, _, stderr = run_cli("ingest", source, "-o", tmp_path / "cut.usd", "--allow-truncated")
    assert code == 0, stderr
    assert "WARNING: file is truncated (the header declares 50 frames, the file holds 30)" in stderr
    assert read_markers(open_stage(tmp_path / "cut.usd"), MARKERS_PATH).n_frames == 30
    assert_layer_holds(tmp_path / "cut.usd", read_capture(source, allow_truncated=True))


@pytest.mark.parametrize("name", REAL_SAMPLES)
def test_real_capture_every_sample_is_in_the_written_layer(shared_data, tmp_path, run_cli, name):
    source = shared_data / name
    out = tmp_path / "markers.usdc"
    code, _, stderr = run_cli("ingest", source, "-o", out, "-q")
    assert code == 0, stderr
    assert_layer_holds(out, read_capture(source))


def test_real_capture_chunked_equals_single_layer(shared_data, tmp_path, run_cli):
    source = shared_data / "cmu-mocap/01_01.c3d"
    code, _, stderr = run_cli("ingest", source, "-o", tmp_path / "clips.usd", "--chunk-frames", "600")
    assert code == 0, stderr
    assert_layer_holds(tmp_path / "clips.usd", read_capture(source))
