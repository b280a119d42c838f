"""Capture readers: round trips against known truth, conversions, streaming, and every real file in ../shared/data."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from nrusd.capture.c3d import write_c3d
from nrusd.capture.model import CaptureMeta, LabeledTraces, traces_from_labeled_frames
from nrusd.capture.readers import (
    FORMATS,
    CaptureStream,
    detect_format,
    file_traces,
    read_capture,
)
from nrusd.capture.trc import write_trc
from nrusd.capture.units import from_y_up, guess_unit, to_y_up
from nrusd.errors import CaptureContentError, CaptureFormatError, NrusdError

SHARED_DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
REAL_CAPTURES = sorted(
    p.relative_to(SHARED_DATA).as_posix()
    for p in SHARED_DATA.rglob("*") if p.suffix.lower() in (".c3d", ".trc", ".csv")
) if SHARED_DATA.is_dir() else []
# files that are not readable captures, and the one-line reason each must fail with
UNREADABLE = {
    "c3d-org-samples/sample_16/giant.c3d": "no marker samples",  # every residual is -1 (all invalid)
    "pyomeca-tests/markers.trc": "file is truncated",  # declares 652 frames, holds 93
    "ezc3d-testFiles/Optotrak.c3d": "file is truncated",  # header and POINT:FRAMES say 1149 frames, holds 29
    "rtwig/QSM.csv": "not a capture CSV",  # tree structure models, not marker tables
    "rtwig/QSM2.csv": "not a capture CSV",
    "rtwig/validation.csv": "not a capture CSV",
}


def make_traces(n_frames=40, n_markers=5, seed=0, rate=100.0, gap_fraction=0.1) -> LabeledTraces:
    """Smooth random marker paths in a 2 m volume, 1 m above the floor, with random gaps."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)[:, None, None] / rate
    phase = rng.uniform(0, 2 * np.pi, (1, n_markers, 3))
    centre = rng.uniform(-1, 1, (1, n_markers, 3)) + np.array([0.0, 1.0, 0.0])
    positions = centre + 0.2 * np.sin(2 * np.pi * 0.7 * t + phase)
    positions[rng.random((n_frames, n_markers)) < gap_fraction] = np.nan
    names = tuple(f"M{k:02d}" for k in range(n_markers))
    return LabeledTraces.from_positions(positions, CaptureMeta(rate=rate), names=names)


def assert_same_traces(frames, truth: LabeledTraces, atol: float) -> None:
    """The read frames hold exactly the truth's present samples, labeled with the truth's markers."""
    assert frames.meta.marker_names == truth.names
    traces = traces_from_labeled_frames(frames, n_markers=truth.n_markers)
    np.testing.assert_array_equal(np.isnan(traces.positions), np.isnan(truth.positions))
    np.testing.assert_allclose(traces.positions, truth.positions, atol=atol)


