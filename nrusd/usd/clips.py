"""Long captures as USD value clips: one clip layer per chunk of frames, stitched with ``UsdUtils.StitchClips``.

Layout written for ``OUT.usd``::

    OUT.usd                      root layer: nrusd metadata + provenance, /Capture with NrCaptureAPI,
                                 the clips metadata on the prim and the whole session's extent
    OUT_clips/<kind>.00000.usdc  one clip per chunk, time codes = session frames
    OUT_clips/topology.usdc      static topology of the clips (the root's strongest sublayer)
    OUT_clips/manifest.usdc      which attributes the clips hold

Only one chunk is in memory at a time. Every clip layer sets its
startTimeCode and endTimeCode (``StitchClips`` needs them, FACTS.md). The
whole set is built in a temporary folder beside ``OUT`` and moved into place
at the end, so a failure leaves neither ``OUT`` nor its clip folder behind
and an existing pair is replaced only once the new one is complete.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdUtils, Vt

from nrusd.capture.model import CaptureMeta, LabeledTraces, UnlabeledFrames
from nrusd.capture.readers import CaptureStream, file_traces
from nrusd.errors import CaptureContentError
from nrusd.fileio import permission_bits
from nrusd.usd.capture_api import apply_capture_meta
from nrusd.usd.layer import LayerProvenance, check_output_path, create_stage, save_stage
from nrusd.usd.layers import CAPTURE_PATH, MARKERS_PATH, TRACES_PATH
from nrusd.usd.points import MARKER_WIDTH, define_markers, define_traces

TOPOLOGY_NAME = "topology.usdc"
MANIFEST_NAME = "manifest.usdc"


def clip_folder(output_path: str | os.PathLike) -> Path:
    """The folder of clip layers that belongs to a stitched layer ``output_path``."""
    output_path = Path(output_path)
    return output_path.with_name(f"{output_path.stem}_clips")


class ClipLayerWriter:
    """Write one capture prim (raw markers or traces) as value clips, chunk by chunk.

    Use as a context manager: :meth:`add_markers` or :meth:`add_traces` once
    per consecutive chunk, then :meth:`finish`; leaving the block without
    finishing (an error) removes everything written so far.

    Parameters
    ----------
    output_path : path-like
        The stitched root layer (.usda, .usdc or .usd).
    prim_path : str
        ``/Capture/Markers`` or ``/Capture/Traces``.
    provenance : LayerProvenance
    width : float
        Marker width in metres.
    """

    def __init__(self, output_path: str | os.PathLike, prim_path: str, provenance: LayerProvenance,
                 width: float = MARKER_WIDTH) -> None:
        self.output_path = check_output_path(output_path)
        self.prim_path, self.provenance, self.width = prim_path, provenance, width
        # clips record the tool but not the input hashes: hashing a long input once per clip is wasted work
        self._clip_provenance = dataclasses.replace(provenance, inputs=())
        self.folder = clip_folder(self.output_path)
        self._scratch = Path(tempfile.mkdtemp(prefix=f".{self.output_path.stem}.", dir=self.output_path.parent))
        self._clips_dir = self._scratch / self.folder.name
        self._clips_dir.mkdir()
        self._clip_paths: list[str] = []
        self._low, self._high = np.full(3, np.inf), np.full(3, -np.inf)
        self.n_frames = self.n_points = 0
        self._rate = None

    def __enter__(self) -> ClipLayerWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        shutil.rmtree(self._scratch, ignore_errors=True)

    def _add(self, start: int, n_frames: int, rate: float, samples: np.ndarray, author: Callable) -> None:
        if start != self.n_frames:
            raise CaptureContentError(f"{self.output_path}: chunk starts at frame {start}, expected {self.n_frames}")
        clip = self._clips_dir / f"{Path(self.prim_path).name.lower()}.{len(self._clip_paths):05d}.usdc"
        stage = create_stage(clip, rate=rate, start=start, end=start + n_frames - 1, provenance=self._clip_provenance)
        author(stage)
        save_stage(stage, clip)
        self._clip_paths.append(str(clip))
        if len(samples):
            self._low = np.minimum(self._low, samples.min(axis=0))
            self._high = np.maximum(self._high, samples.max(axis=0))
        self.n_frames += n_frames
        self.n_points += len(samples)
        self._rate = rate

    def add_markers(self, start: int, frames: UnlabeledFrames) -> None:
        """Write frames ``start`` .. ``start + frames.n_frames - 1`` of the raw markers as one clip."""
        self._add(start, frames.n_frames, frames.rate, frames.positions,
                  lambda stage: define_markers(stage, self.prim_path, frames, self.width))

    def add_traces(self, start: int, traces: LabeledTraces) -> None:
        """Write frames ``start`` .. of labeled traces as one clip (trace columns may grow between chunks)."""
        self._add(start, traces.n_frames, traces.rate, traces.positions[traces.present],
                  lambda stage: define_traces(stage, self.prim_path, traces, self.width))

    def finish(self, meta: CaptureMeta, *, trace_names: tuple[str, ...] | None = None,
               sublayers: tuple[str, ...] = ()) -> Path:
        """Stitch the clips, write the root layer and move both into place.

        ``meta`` is the capture metadata once every chunk is read (a stream
        knows its marker names and truncation warnings only at the end);
        ``trace_names`` (traces only) are the final trace names, authored on
        the root over the first clip's; ``sublayers`` are input layers.
        """
        if self.n_points == 0:
            raise CaptureContentError(f"{self.output_path}: the capture has no marker positions in any frame")
        scratch, suffix = self._scratch, self.output_path.suffix
        stitched = Sdf.Layer.CreateNew(str(scratch / f"stitched{suffix}"))
        UsdUtils.StitchClips(stitched, self._clip_paths, self.prim_path, 0, self.n_frames - 1)
        clips_info = dict(stitched.GetPrimAtPath(self.prim_path).GetInfo("clips")["default"])
        for made, name in ((f"stitched.topology{suffix}", TOPOLOGY_NAME), (f"stitched.manifest{suffix}", MANIFEST_NAME)):
            Sdf.Layer.FindOrOpen(str(scratch / made)).Export(str(self._clips_dir / name))
        clips_info["assetPaths"] = Sdf.AssetPathArray([f"./{self.folder.name}/{Path(p).name}" for p in self._clip_paths])
        clips_info["manifestAssetPath"] = Sdf.AssetPath(f"./{self.folder.name}/{MANIFEST_NAME}")
        root_path = scratch / self.output_path.name
        stage = create_stage(root_path, rate=self._rate, start=0, end=self.n_frames - 1, provenance=self.provenance)
        apply_capture_meta(stage.GetPrimAtPath(CAPTURE_PATH), meta)
        prim = stage.OverridePrim(self.prim_path)
        prim.SetMetadata("clips", {"default": clips_info})
        # the topology's static values are the first clip's; the root states the whole session's
        UsdGeom.Points(prim).CreateExtentAttr(
            Vt.Vec3fArray.FromNumpy(np.stack([self._low - self.width / 2, self._high + self.width / 2])))
        if trace_names is not None:
            prim.CreateAttribute("nrusd:traceIds", Sdf.ValueTypeNames.Int64Array, custom=False).Set(
                Vt.Int64Array.FromNumpy(np.arange(len(trace_names), dtype=np.int64)))
            prim.CreateAttribute("nrusd:traceNames", Sdf.ValueTypeNames.StringArray, custom=False).Set(list(trace_names))
        save_stage(stage, root_path)
        del stage, stitched
        # sublayers set on the saved file: the in-memory stage cannot resolve paths relative to it
        root_layer = Sdf.Layer.FindOrOpen(str(root_path))
        output_dir = self.output_path.resolve().parent
        root_layer.subLayerPaths = [f"./{self.folder.name}/{TOPOLOGY_NAME}"] + [
            os.path.relpath(Path(p).resolve(), output_dir) for p in sublayers]
        root_layer.Save()
        del root_layer
        self._move_into_place(root_path)
        return self.output_path

    def _move_into_place(self, root_path: Path) -> None:
        """Replace the clip folder and the root layer with the finished ones (old ones kept until both are ready)."""
        os.chmod(self._clips_dir, permission_bits(0o777))  # mkdtemp made it private; a pipeline must read it
        for clip in self._clips_dir.iterdir():
            os.chmod(clip, permission_bits())
        os.chmod(root_path, permission_bits())
        previous = self._scratch / "previous"
        previous.mkdir()
        if self.folder.exists():
            os.replace(self.folder, previous / self.folder.name)
        os.replace(self._clips_dir, self.folder)
        os.replace(root_path, self.output_path)


def write_capture_clips(
    stream: CaptureStream,
    output_path: str | os.PathLike,
    provenance: LayerProvenance,
    traces_path: str | os.PathLike | None = None,
) -> CaptureMeta:
    """Write a capture stream's raw markers, and with ``traces_path`` its labeled traces, as value clips.

    One chunk of ``stream`` is in memory at a time; the traces layer (read
    with ``keep_labels``) sublayers the markers layer. Both layers or
    neither: a failure removes what was written. Returns the stream's final
    metadata (its ``n_frames`` and ``n_points`` are set by then).
    """
    traces_writer = ClipLayerWriter(traces_path, TRACES_PATH, provenance) if traces_path else contextlib.nullcontext()
    with ClipLayerWriter(output_path, MARKERS_PATH, provenance) as markers, traces_writer as traces:
        for start, frames in stream:
            markers.add_markers(start, frames)
            if traces is not None:
                traces.add_traces(start, file_traces(frames, stream.path))
        meta = stream.meta
        markers.finish(meta)
        if traces is not None:
            try:
                traces.finish(meta, trace_names=meta.marker_names, sublayers=(str(output_path),))
            except BaseException:
                remove_clip_layer(output_path)  # no half of a two-file output
                raise
    return meta


def remove_clip_layer(output_path: str | os.PathLike) -> None:
    """Delete a stitched layer and its clip folder (undo of a finished :class:`ClipLayerWriter`)."""
    Path(output_path).unlink(missing_ok=True)
    shutil.rmtree(clip_folder(output_path), ignore_errors=True)


def is_clip_stitched(stage: Usd.Stage, prim_path: str = MARKERS_PATH) -> bool:
    """True if the prim at ``prim_path`` takes its samples from value clips."""
    prim = stage.GetPrimAtPath(prim_path)
    return bool(prim) and len(Usd.ClipsAPI(prim).GetClipAssetPaths() or []) > 0

