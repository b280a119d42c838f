"""``nrusd batch``: takes in parallel on Dask equal single runs; a bad take fails alone; skips; one-line errors."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nrusd.capture.c3d import write_c3d
from nrusd.capture.model import CaptureMeta, LabeledTraces
from nrusd.capture.trc import write_trc
from nrusd.deliver import batch
from nrusd.usd import MARKERS_PATH, TRACES_PATH, check_file, open_stage, read_markers, read_traces

pytest.importorskip("dask.distributed")

GOOD = ("a_take.trc", "b_take.c3d", "c_take.trc")
BAD = "bad_take.trc"


def swinging_traces(seed: int, n_frames: int = 40, n_markers: int = 5) -> LabeledTraces:
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)[:, None, None] / 100.0
    positions = rng.uniform(-1, 1, (1, n_markers, 3)) + [0, 1.2, 0] + 0.1 * np.sin(7 * t + rng.uniform(0, 6, (1, n_markers, 3)))
    positions[rng.random((n_frames, n_markers)) < 0.1] = np.nan
    return LabeledTraces.from_positions(positions, CaptureMeta(rate=100.0), names=tuple(f"m{k}" for k in range(n_markers)))


def write_takes(folder: Path) -> None:
    """Three good takes (TRC and C3D) and one TRC cut off mid-file."""
    folder.mkdir()
    for seed, name in enumerate(GOOD):
        writer = write_c3d if name.endswith(".c3d") else write_trc
        writer(folder / name, swinging_traces(seed))
    good = (folder / GOOD[0]).read_bytes()
    (folder / BAD).write_bytes(good[: len(good) // 2])
    (folder / "notes.txt").write_text("not a take: .txt is only read when named\n")


def errors_of(path) -> list:
    return [problem for problem in check_file(path) if problem.severity == "error"]


@pytest.fixture(scope="module")
def batch_run(tmp_path_factory):
    """One real ``nrusd batch ingest`` process over a folder of takes on two local workers."""
    root = tmp_path_factory.mktemp("batch")
    write_takes(root / "takes")
    out = root / "out"
    completed = subprocess.run(
        [sys.executable, "-m", "nrusd.cli.main", "batch", "ingest", str(root / "takes"), "-o", str(out),
         "--workers", "2", "--json", "--", "--labeled", "-q"],
        check=False, capture_output=True, text=True, timeout=120,
    )
    return root, out, completed


def test_batch_layers_equal_single_runs(batch_run, run_cli, tmp_path):
    root, out, _ = batch_run
    for name in GOOD:
        stem = Path(name).stem
        single = tmp_path / f"{stem}.usd"
        code, _, err = run_cli("ingest", root / "takes" / name, "-o", single, "--labeled", "-q")
        assert code == 0, err
        for suffix in ("", "_traces"):
            assert errors_of(out / f"{stem}{suffix}.usd") == []
        batched_stage, single_stage = open_stage(out / f"{stem}.usd"), open_stage(single)
        batched, alone = read_markers(batched_stage, MARKERS_PATH), read_markers(single_stage, MARKERS_PATH)
        np.testing.assert_array_equal(batched.frame_offsets, alone.frame_offsets)
        np.testing.assert_array_equal(batched.positions, alone.positions)
        samples = [stage.GetPrimAtPath(MARKERS_PATH).GetAttribute("points").GetTimeSamples()
                   for stage in (batched_stage, single_stage)]
        assert samples[0] == samples[1] and len(samples[0]) == 40
        # the --labeled flag after -- reached the take: its traces equal the single run's
        np.testing.assert_array_equal(read_traces(open_stage(out / f"{stem}_traces.usd"), TRACES_PATH).positions,
                                      read_traces(open_stage(tmp_path / f"{stem}_traces.usd"), TRACES_PATH).positions)
        # provenance as a single run's: same tool, parameters and input hash; a command line of nrusd itself
        provenance = [stage.GetRootLayer().customLayerData["nrusd"] for stage in (batched_stage, single_stage)]
        for key in ("tool", "parameters", "inputs"):
            assert provenance[0][key] == provenance[1][key]
        assert provenance[0]["commandLine"].split()[1:4] == ["ingest", str(root / "takes" / name), "-o"]


def test_corrupt_take_fails_alone_and_is_named(batch_run):
    _, out, completed = batch_run
    assert completed.returncode == 1
    bad_lines = [line for line in completed.stderr.splitlines() if BAD in line]
    assert len(bad_lines) == 1 and "FAILED" in bad_lines[0] and "truncated" in bad_lines[0]
    assert sum(" ok " in line for line in completed.stderr.splitlines()) == len(GOOD)
    assert not (out / "bad_take.usd").exists() and not (out / "notes.usd").exists()
    assert sorted(path.name for path in out.iterdir()) == sorted(
        f"{Path(name).stem}{suffix}.usd" for name in GOOD for suffix in ("", "_traces"))


def test_json_records_and_totals(batch_run):
    _, out, completed = batch_run
    report = json.loads(completed.stdout)
    records = {Path(record["input"]).name: record for record in report["takes"]}
    assert sorted(records) == sorted((*GOOD, BAD))  # notes.txt is not a take
    for name in GOOD:
        record = records[name]
        assert (record["status"], record["exit_code"], record["error"]) == ("ok", 0, "")
        assert record["output"] == str(out / f"{Path(name).stem}.usd") and record["seconds"] > 0
    bad = records[BAD]
    assert bad["status"] == "failed" and bad["exit_code"] == 2
    assert bad["error"].startswith("nrusd ingest: error:") and BAD in bad["error"]
    totals = report["totals"]
    assert (totals["takes"], totals["ok"], totals["failed"], totals["skipped"], totals["workers"]) == (4, 3, 1, 0, 2)


def test_existing_outputs_are_skipped_unless_overwrite(batch_run, run_cli):
    root, out, _ = batch_run
    goods = [root / "takes" / name for name in GOOD]
    before = {path: path.stat().st_mtime_ns for path in out.iterdir()}
    code, stdout, err = run_cli("batch", "ingest", *goods, "-o", out)
    assert code == 0, err
    assert err.count("skipped") == len(GOOD) and "3 skipped" in stdout
    assert {path: path.stat().st_mtime_ns for path in out.iterdir()} == before
    first = out / "a_take.usd"
    positions = read_markers(open_stage(first), MARKERS_PATH).positions
    code, stdout, err = run_cli("batch", "ingest", goods[0], "-o", out, "--overwrite", "--workers", "1", "--json")
    assert code == 0, err
    assert json.loads(stdout)["takes"][0]["status"] == "ok"
    assert first.stat().st_mtime_ns > before[first]
    np.testing.assert_array_equal(read_markers(open_stage(first), MARKERS_PATH).positions, positions)
    assert errors_of(first) == []


def test_check_stage_on_an_existing_cluster(batch_run, run_cli):
    _, out, _ = batch_run
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        code, stdout, err = run_cli("batch", "check", out / "a_take.usd", out / "b_take_traces.usd",
                                    "--scheduler", cluster.scheduler_address, "--json")
    assert code == 0, err
    report = json.loads(stdout)
    assert [record["status"] for record in report["takes"]] == ["ok", "ok"]
    assert all(record["output"] is None for record in report["takes"]) and "-> None" not in err
    assert report["takes"][0]["input"] == str((out / "a_take.usd").resolve())  # absolute for remote workers
    assert report["totals"]["workers"] == cluster.scheduler_address


def test_find_inputs_scans_folders_and_globs(tmp_path):
    write_takes(tmp_path / "takes")
    (tmp_path / "takes" / ".a_take.tmp.trc").write_text("an atomic write in progress")
    names = [path.name for path in batch.find_inputs("ingest", [str(tmp_path / "takes")])]
    assert names == sorted((*GOOD, BAD))
    globbed = batch.find_inputs("ingest", [str(tmp_path / "takes" / "*.trc"), str(tmp_path / "takes" / GOOD[0])])
    assert [path.name for path in globbed] == ["a_take.trc", "bad_take.trc", "c_take.trc"]  # each once
    named = batch.find_inputs("ingest", [str(tmp_path / "takes" / "notes.txt")])
    assert [path.name for path in named] == ["notes.txt"]
    (tmp_path / "layers" / "day1").mkdir(parents=True)
    (tmp_path / "layers" / "day1" / "x.usda").write_text("#usda 1.0\n")
    recursive = batch.find_inputs("track", [str(tmp_path / "**" / "*.usda")])
    assert recursive == [tmp_path / "layers" / "day1" / "x.usda"]
    takes = batch.plan_takes("track", [Path("in/x.usda")], Path("out"), ["--order", "3"])
    assert takes == [batch.Take("in/x.usda", str(Path("out/x.usd")), ("track", "in/x.usda", "-o", "out/x.usd", "--order", "3"))]


def test_first_error_line():
    stderr = "nrusd ingest: mm -> m\nnrusd ingest: error: x.trc: file is truncated\nmore\n"
    assert batch.first_error_line(stderr, 2) == "nrusd ingest: error: x.trc: file is truncated"
    traceback = 'Traceback (most recent call last):\n  File "nrusd/errors.py", line 3\nValueError: boom\n'
    assert batch.first_error_line(traceback, 1) == "ValueError: boom"
    assert batch.first_error_line("", -9) == "killed by signal SIGKILL"
    assert batch.first_error_line("", 3) == "exit code 3 with nothing on stderr"


@pytest.mark.parametrize("case", ["empty folder", "no glob match", "missing file", "unknown stage", "outdir is a file",
                                  "workers 0", "workers not a number", "workers with scheduler", "output flag",
                                  "same stem", "output is input", "flags without --", "no outdir"])
def test_bad_usage_is_one_line_exit_2(case, tmp_path, run_cli):
    write_takes(tmp_path / "takes")
    (tmp_path / "empty").mkdir()
    (tmp_path / "other").mkdir()
    write_trc(tmp_path / "other" / "a_take.trc", swinging_traces(5))
    (tmp_path / "file.usd").write_text("")
    takes, out = tmp_path / "takes", tmp_path / "out"
    args, expected = {
        "empty folder": (["ingest", tmp_path / "empty", "-o", out], "no ingest inputs"),
        "no glob match": (["ingest", str(takes / "*.c3x"), "-o", out], "no ingest inputs"),
        "missing file": (["ingest", takes / "nope.c3d", "-o", out], "no such file"),
        "unknown stage": (["frobnicate", takes, "-o", out], "invalid choice: 'frobnicate'"),
        "outdir is a file": (["ingest", takes, "-o", tmp_path / "file.usd"], "is a file"),
        "workers 0": (["ingest", takes, "-o", out, "--workers", "0"], "--workers must be 1 or more"),
        "workers not a number": (["ingest", takes, "-o", out, "--workers", "two"], "invalid int value"),
        "workers with scheduler": (["ingest", takes, "-o", out, "--workers", "2", "--scheduler", "tcp://x:1"],
                                   "--workers sizes the local cluster"),
        "output flag": (["ingest", takes, "-o", out, "--", "--output", "x.usd"], "set by batch"),
        "same stem": (["ingest", takes / "a_take.trc", tmp_path / "other", "-o", out], "would both write"),
        "output is input": (["track", tmp_path / "file.usd", "-o", tmp_path], "would overwrite the input"),
        "flags without --": (["ingest", takes, "-o", out, "--labeled"], "after --"),
        "no outdir": (["ingest", takes], "-o OUTDIR is required"),
    }[case]
    code, _, err = run_cli("batch", *args)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and expected in err and "Traceback" not in err
    assert not out.exists()


def test_missing_dask_names_the_extra(tmp_path, run_cli, monkeypatch):
    write_takes(tmp_path / "takes")
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # import raises ImportError
    code, _, err = run_cli("batch", "ingest", tmp_path / "takes", "-o", tmp_path / "out")
    assert code == 2 and "pip install 'nrusd[distributed]'" in err and len(err.strip().splitlines()) == 1


def test_unreachable_scheduler_is_one_line(tmp_path, run_cli, monkeypatch):
    write_takes(tmp_path / "takes")
    monkeypatch.setattr(batch, "CONNECT_TIMEOUT_S", 0.5)
    code, _, err = run_cli("batch", "ingest", tmp_path / "takes" / GOOD[0], "-o", tmp_path / "out",
                           "--scheduler", "tcp://127.0.0.1:9", "-q")
    assert code == 2 and "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "a_take.usd").exists()
