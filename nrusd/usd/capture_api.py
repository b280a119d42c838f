"""Capture metadata on a prim through the codeless ``NrCaptureAPI`` schema (schemas/schema.usda)."""
from __future__ import annotations

from pxr import Sdf, Usd

from nrusd.capture.model import CaptureMeta
from nrusd.errors import LayerContentError

CAPTURE_API = "NrCaptureAPI"
_PREFIX = "nrusd:capture:"


def apply_capture_meta(prim: Usd.Prim, meta: CaptureMeta) -> None:
    """Apply ``NrCaptureAPI`` to ``prim`` and author every field of ``meta``."""
    prim.AddAppliedSchema(CAPTURE_API)
    values = {
        "rate": meta.rate,
        "sourceFile": Sdf.AssetPath(meta.source_file),
        "sourceFormat": meta.source_format,
        "originalUnits": meta.original_units,
        "originalUpAxis": meta.original_up_axis,
        "markerNames": list(meta.marker_names),
        "cameraCount": meta.camera_count,
        "conversions": list(meta.conversions),
    }
    for name, value in values.items():
        attr = prim.GetAttribute(_PREFIX + name)
        if not attr:
            raise LayerContentError(f"{prim.GetPath()}: schema {CAPTURE_API} is not registered (no {_PREFIX + name})")
        attr.Set(value)
    prim.CreateAttribute(_PREFIX + "firstFrame", Sdf.ValueTypeNames.Int, custom=True).Set(meta.first_frame)


def find_capture_prim(prim: Usd.Prim) -> Usd.Prim | None:
    """``prim`` or its nearest ancestor with ``NrCaptureAPI`` applied."""
    while prim and not prim.IsPseudoRoot():
        if CAPTURE_API in prim.GetAppliedSchemas():
            return prim
        prim = prim.GetParent()
    return None


def read_capture_meta(prim: Usd.Prim) -> CaptureMeta:
    """The capture metadata on ``prim`` or its ancestors; the stage's rate if none is authored."""
    stage = prim.GetStage()
    holder = find_capture_prim(prim)
    if holder is None:
        return CaptureMeta(rate=stage.GetTimeCodesPerSecond(), source_format="usd",
                           source_file=stage.GetRootLayer().identifier)

    def get(name, default):
        value = holder.GetAttribute(_PREFIX + name).Get()
        return default if value is None else value

    source_file = get("sourceFile", Sdf.AssetPath(""))
    return CaptureMeta(
        rate=float(get("rate", stage.GetTimeCodesPerSecond())) or stage.GetTimeCodesPerSecond(),
        source_file=source_file.path if isinstance(source_file, Sdf.AssetPath) else str(source_file),
        source_format=str(get("sourceFormat", "unknown")),
        original_units=str(get("originalUnits", "m")),
        original_up_axis=str(get("originalUpAxis", "Y")),
        marker_names=tuple(get("markerNames", ())),
        camera_count=int(get("cameraCount", 0)),
        first_frame=int(get("firstFrame", 0)),
        conversions=tuple(get("conversions", ())),
    )
