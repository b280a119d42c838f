"""Raw markers and labeled traces as ``UsdGeom.Points`` with time-sampled, varying-count points.

Frame ``i`` of a capture is authored at time code ``start + i``; every frame
gets a sample, empty frames an empty array, so nothing is held over from
the frame before.

* Raw markers: ``points`` and per-point ``widths`` per frame, unlabeled.
* Traces: only the present samples at each time code, ``ids`` = trace ids,
  and ``primvars:nrusd:provenance`` (uchar, vertex) with each sample's
  :class:`~nrusd.capture.Provenance` code. The full id list and names are
  static ``nrusd:traceIds`` / ``nrusd:traceNames``; further per-trace facts
  (rope index, order along a rope, ...) are static ``nrusd:trace:<name>`` arrays.
"""
from __future__ import annotations

import numpy as np
from pxr import Sdf, Usd, UsdGeom, Vt

from nrusd.capture.model import CaptureMeta, LabeledTraces, Provenance, UnlabeledFrames
from nrusd.capture.units import check_magnitudes
from nrusd.errors import LayerContentError
from nrusd.usd.capture_api import read_capture_meta
from nrusd.usd.layer import get_prim, require_metres_y_up

MARKER_WIDTH = 0.014  # m: a 14 mm passive marker, the common size in optical capture
PROVENANCE_PRIMVAR = "nrusd:provenance"
TRACE_ATTR_PREFIX = "nrusd:trace:"

_VT_ARRAY_TYPES = {
    np.dtype(np.int32): (Vt.IntArray, Sdf.ValueTypeNames.IntArray),
    np.dtype(np.int64): (Vt.Int64Array, Sdf.ValueTypeNames.Int64Array),
    np.dtype(np.float32): (Vt.FloatArray, Sdf.ValueTypeNames.FloatArray),
    np.dtype(np.float64): (Vt.DoubleArray, Sdf.ValueTypeNames.DoubleArray),
}


def _extent(positions: np.ndarray, width: float) -> Vt.Vec3fArray:
    """Static extent covering every frame's points, padded by half the marker width."""
    if len(positions) == 0:
        lo = hi = np.zeros(3)
    else:
        lo, hi = np.nanmin(positions, axis=0), np.nanmax(positions, axis=0)
    return Vt.Vec3fArray.FromNumpy(np.stack([lo - width / 2, hi + width / 2]))


def _author_frames(
    stage: Usd.Stage,
    attr: Usd.Attribute,
    frame_offsets: np.ndarray,
    values: np.ndarray,
    to_vt,
) -> None:
    """Author ``values[frame_offsets[i]:frame_offsets[i+1]]`` at time code start + i, in bulk."""
    layer = stage.GetEditTarget().GetLayer()
    attr_path = attr.GetPath()
    start = stage.GetStartTimeCode()
    with Sdf.ChangeBlock():
        for i in range(len(frame_offsets) - 1):
            layer.SetTimeSample(attr_path, start + i, to_vt(values[frame_offsets[i] : frame_offsets[i + 1]]))


def _read_frames(stage: Usd.Stage, attr: Usd.Attribute, n_frames: int, dtype, width: int | None):
    """Concatenated samples of ``attr`` over the stage's frames plus CSR offsets.

    A frame with no authored sample reads as empty.
    """
    start = stage.GetStartTimeCode()
    authored = set(attr.GetTimeSamples())
    chunks = []
    counts = np.zeros(n_frames, dtype=np.int64)
    empty_shape = (0,) if width is None else (0, width)
    for i in range(n_frames):
        time_code = start + i
        value = attr.Get(time_code) if time_code in authored else None
        chunk = np.asarray(value, dtype=dtype) if value is not None else np.zeros(empty_shape, dtype=dtype)
        chunks.append(chunk.reshape(empty_shape[:-1] + (-1,) if width is None else (-1, width)))
        counts[i] = len(chunk)
    values = np.concatenate(chunks) if chunks else np.zeros(empty_shape, dtype=dtype)
    return values, np.concatenate([[0], np.cumsum(counts)])


def _n_frames(stage: Usd.Stage) -> int:
    return int(round(stage.GetEndTimeCode() - stage.GetStartTimeCode())) + 1


