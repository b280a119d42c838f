"""Length units and up axes of capture files, converted to nrusd's metres and Y up.

Readers learn a unit and an up axis from the file where it says (C3D
``POINT:UNITS`` and ``POINT:Y_SCREEN``, TRC ``Units``, Motive ``Length Units``);
otherwise the unit is guessed from the size of the capture volume and the
up axis is the format's convention. Every decision is returned as a sentence
for ``CaptureMeta.conversions`` (DESIGN.md: readers say what they converted).
"""
from __future__ import annotations

import numpy as np

from nrusd.errors import CaptureContentError, CaptureFormatError, ParameterError

METRES_PER_UNIT = {"m": 1.0, "cm": 0.01, "mm": 0.001}
UNIT_ALIASES = {
    "m": "m", "meter": "m", "meters": "m", "metre": "m", "metres": "m",
    "cm": "cm", "centimeter": "cm", "centimeters": "cm", "centimetre": "cm", "centimetres": "cm",
    "mm": "mm", "millimeter": "mm", "millimeters": "mm", "millimetre": "mm", "millimetres": "mm",
}
UP_AXES = ("X", "Y", "Z")
# A human, rope or tree capture volume spans about 0.1-10 m (issue 2); its
# geometric middle is the size a unit guess aims for.
TYPICAL_SPAN_M = 1.0
# Past this distance from the lab origin a coordinate is not a marker in a
# capture volume but a unit mix-up (metres read as millimetres, or worse).
MAX_COORDINATE_M = 1000.0

# Rotations (right-handed, det +1) taking each up axis to +Y, as matrices acting
# on row vectors: p_yup = p @ _TO_Y_UP[axis].
_TO_Y_UP = {
    "Y": np.eye(3),
    # (x, y, z) -> (x, z, -y): a -90 degree turn about X.
    "Z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    # (x, y, z) -> (-y, x, z): a +90 degree turn about Z.
    "X": np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
}
_MAPPING_TEXT = {"Z": "(x, y, z) -> (x, z, -y)", "X": "(x, y, z) -> (-y, x, z)"}


def parse_unit(text: str, where: str) -> str:
    """``"m"``, ``"cm"`` or ``"mm"`` for a unit name as files write it (``Millimeters``, ``mm``, ...)."""
    unit = UNIT_ALIASES.get(str(text).strip().lower())
    if unit is None:
        raise CaptureFormatError(f"{where}: unknown length unit {text!r} (expected m, cm or mm)")
    return unit


def check_unit_option(units: str) -> None:
    """Validate the ``units`` option of a reader: ``auto``, ``m``, ``cm`` or ``mm``."""
    if units != "auto" and units not in METRES_PER_UNIT:
        raise ParameterError(f"units must be auto, m, cm or mm, got {units!r}")


def check_up_axis_option(up_axis: str) -> None:
    """Validate the ``up_axis`` option of a reader: ``auto``, ``X``, ``Y`` or ``Z``."""
    if up_axis != "auto" and up_axis not in UP_AXES:
        raise ParameterError(f"up_axis must be auto, X, Y or Z, got {up_axis!r}")


def capture_span(positions: np.ndarray) -> float:
    """Largest extent over x, y, z of the finite samples, ignoring the outer 1 % (stray reflections).

    Parameters
    ----------
    positions : (P, 3) float
        Samples in any unit; NaN rows are ignored.
    """
    finite = positions[np.isfinite(positions).all(axis=1)]
    if len(finite) == 0:
        return 0.0
    low, high = np.percentile(finite, [1.0, 99.0], axis=0)
    return float(np.max(high - low))


def guess_unit(positions: np.ndarray) -> tuple[str, str]:
    """The unit under which the capture volume is closest (in log scale) to 1 m, and why.

    A static capture (span under 1e-9) cannot be sized from its spread: its
    distance from the origin is used instead.
    """
    finite = positions[np.isfinite(positions).all(axis=1)]
    if len(finite) == 0:
        return "m", "units not given in the file and no samples to size the capture by: assumed metres"
    span = capture_span(finite)
    what = "span"
    if span < 1e-9:
        span = float(np.max(np.abs(finite)))
        what = "distance from the origin"
    if span < 1e-9:
        return "m", "units not given in the file and every coordinate is 0: assumed metres"
    unit = min(METRES_PER_UNIT, key=lambda u: abs(np.log10(span * METRES_PER_UNIT[u] / TYPICAL_SPAN_M)))
    return unit, (
        f"units not given in the file: guessed {unit} from the capture's {what} of {span:.4g} "
        f"(= {span * METRES_PER_UNIT[unit]:.3g} m; a capture spans about 0.1-10 m)"
    )


def check_magnitudes(positions_m: np.ndarray, unit: str, where: str, hint: str = "try --units") -> None:
    """CaptureContentError ``wrong units?`` if converted coordinates are absurdly far from the origin.

    ``positions_m`` is ``(P, 3)`` finite samples in metres (the readers' blocks hold no NaN);
    ``hint`` ends the message.
    """
    if len(positions_m) == 0:
        return
    largest = float(np.max(np.abs(positions_m)))
    if largest > MAX_COORDINATE_M:
        raise CaptureContentError(
            f"{where}: coordinates reach {largest:.3g} m after reading them as {unit} "
            f"(more than {MAX_COORDINATE_M:g} m from the origin): wrong units? ({hint})"
        )


def _apply(positions: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``positions @ rotation`` for a signed permutation matrix, as exact column picks.

    A column pick copies values bit for bit and is far cheaper than a BLAS
    product on an (P, 3) array (which also competes for threads).
    """
    columns = np.argmax(np.abs(rotation), axis=0)
    signs = rotation[columns, np.arange(3)]
    return positions[..., columns] * signs


def to_y_up(positions: np.ndarray, up_axis: str) -> np.ndarray:
    """Rotate ``(..., 3)`` positions so that ``up_axis`` becomes +Y (right-handed, no mirroring)."""
    if up_axis == "Y":
        return positions
    return _apply(positions, _TO_Y_UP[up_axis])


def from_y_up(positions: np.ndarray, up_axis: str) -> np.ndarray:
    """Inverse of :func:`to_y_up`: Y-up positions into a frame whose up axis is ``up_axis``."""
    if up_axis == "Y":
        return positions
    return _apply(positions, _TO_Y_UP[up_axis].T)


def axis_sentence(up_axis: str, reason: str) -> str:
    """The conversions sentence for turning ``up_axis`` into Y up."""
    if up_axis == "Y":
        return f"up axis Y ({reason}): no rotation"
    return f"up axis {up_axis} ({reason}) rotated to Y up as {_MAPPING_TEXT[up_axis]}, right-handed (no mirroring)"
