"""Whole capture layers: raw markers and labeled traces, written atomically.

Prim layout shared by every capture-derived layer (so sublayered outputs
compose over their inputs): ``/Capture`` (Xform, kind component, with
``NrCaptureAPI``) holding ``Markers`` (raw), ``Traces`` (labeled) and
``Unused`` (points no trace took).
"""
from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np
from pxr import Usd

from nrusd.capture.model import LabeledTraces, UnlabeledFrames
from nrusd.errors import CaptureContentError
from nrusd.usd.capture_api import apply_capture_meta
from nrusd.usd.layer import LayerProvenance, create_stage, save_stage
from nrusd.usd.points import define_markers, define_traces

CAPTURE_PATH = "/Capture"
MARKERS_PATH = "/Capture/Markers"
TRACES_PATH = "/Capture/Traces"
UNUSED_PATH = "/Capture/Unused"
DISPUTED_PATH = "/Capture/Disputed"  # left locations the consensus trackers contradicted each other on


def write_markers_layer(
    output_path: str | os.PathLike,
    frames: UnlabeledFrames,
    provenance: LayerProvenance,
    author_capture: Callable[[Usd.Prim], None] | None = None,
):
    """Write the raw unlabeled markers layer (``/Capture/Markers``); returns the path.

    ``author_capture`` may add further metadata to the ``/Capture`` prim before the save.
    """
    if frames.n_points == 0:
        raise CaptureContentError("the capture has no marker positions in any frame")
    stage = create_stage(output_path, rate=frames.rate, start=0, end=frames.n_frames - 1, provenance=provenance)
    apply_capture_meta(stage.GetPrimAtPath(CAPTURE_PATH), frames.meta)
    if author_capture is not None:
        author_capture(stage.GetPrimAtPath(CAPTURE_PATH))
    define_markers(stage, MARKERS_PATH, frames)
    return save_stage(stage, output_path)


def write_traces_layer(
    output_path: str | os.PathLike,
    traces: LabeledTraces,
    provenance: LayerProvenance,
    *,
    sublayers: tuple[str, ...] = (),
    unused: UnlabeledFrames | None = None,
    disputed: UnlabeledFrames | None = None,
    per_trace: dict[str, np.ndarray] | None = None,
):
    """Write labeled traces (``/Capture/Traces``) and optionally unused points (``/Capture/Unused``) and the
    disputed ones that repair holds back (``/Capture/Disputed``)."""
    stage = create_stage(
        output_path, rate=traces.rate, start=0, end=traces.n_frames - 1, provenance=provenance, sublayers=sublayers
    )
    apply_capture_meta(stage.GetPrimAtPath(CAPTURE_PATH), traces.meta)
    define_traces(stage, TRACES_PATH, traces, per_trace=per_trace)
    for path, points in ((UNUSED_PATH, unused), (DISPUTED_PATH, disputed)):
        if points is not None:
            define_markers(stage, path, points)
    return save_stage(stage, output_path)