def define_markers(stage: Usd.Stage, prim_path: str, frames: UnlabeledFrames, width: float = MARKER_WIDTH) -> UsdGeom.Points:
    """Author the raw unlabeled markers of ``frames`` as a Points prim at ``prim_path``.

    The stage's start/end time codes must span ``frames.n_frames`` frames.
    """
    if _n_frames(stage) != frames.n_frames:
        raise LayerContentError(
            f"{prim_path}: stage spans {_n_frames(stage)} time codes but the capture has {frames.n_frames} frames"
        )
    points = UsdGeom.Points.Define(stage, prim_path)
    widths = np.full(frames.n_points, width, dtype=np.float32)
    _author_frames(stage, points.CreatePointsAttr(), frames.frame_offsets, frames.positions, Vt.Vec3fArray.FromNumpy)
    _author_frames(stage, points.CreateWidthsAttr(), frames.frame_offsets, widths, Vt.FloatArray.FromNumpy)
    points.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    points.CreateExtentAttr(_extent(frames.positions, width))
    return points


def read_markers(stage: Usd.Stage, prim_path: str, meta: CaptureMeta | None = None) -> UnlabeledFrames:
    """Read a Points prim's time-sampled points as an :class:`UnlabeledFrames` capture.

    ``meta`` defaults to the ``NrCaptureAPI`` metadata found on the prim or its ancestors.
    The stage must be in metres with Y up (:func:`~nrusd.usd.layer.require_metres_y_up`),
    and its points within ``MAX_COORDINATE_M`` of the origin.
    """
    require_metres_y_up(stage)
    prim = get_prim(stage, prim_path, "Points")
    where = f"{stage.GetRootLayer().identifier}: {prim_path}"
    attr = UsdGeom.Points(prim).GetPointsAttr()
    if not attr.HasAuthoredValue():
        raise LayerContentError(f"{where} has no points")
    positions, offsets = _read_frames(stage, attr, _n_frames(stage), np.float64, 3)
    broken = ~np.isfinite(positions).all(axis=1)
    if broken.any():
        frame = int(np.searchsorted(offsets, np.argmax(broken), side="right")) - 1
        raise LayerContentError(f"{where}: {int(broken.sum())} point(s) are NaN or inf, the first at time code "
                                f"{stage.GetStartTimeCode() + frame:g}")
    check_magnitudes(positions, "m", where, hint="the layer is read in metres: rescale one in millimetres or centimetres")
    return UnlabeledFrames(positions=positions, frame_offsets=offsets, meta=meta or read_capture_meta(prim))


def define_traces(
    stage: Usd.Stage,
    prim_path: str,
    traces: LabeledTraces,
    width: float = MARKER_WIDTH,
    per_trace: dict[str, np.ndarray] | None = None,
) -> UsdGeom.Points:
    """Author labeled traces: present samples only at each time code, with ids and provenance.

    ``per_trace`` maps a name to an ``(M,)`` int or float array stored as ``nrusd:trace:<name>``.
    """
    per_trace = per_trace or {}
    for name, values in per_trace.items():
        values = np.asarray(values)
        if values.shape != (traces.n_markers,) or values.dtype not in _VT_ARRAY_TYPES:
            raise LayerContentError(f"{prim_path}: per-trace {name!r} must be ({traces.n_markers},) int or float")
    if _n_frames(stage) != traces.n_frames:
        raise LayerContentError(
            f"{prim_path}: stage spans {_n_frames(stage)} time codes but the traces have {traces.n_frames} frames"
        )
    points = UsdGeom.Points.Define(stage, prim_path)
    present = traces.present
    frame_index, marker_index = np.nonzero(present)
    offsets = np.concatenate([[0], np.cumsum(present.sum(axis=1))])
    positions = traces.positions[frame_index, marker_index]
    _author_frames(stage, points.CreatePointsAttr(), offsets, positions, Vt.Vec3fArray.FromNumpy)
    _author_frames(stage, points.CreateIdsAttr(), offsets, traces.ids[marker_index], Vt.Int64Array.FromNumpy)
    _author_frames(
        stage, points.CreateWidthsAttr(), offsets, np.full(len(positions), width, np.float32), Vt.FloatArray.FromNumpy
    )
    points.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    primvar = UsdGeom.PrimvarsAPI(points).CreatePrimvar(
        PROVENANCE_PRIMVAR, Sdf.ValueTypeNames.UCharArray, UsdGeom.Tokens.vertex
    )
    primvar.GetAttr().SetDocumentation(
        "Per-sample provenance: " + ", ".join(f"{code.value}={code.name.lower()}" for code in Provenance)
    )
    _author_frames(
        stage, primvar.GetAttr(), offsets, traces.provenance[frame_index, marker_index], Vt.UCharArray.FromNumpy
    )
    points.CreateExtentAttr(_extent(positions, width))
    prim = points.GetPrim()
    prim.CreateAttribute("nrusd:traceIds", Sdf.ValueTypeNames.Int64Array, custom=False).Set(
        Vt.Int64Array.FromNumpy(traces.ids)
    )
    prim.CreateAttribute("nrusd:traceNames", Sdf.ValueTypeNames.StringArray, custom=False).Set(list(traces.names))
    for name, values in per_trace.items():
        values = np.asarray(values)
        vt_array, value_type = _VT_ARRAY_TYPES[values.dtype]
        prim.CreateAttribute(TRACE_ATTR_PREFIX + name, value_type, custom=False).Set(vt_array.FromNumpy(values))
    return points


