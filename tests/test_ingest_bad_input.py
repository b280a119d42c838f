"""Bad input to ``nrusd ingest``: exit 2, one stderr line naming the problem and the file, no output left behind."""
from __future__ import annotations

import numpy as np
import pytest

from nrusd.capture.c3d import write_c3d
from nrusd.capture.model import CaptureMeta, LabeledTraces
from nrusd.capture.trc import write_trc

TRC_HEADER = ("PathFileType\t4\t(X/Y/Z)\tt.trc\n"
              "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n"
              "100\t100\t{n}\t2\t{units}\t100\t1\t{n}\nFrame#\tTime\tA\t\t\tB\t\t\n\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n\n")
MOTIVE_11_HEADER = 'comment,"OptiTrack Export Data"\nrighthanded\ninfo,version,1.1\ninfo,framecount,2\n'


def traces(n_frames=30, n_markers=3) -> LabeledTraces:
    rng = np.random.default_rng(4)
    positions = rng.uniform(-1, 1, (n_frames, n_markers, 3)) + [0, 1, 0]
    return LabeledTraces.from_positions(positions, CaptureMeta(rate=100.0))


def trc_rows(*rows: str, n: int | None = None, units: str = "mm") -> str:
    return TRC_HEADER.format(n=len(rows) if n is None else n, units=units) + "".join(row + "\n" for row in rows)


def write_text(name: str, text: str):
    """A maker of the input file ``name`` holding ``text``."""
    def make(tmp_path):
        (tmp_path / name).write_text(text)
        return tmp_path / name
    return make


def cut_c3d(tmp_path):
    whole = write_c3d(tmp_path / "whole.c3d", traces(n_frames=200))
    cut = tmp_path / "cut.c3d"
    cut.write_bytes(whole.read_bytes()[:2000])  # header and parameters survive, most frames do not
    whole.unlink()
    return cut


def cut_c3d_inside_header(tmp_path):
    whole = write_c3d(tmp_path / "whole.c3d", traces())
    cut = tmp_path / "cut.c3d"
    cut.write_bytes(whole.read_bytes()[:700])
    whole.unlink()
    return cut


def trc_cut_mid_row(tmp_path):
    path = write_trc(tmp_path / "cut.trc", traces())
    path.write_text(path.read_text()[:-40])  # the last row loses its last fields and its line end
    return path


def trc_declaring_more_frames(tmp_path):
    return write_trc(tmp_path / "short.trc", traces(n_frames=20), n_frames=400)


