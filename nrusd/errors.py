"""Typed errors whose messages name the file, prim or parameter at fault.

The CLI turns every :class:`NrusdError` into one line on stderr and exit code 2.
"""
from __future__ import annotations


class NrusdError(ValueError):
    """Base of all errors caused by bad input or bad parameters (exit code 2)."""


class CaptureFormatError(NrusdError):
    """A capture file (C3D, TRC, CSV, ...) is missing, empty, truncated or malformed."""


class CaptureContentError(NrusdError):
    """A capture parses but its content is unusable: NaN/inf, no markers, wrong units, bad timestamps."""


class LayerContentError(NrusdError):
    """A USD layer lacks the prim, attribute or metadata a stage needs."""


class ParameterError(NrusdError):
    """A parameter value is out of its allowed range."""


def require(condition: bool, error: type[NrusdError], message: str) -> None:
    """Raise ``error(message)`` unless ``condition`` holds (use instead of ``assert`` on input)."""
    if not condition:
        raise error(message)
