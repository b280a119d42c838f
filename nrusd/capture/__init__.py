"""Capture data model, readers (C3D, TRC, Motive CSV, plain CSV) and synthetic capture rigs."""
from nrusd.capture.model import (
    CaptureMeta,
    LabeledTraces,
    Provenance,
    UnlabeledFrames,
    frames_from_traces,
    traces_from_labeled_frames,
)

__all__ = [
    "CaptureMeta",
    "LabeledTraces",
    "Provenance",
    "UnlabeledFrames",
    "frames_from_traces",
    "traces_from_labeled_frames",
]