BAD_INPUTS = {
    "empty c3d": (write_text("e.c3d", ""), [], "file is empty"),
    "empty trc": (write_text("e.trc", ""), [], "file is empty"),
    "empty csv": (write_text("e.csv", ""), [], "file is empty"),
    "missing file": (lambda tmp_path: tmp_path / "absent.c3d", [], "no such file"),
    "truncated c3d (frames cut)": (cut_c3d, [], "file is truncated (the header declares 200 frames"),
    "truncated c3d (parameters cut)": (cut_c3d_inside_header, [], "not a readable C3D file"),
    "truncated trc (NumFrames)": (trc_declaring_more_frames, [], "the header declares 400 frames, the file holds 20"),
    "truncated trc (row cut)": (trc_cut_mid_row, [], "row(s) cut off mid-row"),
    "truncated trc header": (write_text("h.trc", "PathFileType\t4\t(X/Y/Z)\th.trc\nDataRate\n"), [],
                             "TRC header is truncated"),
    "truncated csv (row cut)": (write_text("cut.csv", "Frame,Time,A_X,A_Y,A_Z\n1,0.00,0.1,1.0,0.2\n2,0.01,0.1,1.0,0.2\n3,0.02,0.1"),
                                [], "row(s) cut off mid-row"),
    "inf in trc": (write_text("inf.trc", trc_rows("1\t0.00\t1\t2\t3\t4\t5\t6", "2\t0.01\t1\tinf\t3\t4\t5\t6")), [],
                   "frame 2, marker column 1 has an infinite coordinate"),
    "partial NaN in csv": (write_text("nan.csv", "Frame,Time,A_X,A_Y,A_Z\n1,0.00,0.1,nan,0.2\n"), [],
                           "NaN in only some of x, y, z"),
    "NaN in motive 1.1": (write_text("nan.csv", MOTIVE_11_HEADER + "frame,0,0.0,0,1,nan,1.0,0.2,7,Marker-7,\n"), [],
                          "a marker coordinate is NaN or inf"),
    "zero markers (all samples empty)": (write_text("z.trc", trc_rows("1\t0.00\t\t\t\t\t\t", "2\t0.01\t\t\t\t\t\t")),
                                         [], "no marker samples in any frame"),
    "zero marker columns": (write_text("z.csv", "Frame,Time\n1,0.0\n2,0.01\n"), [], "no marker columns"),
    "zero frames": (write_text("z.trc", trc_rows(n=0)), [], "the file holds no frames"),
    "timestamps going back": (write_text("t.csv", "Time,A_X,A_Y,A_Z\n0.00,0,1,0\n0.02,0,1,0\n0.01,0,1,0\n"), [],
                              "timestamps are not increasing (time 0.01 s"),
    "duplicate timestamps": (write_text("t.csv", "Time,A_X,A_Y,A_Z\n0.00,0,1,0\n0.01,0,1,0\n0.01,0,1,0\n"), [],
                             "timestamps are not increasing (time 0.01 s"),
    "duplicate frame numbers": (write_text("d.trc", trc_rows("1\t0.00\t1\t2\t3\t4\t5\t6", "1\t0.01\t1\t2\t3\t4\t5\t6")),
                                [], "frame numbers are not increasing (frame 1"),
    "absurd magnitudes, guessed units": (write_text("a.csv", "Frame,Time,A_X,A_Y,A_Z\n1,0.0,1e12,0,0\n2,0.01,3e12,1e12,0\n"),
                                         [], "wrong units?"),
    "absurd magnitudes, given units": (write_text("a.csv", "Frame,Time,A_X,A_Y,A_Z\n1,0.0,1e6,0,0\n2,0.01,1e6,1,0\n"),
                                       ["--units", "m"], "wrong units?"),
    "unknown unit in file": (write_text("u.trc", trc_rows("1\t0.00\t1\t2\t3\t4\t5\t6", units="furlongs")), [],
                             "unknown length unit 'furlongs'"),
    "not a capture table": (write_text("qsm.csv", "ID,parentID,startX,startY,startZ\n0,-1,0,0,0\n"), [],
                            "not a capture CSV (no Frame or Time column"),
    "row without a frame number": (write_text("f.csv", "Frame,Time,A_X,A_Y,A_Z\n1,0.00,0,1,0\n,0.01,0,1,0\n"), [],
                                   "line 3: row without a frame number"),
    "not a number": (write_text("n.csv", "Frame,Time,A_X,A_Y,A_Z\n1,0.0,0.1,abc,0.2\n"), [], "not a number 'abc'"),
    "a USD layer as input": (write_text("layer.usda", "#usda 1.0\n"), [], "cannot tell the capture format"),
    "no rate and no time column": (write_text("r.csv", "Frame,A_X,A_Y,A_Z\n1,0,1,0\n2,0,1,0\n"), [],
                                   "no capture rate and no timestamps"),
    "mid-stream failure in clip mode": (
        write_text("late.trc", trc_rows(*[f"{k}\t{k / 100:.2f}\t1\t2\t3\t4\t5\t6" for k in range(1, 60)],
                                        "60\t0.60\t1\tinf\t3\t4\t5\t6")),
        ["--chunk-frames", "10"], "infinite coordinate"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_exits_2_with_one_line_and_no_output(tmp_path, run_cli, case):
    make_input, extra, expected = BAD_INPUTS[case]
    source = make_input(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    out = tmp_path / "out.usd"
    code, _, stderr = run_cli("ingest", source, "-o", out, *extra)
    assert code == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nrusd ingest: error: "), stderr
    assert expected in lines[0] and str(source) in lines[0], lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no output, no clip folder, no temp files


def test_a_failed_ingest_leaves_an_existing_output_untouched(tmp_path, run_cli):
    out = tmp_path / "out.usda"
    out.write_text("#usda 1.0\n# an earlier result\n")
    (tmp_path / "bad.trc").write_text(trc_rows("1\t0.00\t1\tinf\t3\t4\t5\t6"))
    code, _, _ = run_cli("ingest", tmp_path / "bad.trc", "-o", out)
    assert code == 2 and out.read_text() == "#usda 1.0\n# an earlier result\n"


@pytest.mark.parametrize("args, expected", [
    (["--bogus"], "unrecognized arguments: --bogus"),
    (["--units", "furlongs"], "invalid choice: 'furlongs'"),
    (["--up-axis", "W"], "invalid choice: 'W'"),
    (["--format", "fbx"], "invalid choice: 'fbx'"),
    (["--rate", "0"], "rate must be a positive number"),
    (["--rate", "nan"], "rate must be a positive number"),
    (["--chunk-frames", "-1"], "--chunk-frames must be 0 or more"),
])
def test_bad_options_exit_2_with_one_line(tmp_path, run_cli, args, expected):
    source = write_trc(tmp_path / "ok.trc", traces())
    code, _, stderr = run_cli("ingest", source, "-o", tmp_path / "out.usd", *args)
    assert code == 2 and len(stderr.strip().splitlines()) == 1 and expected in stderr, stderr
    assert not (tmp_path / "out.usd").exists()


@pytest.mark.parametrize("output, expected", [("out.abc", "output must end in"), ("nowhere/out.usd", "does not exist")])
def test_bad_output_paths_exit_2_before_reading(tmp_path, run_cli, output, expected):
    source = write_trc(tmp_path / "ok.trc", traces())
    code, _, stderr = run_cli("ingest", source, "-o", tmp_path / output)
    assert code == 2 and expected in stderr and len(stderr.strip().splitlines()) == 1