def read_traces(stage: Usd.Stage, prim_path: str, meta: CaptureMeta | None = None) -> LabeledTraces:
    """Read a traces Points prim back into :class:`LabeledTraces` (NaN where nothing is authored).

    The stage must be in metres with Y up (:func:`~nrusd.usd.layer.require_metres_y_up`).
    """
    require_metres_y_up(stage)
    prim = get_prim(stage, prim_path, "Points")
    where = f"{stage.GetRootLayer().identifier}: {prim_path}"
    ids_attr = prim.GetAttribute("nrusd:traceIds")
    if not ids_attr or not ids_attr.HasAuthoredValue():
        raise LayerContentError(f"{where} is not an nrusd traces prim (no nrusd:traceIds)")
    trace_ids = np.asarray(ids_attr.Get(), dtype=np.int64)
    names = tuple(prim.GetAttribute("nrusd:traceNames").Get() or ())
    n_frames = _n_frames(stage)
    points = UsdGeom.Points(prim)
    positions, offsets = _read_frames(stage, points.GetPointsAttr(), n_frames, np.float64, 3)
    sample_ids, id_offsets = _read_frames(stage, points.GetIdsAttr(), n_frames, np.int64, None)
    provenance_attr = UsdGeom.PrimvarsAPI(prim).GetPrimvar(PROVENANCE_PRIMVAR).GetAttr()
    codes, code_offsets = _read_frames(stage, provenance_attr, n_frames, np.uint8, None)
    if not (np.array_equal(offsets, id_offsets) and np.array_equal(offsets, code_offsets)):
        raise LayerContentError(f"{where}: points, ids and provenance differ in count at some time code")
    column_of_id = {trace_id: column for column, trace_id in enumerate(trace_ids)}
    try:
        columns = np.array([column_of_id[i] for i in sample_ids], dtype=np.int64)
    except KeyError as error:
        raise LayerContentError(f"{where}: sample id {error.args[0]} is not in nrusd:traceIds") from None
    frame_index = np.repeat(np.arange(n_frames), np.diff(offsets))
    dense = np.full((n_frames, len(trace_ids), 3), np.nan)
    dense_codes = np.zeros((n_frames, len(trace_ids)), np.uint8)
    dense[frame_index, columns] = positions
    dense_codes[frame_index, columns] = codes
    return LabeledTraces(
        positions=dense, provenance=dense_codes, meta=meta or read_capture_meta(prim), ids=trace_ids, names=names
    )


def read_per_trace(stage: Usd.Stage, prim_path: str) -> dict[str, np.ndarray]:
    """The static ``nrusd:trace:<name>`` arrays of a traces prim, by name."""
    prim = get_prim(stage, prim_path, "Points")
    return {
        attr.GetName()[len(TRACE_ATTR_PREFIX) :]: np.asarray(attr.Get())
        for attr in prim.GetAttributes()
        if attr.GetName().startswith(TRACE_ATTR_PREFIX)
    }
