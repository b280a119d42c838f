"""One way to create, provenance-stamp and atomically save an nrusd output layer.

Every layer nrusd writes carries ``upAxis``, ``metersPerUnit``,
``timeCodesPerSecond`` (= the capture rate), start/end time codes, a
``defaultPrim`` with a ``kind``, and provenance in ``customLayerData['nrusd']``.
Frame ``i`` of a capture is time code ``i``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

from pxr import Kind, Sdf, Usd, UsdGeom

import nrusd
from nrusd.errors import LayerContentError, ParameterError
from nrusd.fileio import atomic_output

USD_SUFFIXES = (".usda", ".usdc", ".usd")


@dataclass(frozen=True)
class LayerProvenance:
    """Who wrote a layer, from what, with which parameters.

    ``parameters`` maps a name to a frozen parameter dataclass or a plain value.
    ``inputs`` are file paths; each is recorded with its sha256.
    """

    tool: str
    parameters: dict = field(default_factory=dict)
    inputs: tuple[str, ...] = ()
    command_line: tuple[str, ...] = field(default_factory=lambda: tuple(sys.argv))


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _usd_value(value):
    """A value customLayerData can hold: scalars stay, everything else becomes JSON text."""
    if isinstance(value, (bool, int, float, str)):
        return value
    return json.dumps(value, default=str, sort_keys=True)


def _parameter_dict(parameters: dict) -> dict:
    flat = {}
    for name, value in parameters.items():
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            flat[name] = {key: _usd_value(item) for key, item in dataclasses.asdict(value).items()}
        else:
            flat[name] = _usd_value(value)
    return flat


def provenance_dict(provenance: LayerProvenance) -> dict:
    """The ``customLayerData['nrusd']`` dictionary for ``provenance``."""
    inputs = {}
    for index, path in enumerate(provenance.inputs):
        inputs[f"input{index}"] = {
            "identifier": str(Path(path).resolve()),
            "sha256": file_sha256(path) if Path(path).is_file() else "",
        }
    return {
        "version": nrusd.__version__,
        "tool": provenance.tool,
        "commandLine": shlex.join(provenance.command_line),
        "parameters": _parameter_dict(provenance.parameters),
        "inputs": inputs,
    }


def check_output_path(path: str | os.PathLike, suffixes: tuple[str, ...] = USD_SUFFIXES) -> Path:
    """Validate an output path (a layer, or any file ending in one of ``suffixes``) before any work is done."""
    path = Path(path)
    if path.suffix not in suffixes:
        raise ParameterError(f"{path}: output must end in one of {', '.join(suffixes)}")
    if not path.parent.is_dir():
        raise ParameterError(f"{path}: folder {path.parent} does not exist")
    return path


def create_stage(
    output_path: str | os.PathLike,
    *,
    rate: float,
    start: float,
    end: float,
    provenance: LayerProvenance,
    default_prim: str = "Capture",
    kind: str = Kind.Tokens.component,
    root_type: str = "Xform",
    up_axis: str = UsdGeom.Tokens.y,
    meters_per_unit: float = 1.0,
    sublayers: tuple[str, ...] = (),
) -> Usd.Stage:
    """An in-memory stage with all nrusd layer metadata set; save it with :func:`save_stage`.

    ``sublayers`` are input layer paths; the saved layer refers to them
    relative to itself, so the written chain composes wherever it is moved.
    """
    output_path = check_output_path(output_path)
    stage = Usd.Stage.CreateInMemory(output_path.name)
    UsdGeom.SetStageUpAxis(stage, up_axis)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    stage.SetTimeCodesPerSecond(rate)
    stage.SetFramesPerSecond(rate)
    stage.SetStartTimeCode(start)
    stage.SetEndTimeCode(end)
    root = stage.DefinePrim(Sdf.Path.absoluteRootPath.AppendChild(default_prim), root_type)
    Usd.ModelAPI(root).SetKind(kind)
    stage.SetDefaultPrim(root)
    layer = stage.GetRootLayer()
    layer.customLayerData = {"nrusd": provenance_dict(provenance)}
    # absolute while in memory (an anonymous layer cannot resolve relative paths);
    # save_stage makes them relative to the written file
    layer.subLayerPaths = [str(Path(p).resolve()) for p in sublayers]
    return stage


def _make_sublayers_relative(layer_path: str, folder: Path) -> None:
    """Rewrite absolute sublayer paths of a written layer relative to ``folder`` (no composition)."""
    written = Sdf.Layer.FindOrOpen(layer_path)
    written.subLayerPaths = [
        os.path.relpath(p, folder) if os.path.isabs(p) else p for p in list(written.subLayerPaths)
    ]
    if not written.Save():
        raise LayerContentError(f"{layer_path}: USD could not write the layer")


def save_stage(stage: Usd.Stage, output_path: str | os.PathLike) -> Path:
    """Export the stage's root layer to ``output_path`` atomically (temp file + rename).

    On any failure no file is left behind and an existing file is untouched.
    """
    output_path = check_output_path(output_path)
    with atomic_output(output_path) as temp_path:
        layer = stage.GetRootLayer()
        if not layer.Export(str(temp_path)):
            raise LayerContentError(f"{output_path}: USD could not write the layer")
        if layer.subLayerPaths:
            _make_sublayers_relative(str(temp_path), output_path.resolve().parent)
    return output_path


def open_stage(path: str | os.PathLike) -> Usd.Stage:
    """Open an existing layer for reading; a clear error if it is missing or not USD."""
    path = Path(path)
    if not path.is_file():
        raise LayerContentError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise LayerContentError(f"{path}: file is empty")
    try:
        stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
    except Exception as error:  # pxr raises Tf.ErrorException with a multi-line text
        first_line = str(error).strip().splitlines()[-1] if str(error).strip() else "unreadable"
        raise LayerContentError(f"{path}: not a readable USD layer ({first_line.strip()})") from None
    if stage is None:
        raise LayerContentError(f"{path}: not a readable USD layer")
    return stage


def require_metres_y_up(stage: Usd.Stage) -> None:
    """LayerContentError unless ``stage`` is in metres with Y up, as nrusd reads and writes every layer.

    Nothing is converted on reading: an output sublayers its input, and a
    sublayer's units do not compose, so a layer in centimetres or Z up would
    not line up under its own results. An unauthored metersPerUnit counts as
    metres (USD's fallback, centimetres, would refuse the point caches that
    leave it out); :func:`~nrusd.usd.read_markers` then checks the magnitudes.
    """
    problems = []
    meters_per_unit, up_axis = UsdGeom.GetStageMetersPerUnit(stage), UsdGeom.GetStageUpAxis(stage)
    if UsdGeom.StageHasAuthoredMetersPerUnit(stage) and abs(meters_per_unit - 1.0) > 1e-9:
        problems.append(f"metersPerUnit {meters_per_unit:g}")
    if up_axis != UsdGeom.Tokens.y:
        problems.append(f"upAxis {up_axis}")
    if problems:
        raise LayerContentError(f"{stage.GetRootLayer().identifier}: {' and '.join(problems)}, but nrusd layers are "
                                "in metres with Y up: rescale or rotate the layer, or ingest the capture with "
                                "'nrusd ingest'")


def get_prim(stage: Usd.Stage, prim_path: str, type_name: str | None = None) -> Usd.Prim:
    """The prim at ``prim_path``; a LayerContentError naming file and prim if absent or mistyped."""
    prim = stage.GetPrimAtPath(prim_path)
    where = stage.GetRootLayer().identifier
    if not prim or not prim.IsValid():
        raise LayerContentError(f"{where}: no prim at {prim_path}")
    if type_name is not None and prim.GetTypeName() != type_name:
        raise LayerContentError(f"{where}: {prim_path} is a {prim.GetTypeName() or 'typeless prim'}, expected {type_name}")
    return prim
