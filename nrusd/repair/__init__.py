"""Trace repair (dissertation 3.4.2-3.4.4): swaps, gaps, unused data; pure numpy/scipy."""
from nrusd.repair.gaps import GapParams, fill_gaps, midpoint_estimate
from nrusd.repair.stretch import is_stretched, segment_lengths, stretch_ratios
from nrusd.repair.swaps import SwapParams, SwapReport, repair_swaps
from nrusd.repair.unused import UnusedParams, add_unused

__all__ = [
    "GapParams",
    "SwapParams",
    "SwapReport",
    "UnusedParams",
    "add_unused",
    "fill_gaps",
    "is_stretched",
    "midpoint_estimate",
    "repair_swaps",
    "segment_lengths",
    "stretch_ratios",
]