def test_rotations_are_right_handed_and_take_up_to_y():
    for axis, up in (("X", [1.0, 0, 0]), ("Y", [0, 1.0, 0]), ("Z", [0, 0, 1.0])):
        np.testing.assert_allclose(to_y_up(np.array([up]), axis), [[0, 1, 0]])
        basis = to_y_up(np.eye(3), axis)
        assert np.linalg.det(basis) == pytest.approx(1.0)  # a rotation, not a mirror
        np.testing.assert_allclose(from_y_up(basis, axis), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(to_y_up(np.array([[1.0, 2.0, 3.0]]), "Z"), [[1.0, 3.0, -2.0]])  # (x, z, -y)


@pytest.mark.parametrize("unit, scale", [("m", 1.0), ("cm", 100.0), ("mm", 1000.0)])
def test_unit_guess_recovers_the_unit_of_a_human_sized_capture(unit, scale):
    truth = make_traces(n_markers=8)
    present = truth.positions[~np.isnan(truth.positions[..., 0])]
    guessed, sentence = guess_unit(present * scale)
    assert guessed == unit and "guessed" in sentence


@pytest.mark.parametrize("units", ["m", "cm", "mm"])
@pytest.mark.parametrize("up_axis", ["X", "Y", "Z"])
def test_c3d_round_trip_recovers_positions_units_and_axes(tmp_path, units, up_axis):
    truth = make_traces(seed=3)
    path = write_c3d(tmp_path / "take.c3d", truth, units=units, up_axis=up_axis)
    frames = read_capture(path, keep_labels=True)
    assert_same_traces(frames, truth, atol=2e-6)  # float32 on disk
    assert frames.meta.original_units == units and frames.meta.original_up_axis == up_axis
    assert frames.rate == truth.rate and frames.meta.source_format == "c3d"
    if up_axis != "Y":
        assert any("rotated to Y up" in s for s in frames.meta.conversions)


def test_c3d_labels_dropped_unless_asked(tmp_path):
    path = write_c3d(tmp_path / "take.c3d", make_traces())
    assert read_capture(path).labels is None
    assert read_capture(path, keep_labels=True).labels is not None


def test_trc_round_trip_and_explicit_options_override_the_file(tmp_path):
    truth = make_traces(seed=5)
    path = write_trc(tmp_path / "take.trc", truth, units="mm", up_axis="Z")
    frames = read_capture(path, up_axis="Z", keep_labels=True)
    assert_same_traces(frames, truth, atol=1e-7)  # written to 0.1 micrometre
    as_cm = read_capture(path, units="cm", up_axis="Z")
    np.testing.assert_allclose(as_cm.positions, frames.positions * 10)
    assert any("the file says mm" in s for s in as_cm.meta.conversions)


def test_trc_zero_triples_are_missing_and_counted(tmp_path):
    truth = make_traces(gap_fraction=0.0)
    path = write_trc(tmp_path / "take.trc", truth)
    text = path.read_text().splitlines()
    fields = text[6].split("\t")
    fields[2:5] = ["0.000000"] * 3  # frame 1, first marker: the (0, 0, 0) "not seen" convention
    text[6] = "\t".join(fields)
    path.write_text("\n".join(text) + "\n")
    frames = read_capture(path)
    assert frames.n_points == truth.n_frames * truth.n_markers - 1
    assert any("1 samples at exactly (0, 0, 0)" in s for s in frames.meta.conversions)


@pytest.mark.parametrize("chunk_frames", [1, 7, 1000])
def test_streaming_in_chunks_gives_the_whole_read(tmp_path, chunk_frames):
    truth = make_traces(n_frames=50, seed=9)
    path = write_trc(tmp_path / "take.trc", truth)
    whole = read_capture(path, keep_labels=True)
    stream = CaptureStream(path, keep_labels=True, chunk_frames=chunk_frames)
    chunks = list(stream)
    assert [start for start, _ in chunks] == list(range(0, 50, min(chunk_frames, 50)))
    np.testing.assert_array_equal(np.concatenate([c.positions for _, c in chunks]), whole.positions)
    np.testing.assert_array_equal(np.concatenate([c.counts for _, c in chunks]), whole.counts)
    assert stream.meta == whole.meta


def test_file_traces_are_the_labeled_columns_and_need_names(tmp_path):
    truth = make_traces(n_frames=20, seed=4)
    path = write_trc(tmp_path / "take.trc", truth)
    frames = read_capture(path, keep_labels=True)
    traces = file_traces(frames, path)
    assert traces.names == truth.names
    np.testing.assert_array_equal(np.isnan(traces.positions), np.isnan(truth.positions))
    np.testing.assert_allclose(traces.positions, truth.positions, atol=1e-6)
    unnamed = dataclasses.replace(frames, meta=dataclasses.replace(frames.meta, marker_names=()))
    with pytest.raises(CaptureContentError, match="take.trc: --labeled asked for, but the file has no marker labels"):
        file_traces(unnamed, path)


def test_skipped_frame_numbers_become_empty_frames(tmp_path):
    path = tmp_path / "take.csv"
    path.write_text("Frame,Time,A_X,A_Y,A_Z\n1,0.00,0.1,1.0,0.2\n2,0.01,0.1,1.0,0.2\n5,0.04,0.2,1.1,0.3\n")
    frames = read_capture(path)
    np.testing.assert_array_equal(frames.counts, [1, 1, 0, 0, 1])
    assert frames.rate == pytest.approx(100.0)
    assert any("2 frame numbers missing" in s for s in frames.meta.conversions)


def test_unit_guess_waits_for_the_first_chunk_with_samples(tmp_path):
    rows = [f"{k},{k / 100:.2f},,," for k in range(1, 31)] + [f"{k},{k / 100:.2f},{40 * k},1500,{-20 * k}"
                                                                for k in range(31, 41)]
    path = tmp_path / "late.csv"
    path.write_text("Frame,Time,A_X,A_Y,A_Z\n" + "\n".join(rows) + "\n")
    chunks = list(CaptureStream(path, chunk_frames=10))
    assert [frames.n_points for _, frames in chunks] == [0, 0, 0, 10]
    np.testing.assert_allclose(chunks[-1][1].frame(0), [[1.24, 1.5, -0.62]])  # millimetres, guessed late


def test_plain_csv_column_styles_and_guessed_units(tmp_path):
    path = tmp_path / "take.csv"
    path.write_text("Time,C7[0],C7[1],C7[2],C7[3],head.x,head.y,head.z\n"
                    "0.0,100,1500,200,1,900,1700,-500\n0.02,101,1502,201,1,901,1702,-501\n")
    frames = read_capture(path, keep_labels=True)
    assert frames.meta.marker_names == ("C7", "head")
    np.testing.assert_allclose(frames.frame(0), [[0.1, 1.5, 0.2], [0.9, 1.7, -0.5]])
    assert frames.rate == pytest.approx(50.0)
    assert any("guessed mm" in s for s in frames.meta.conversions)


def test_vicon_nexus_trajectories_after_a_devices_section(tmp_path):
    path = tmp_path / "nexus.csv"
    devices = "Devices\n1000\n,,Plate\nFrame,Sub Frame,Fx\n,,N\n" + "".join(f"{k},0,1.5\n" for k in range(1, 90))
    path.write_text(devices + "\nTrajectories\n100\n,,S:A,,,S:B,,\nFrame,Sub Frame,X,Y,Z,X,Y,Z\n,,mm,mm,mm,mm,mm,mm\n"
                    "1,0,100,200,1500,,,\n2,0,101,201,1501,400,300,900\n\nJoints\n100\n")
    frames = read_capture(path, keep_labels=True)
    assert frames.meta.marker_names == ("S:A", "S:B") and frames.rate == 100.0
    np.testing.assert_array_equal(frames.counts, [1, 2])
    np.testing.assert_allclose(frames.frame(0), [[0.1, 1.5, -0.2]])  # Vicon Z up -> (x, z, -y)


def test_motive_csv_1_1_rows_with_ragged_markers(tmp_path):
    path = tmp_path / "take.csv"
    path.write_text(
        'comment,"OptiTrack Export Data"\nrighthanded\ninfo,version,1.1\ninfo,framecount,3\ninfo,rigidbodycount,0\n'
        "frame,0,0.00000000,0,2,0.1,1.0,0.2,7,Marker-7,0.3,1.1,0.4,8,Marker-8,\n"
        "frame,1,0.00833333,0,0,\n"
        "frame,2,0.01666667,0,1,0.5,1.2,0.6,9,Marker-9,\n")
    frames = read_capture(path, keep_labels=True)
    np.testing.assert_array_equal(frames.counts, [2, 0, 1])
    assert frames.meta.marker_names == ("Marker-7", "Marker-8", "Marker-9")
    np.testing.assert_array_equal(frames.labels, [0, 1, 2])
    np.testing.assert_allclose(frames.frame(2), [[0.5, 1.2, 0.6]])
    assert frames.rate == pytest.approx(120.0, rel=1e-4)


def test_motive_labeled_table_keeps_markers_and_leaves_out_rigid_bodies(tmp_path):
    path = tmp_path / "take.csv"
    path.write_text(
        "Format Version,1.23,Take Name,T,Export Frame Rate,120.000000,Total Exported Frames,2,"
        "Length Units,Millimeters,Coordinate Space,Global\n\n"
        ",Type,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Marker,Marker,Marker\n"
        ",Name,RB,RB,RB,RB,S:A,S:A,S:A\n,ID,1,1,1,1,2,2,2\n"
        ",,Rotation,Rotation,Rotation,Rotation,Position,Position,Position\n"
        "Frame,Time (Seconds),X,Y,Z,W,X,Y,Z\n0,0.0,0,0,0,1,100,1200,300\n1,0.008333,0,0,0,1,,,\n")
    frames = read_capture(path, keep_labels=True)
    assert frames.meta.marker_names == ("S:A",) and frames.rate == 120.0
    np.testing.assert_array_equal(frames.counts, [1, 0])
    np.testing.assert_allclose(frames.frame(0), [[0.1, 1.2, 0.3]])
    assert any("left out 4 columns" in s for s in frames.meta.conversions)


def test_format_detection(tmp_path):
    assert set(FORMATS) == {"c3d", "trc", "motive-csv", "csv"}
    (tmp_path / "a.csv").write_text("Format Version,1.23\n")
    (tmp_path / "b.csv").write_text("Frame,Time,A_X,A_Y,A_Z\n")
    (tmp_path / "c.usd").write_text("#usda 1.0\n")
    assert detect_format(tmp_path / "a.csv") == "motive-csv"
    assert detect_format(tmp_path / "b.csv") == "csv"
    with pytest.raises(CaptureFormatError, match="cannot tell the capture format"):
        detect_format(tmp_path / "c.usd")


def test_progress_reports_frames_done(tmp_path):
    path = write_trc(tmp_path / "take.trc", make_traces(n_frames=30))
    done = []
    list(CaptureStream(path, chunk_frames=10, progress=done.append))
    assert done == [10, 20, 30]


# ----- the real recordings in ../shared/data -----

@pytest.mark.parametrize("name", REAL_CAPTURES)
def test_every_real_capture_is_read_or_fails_with_one_clear_line(shared_data, name):
    path = shared_data / name
    if name in UNREADABLE:
        with pytest.raises(NrusdError) as error:
            read_capture(path)
        message = str(error.value)
        assert UNREADABLE[name] in message and str(path) in message and "\n" not in message
        return
    frames = read_capture(path, keep_labels=True)
    assert frames.n_points > 0 and np.isfinite(frames.positions).all()
    assert frames.meta.conversions and frames.meta.source_format in ("c3d", "trc", "motiveCsv", "csv")
    assert np.abs(frames.positions).max() < 1000  # metres: no unconverted millimetres slipped through
    assert frames.labels.min() >= 0 and frames.labels.max() < len(frames.meta.marker_names)


def _finite_c3d_samples(path: Path) -> int:
    """Independent count with ezc3d: finite, residual >= 0, not in the non-marker groups."""
    import ezc3d

    data = ezc3d.c3d(str(path))
    point = data["parameters"]["POINT"]
    points = data["data"]["points"][:3]
    labels = point["LABELS"]["value"][: points.shape[1]]  # some files list more labels than points
    non_markers = {v.strip() for g in ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS", "MODELED")
                   if g in point for v in point[g]["value"]}
    keep = np.array([label.strip() not in non_markers for label in labels])
    ok = np.isfinite(points[:, keep]).all(axis=0) & (data["data"]["meta_points"]["residuals"][0][keep] >= 0)
    return int(ok.sum())


@pytest.mark.parametrize("name", [n for n in REAL_CAPTURES if n.endswith(".c3d") and n not in UNREADABLE
                                  and not n.endswith("Eb015si.c3d")])
def test_c3d_reader_keeps_every_valid_sample(shared_data, name):
    assert read_capture(shared_data / name).n_points == _finite_c3d_samples(shared_data / name)


def test_nexus_csv_export_agrees_with_its_c3d(shared_data):
    csv = read_capture(shared_data / "pyomeca-tests/markers.csv", keep_labels=True)
    c3d = read_capture(shared_data / "ezc3d-testFiles/Vicon.c3d", keep_labels=True)
    assert csv.meta.marker_names == c3d.meta.marker_names
    a, b = traces_from_labeled_frames(csv), traces_from_labeled_frames(c3d)
    np.testing.assert_array_equal(np.isnan(a.positions), np.isnan(b.positions))
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-5)  # the CSV prints 6 significant digits


