"""The nrusd command frame: help, version, exit codes and one-line errors."""
import subprocess
import sys

import numpy as np

import nrusd
from nrusd.capture import CaptureMeta, LabeledTraces, frames_from_traces
from nrusd.cli.main import SUBCOMMANDS
from nrusd.usd import LayerProvenance, write_markers_layer


def test_help_lists_every_subcommand(run_cli):
    code, out, _ = run_cli("--help")
    assert code == 0
    for name in SUBCOMMANDS:
        assert name in out


def test_every_subcommand_has_help_with_examples(run_cli):
    for name in SUBCOMMANDS:
        code, out, _ = run_cli(name, "--help")
        assert code == 0, name
        assert "example" in out.lower(), f"nrusd {name} --help shows no examples"


def test_version(run_cli):
    code, out, _ = run_cli("--version")
    assert code == 0 and nrusd.__version__ in out


def test_unknown_option_is_one_line_exit_2(run_cli):
    code, _, err = run_cli("check", "--no-such-option", "x.usd")
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "--no-such-option" in err


def test_check_passes_good_file_and_fails_bad_one(run_cli, tmp_path):
    positions = np.random.default_rng(0).normal(size=(10, 3, 3))
    frames = frames_from_traces(LabeledTraces.from_positions(positions, CaptureMeta(rate=100.0)))
    good = write_markers_layer(tmp_path / "good.usda", frames, LayerProvenance("test"))
    code, out, _ = run_cli("check", good)
    assert code == 0 and "ok" in out
    bad = tmp_path / "bad.usda"
    bad.write_text('#usda 1.0\n\ndef Points "P"\n{\n}\n')
    code, out, err = run_cli("check", good, bad)
    assert code == 1
    assert all(line.startswith(f"{bad}: ") for line in out.strip().splitlines())
    assert "(usdGeomValidators:StageMetadataChecker)" in out
    code, out, _ = run_cli("check", tmp_path / "missing.usd")
    assert code == 1 and "no such file" in out


def test_console_script_exit_code_and_no_traceback(tmp_path):
    result = subprocess.run([sys.executable, "-m", "nrusd.cli.main", "check", str(tmp_path / "none.usda")],
                            capture_output=True, text=True)
    assert result.returncode == 1
    assert "Traceback" not in result.stderr


def test_every_package_is_listed_for_installation():
    """pyproject lists packages explicitly (schemas/ and assets/ are mapped in), so a new one must be added."""
    import tomllib
    from pathlib import Path

    repo = Path(__file__).resolve().parent.parent
    config = tomllib.loads((repo / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    folders = {
        ".".join(path.parent.relative_to(repo).parts)
        for path in (repo / "nrusd").rglob("__init__.py")
    }
    assert folders <= listed, f"add to pyproject packages: {sorted(folders - listed)}"
    mapped = config["package-dir"]
    for package in listed:
        folder = repo / mapped.get(package, package.replace(".", "/"))
        assert (folder / "__init__.py").is_file(), f"{package}: no {folder}/__init__.py"
