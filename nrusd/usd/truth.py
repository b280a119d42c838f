"""Ground-truth layers of the synthetic rigs: what ``nrusd synth`` writes.

Every scene writes ``markers.usd`` (the raw, unlabeled capture with its
artifacts, ``/Capture/Markers``) and ``truth.usd`` (the true traces,
``/Capture/Traces``, sublayering markers.usd). Rope scenes add
``curves.usd``: the true centrelines as time-sampled catmullRom
``BasisCurves`` at ``/Capture/Ropes`` (ribbons with normals), sublayering
truth.usd, so opening curves.usd composes all three.

:func:`write_scene` dispatches on the scene's type
(``functools.singledispatch``): a new kind of scene adds its writer with
``register_scene_writer(TreeScene, write_tree_scene)`` and can reuse
:func:`write_capture_layers` for the two capture layers.
"""
from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np
from pxr import UsdGeom

from nrusd.capture.rigs.scene import RopeScene, SyntheticScene
from nrusd.errors import LayerContentError, ParameterError, require
from nrusd.fileio import removed_on_failure
from nrusd.usd.capture_api import apply_capture_meta
from nrusd.usd.curves import define_curves, read_curves
from nrusd.usd.layer import LayerProvenance, create_stage, open_stage, save_stage
from nrusd.usd.layers import CAPTURE_PATH, write_markers_layer, write_traces_layer

ROPES_PATH = "/Capture/Ropes"
MARKERS_FILE, TRUTH_FILE, CURVES_FILE = "markers.usd", "truth.usd", "curves.usd"


def write_capture_layers(
    scene: SyntheticScene,
    out_dir: Path,
    provenance: LayerProvenance,
    per_trace: dict[str, np.ndarray] | None = None,
    author_capture=None,
) -> list[Path]:
    """Write markers.usd and truth.usd (sublayering markers.usd) into ``out_dir``; returns both paths.

    ``per_trace`` maps a name to an ``(M,)`` int or float array stored on the
    truth traces prim as ``nrusd:trace:<name>``; ``author_capture(prim)`` may add
    scene metadata to markers.usd's ``/Capture`` prim.
    """
    markers = write_markers_layer(out_dir / MARKERS_FILE, scene.frames, provenance, author_capture)
    written = [markers]
    with removed_on_failure(written):
        written.append(write_traces_layer(out_dir / TRUTH_FILE, scene.truth, provenance,
                                          sublayers=(str(markers),), per_trace=per_trace))
    return written


@functools.singledispatch
def write_scene(scene: SyntheticScene, out_dir: str | os.PathLike, provenance: LayerProvenance) -> list[Path]:
    """Write a synthetic scene's layers into the existing folder ``out_dir``; returns the paths written.

    All or nothing: if one layer fails, the ones already written are removed.
    Writers of other packages (e.g. tree scenes) are registered when this
    module is imported (tree scenes: :mod:`nrusd.usd.tree_truth`, imported below).
    """
    return write_capture_layers(scene, check_scene_dir(out_dir), provenance)


def register_scene_writer(scene_type: type, writer) -> None:
    """Make :func:`write_scene` use ``writer(scene, out_dir, provenance) -> list[Path]`` for ``scene_type``."""
    write_scene.register(scene_type)(writer)


def check_scene_dir(out_dir: str | os.PathLike) -> Path:
    """``out_dir`` as a Path; ParameterError unless it is an existing folder (scene writers write into it)."""
    out_dir = Path(out_dir)
    require(out_dir.is_dir(), ParameterError, f"{out_dir}: output folder does not exist")
    return out_dir


@write_scene.register
def _write_rope_scene(scene: RopeScene, out_dir: str | os.PathLike, provenance: LayerProvenance) -> list[Path]:
    out_dir = check_scene_dir(out_dir)
    per_trace = {"rope": scene.rope_of_trace.astype(np.int64),
                 "orderAlongRope": scene.order_along_rope.astype(np.int64)}
    written = write_capture_layers(scene, out_dir, provenance, per_trace=per_trace)
    with removed_on_failure(written):
        written.append(write_rope_curves_layer(out_dir / CURVES_FILE, scene, provenance, sublayers=(str(written[1]),)))
    return written


def write_rope_curves_layer(
    output_path: str | os.PathLike, scene: RopeScene, provenance: LayerProvenance, sublayers: tuple[str, ...] = ()
) -> Path:
    """The true rope centrelines ``scene.curves (F, C, K, 3)`` as time-sampled catmullRom BasisCurves.

    One prim ``/Capture/Ropes`` with C curves of K vertices; widths are the
    rope diameters (ribbon widths), and ribbons carry their normals.
    """
    n_frames, n_curves, n_samples, _ = scene.curves.shape
    stage = create_stage(output_path, rate=scene.rate, start=0, end=n_frames - 1, provenance=provenance,
                         sublayers=sublayers)
    apply_capture_meta(stage.GetPrimAtPath(CAPTURE_PATH), scene.truth.meta)
    widths = None
    if scene.widths is not None:
        widths = np.repeat(np.asarray(scene.widths, dtype=np.float64), n_samples)
    normals = None if scene.normals is None else scene.normals.reshape(n_frames, n_curves * n_samples, 3)
    define_curves(
        stage, ROPES_PATH, scene.curves.reshape(n_frames, n_curves * n_samples, 3), np.full(n_curves, n_samples),
        widths=widths, normals=normals, basis=UsdGeom.Tokens.catmullRom, wrap=UsdGeom.Tokens.pinned,
        time_sampled=True,
    )
    return save_stage(stage, output_path)


def read_rope_curves(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """(curves (F, C, K, 3), normals (F, C, K, 3) or None) from a curves.usd written by :func:`write_scene`."""
    stage = open_stage(path)
    points, counts = read_curves(stage, ROPES_PATH)
    require(len(counts) > 0 and bool(np.all(counts == counts[0])), LayerContentError,
            f"{path}: {ROPES_PATH} curves differ in vertex count")
    require(points.ndim == 3, LayerContentError, f"{path}: {ROPES_PATH} has no time-sampled points")
    n_curves, n_samples = len(counts), int(counts[0])
    normals_attr = UsdGeom.BasisCurves(stage.GetPrimAtPath(ROPES_PATH)).GetNormalsAttr()
    times = normals_attr.GetTimeSamples()
    normals = None
    if times:
        normals = np.stack([np.asarray(normals_attr.Get(t), dtype=np.float64) for t in times])
        normals = normals.reshape(len(times), n_curves, n_samples, 3)
    return points.reshape(len(points), n_curves, n_samples, 3), normals


# the writers of other scene types register themselves when imported
from nrusd.usd import tree_truth  # noqa: E402,F401