def test_kinetics_toolkit_csv_agrees_with_its_c3d(shared_data):
    csv = read_capture(shared_data / "kineticstoolkit/kinematics_tennis_serve.csv", up_axis="Z", keep_labels=True)
    c3d = read_capture(shared_data / "kineticstoolkit/kinematics_tennis_serve.c3d", keep_labels=True)
    assert tuple(f"Derrick:{n}" for n in csv.meta.marker_names) == c3d.meta.marker_names
    np.testing.assert_allclose(traces_from_labeled_frames(csv).positions, traces_from_labeled_frames(c3d).positions,
                               atol=1e-6)


def test_tennis_serve_nan_file_has_gaps_exactly_where_the_complete_one_has_data(shared_data):
    complete = traces_from_labeled_frames(
        read_capture(shared_data / "kineticstoolkit/kinematics_tennis_serve.c3d", keep_labels=True))
    gapped = traces_from_labeled_frames(
        read_capture(shared_data / "kineticstoolkit/kinematics_tennis_serve_nan.c3d", keep_labels=True))
    assert not np.isnan(complete.positions).any()
    missing = np.isnan(gapped.positions[..., 0])
    assert missing.sum() == 145 and set(np.nonzero(missing)[1]) == {complete.names.index("Derrick:RSHO")}
    np.testing.assert_array_equal(gapped.positions[~missing], complete.positions[~missing])


def test_sgi_c3d_read_by_the_fallback_matches_the_pc_encoding(shared_data):
    sgi = read_capture(shared_data / "c3d-org-samples/sample_01/Eb015si.c3d", keep_labels=True)
    pc = read_capture(shared_data / "c3d-org-samples/sample_01/Eb015pi.c3d", keep_labels=True)
    assert any("pure-Python c3d package" in s for s in sgi.meta.conversions)
    np.testing.assert_array_equal(sgi.counts, pc.counts)
    np.testing.assert_allclose(sgi.positions, pc.positions, atol=1e-6)


def test_non_marker_points_are_left_out(shared_data):
    frames = read_capture(shared_data / "c3d-org-samples/sample_03/gait-pig-nz.c3d", keep_labels=True)
    assert not any(name.endswith(("Angles", "Force", "Moment", "Power")) for name in frames.meta.marker_names)
    assert any("left out 34 non-marker points" in s for s in frames.meta.conversions)


@pytest.mark.parametrize("name, declared, held", [("pyomeca-tests/markers.trc", 652, 93),
                                                   ("ezc3d-testFiles/Optotrak.c3d", 1149, 29)])
def test_truncated_real_files_are_read_partially_only_when_asked(shared_data, name, declared, held):
    frames = read_capture(shared_data / name, allow_truncated=True)
    assert frames.n_frames == held
    assert any(s.startswith("WARNING: file is truncated") and f"declares {declared} frames" in s
               for s in frames.meta.conversions)


def test_motive_unlabeled_export_matches_its_documented_shape(shared_data):
    frames = read_capture(shared_data / "tensegrity-optitrack/T5_3A_thirdcomp.csv", keep_labels=True)
    assert frames.n_frames == 1694 and frames.rate == pytest.approx(120.0)
    assert frames.counts.max() == 18 and int((frames.counts == 0).sum()) == 7
    assert len(frames.meta.marker_names) == 313


def test_absurd_magnitudes_are_wrong_units(tmp_path):
    path = tmp_path / "take.csv"
    path.write_text("Frame,Time,A_X,A_Y,A_Z\n1,0.0,1e6,2e6,3e6\n2,0.01,1e6,2e6,3e6\n")
    with pytest.raises(CaptureContentError, match="wrong units"):
        read_capture(path, units="m")
