"""The Fig. 3.8 protocol: held-back gaps in complete rope data, our filler against peers.

Dissertation 3.5: "5,000 randomly generated gaps" are cut into complete
captured data, filled, and the mean error over all frames of the gaps of each
size is plotted against gap size. Here every filler sees the very same gaps,
one at a time, each cut into otherwise complete data.

Fillers share one signature, ``filler(positions, structure, column, start, stop) -> (stop - start, 3)``:
``positions (F, M, 3)`` metres with NaN at ``[start:stop, column]`` only.

Peers: ``linear``, ``spline`` (cubic) and ``pchip`` over the marker's own
samples (scipy); ``pattern`` -- Vicon-style pattern fill that copies the
motion of a donor marker (the nearest along the rope) and blends the offset
between the gap ends; ``pca`` -- a principal-component filler after
Gløersen & Federolf (2016, PLoS ONE 11(3): e0152616): distance-weighted,
normalised marker coordinates, principal components from the frames without
gaps, missing coordinates reconstructed from the components fitted to the
known ones; the PyPI ``gapfill`` package's spline, pattern and rigid-body
fills when it is installed (the ``peers`` extra).
"""
from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator

from nrusd.capture.model import CaptureMeta, LabeledTraces
from nrusd.errors import ParameterError, require
from nrusd.repair.gaps import GapParams, fill_gaps, pca_fill
from nrusd.rope.structure import RopeStructure

Filler = Callable[[np.ndarray, RopeStructure, int, int, int], np.ndarray]


@dataclass(frozen=True)
class RopeData:
    """Complete rope motion to cut gaps into: ``positions (F, M, 3)`` metres, no NaN."""

    name: str
    positions: np.ndarray
    structure: RopeStructure
    rate: float = 100.0


def _known_frames(positions: np.ndarray, column: int) -> tuple[np.ndarray, np.ndarray]:
    known = ~np.isnan(positions[:, column, 0])
    frames = np.nonzero(known)[0]
    return frames, positions[frames, column]


def fill_linear(positions, structure, column, start, stop):
    """Peer: linear interpolation between the samples bounding the gap."""
    frames, values = _known_frames(positions, column)
    gap = np.arange(start, stop)
    return np.stack([np.interp(gap, frames, values[:, axis]) for axis in range(3)], axis=1)


def fill_spline(positions, structure, column, start, stop):
    """Peer: a cubic spline through all of the marker's samples (scipy CubicSpline)."""
    frames, values = _known_frames(positions, column)
    return CubicSpline(frames, values, axis=0)(np.arange(start, stop))


def fill_pchip(positions, structure, column, start, stop):
    """Peer: shape-preserving piecewise cubic through the marker's samples (scipy PCHIP)."""
    frames, values = _known_frames(positions, column)
    return PchipInterpolator(frames, values, axis=0)(np.arange(start, stop))


def rope_donors(structure: RopeStructure, positions: np.ndarray, column: int, n_donors: int) -> list[int]:
    """The ``n_donors`` markers nearest ``column`` along its rope, towards the rope's first end on ties
    (else, off the ropes, the markers nearest on average)."""
    rope_of = structure.rope_of_trace(positions.shape[1])
    if rope_of[column] >= 0 and len(structure.ropes[rope_of[column]]) > n_donors:
        rope = structure.ropes[rope_of[column]]
        k = int(np.nonzero(rope == column)[0][0])
        return [int(rope[i]) for i in np.argsort(np.abs(np.arange(len(rope)) - k), kind="stable")[1 : n_donors + 1]]
    distance = np.nanmean(np.linalg.norm(positions - positions[:, [column]], axis=-1), axis=0)
    distance[column] = np.inf
    return [int(i) for i in np.argsort(distance)[:n_donors]]


def fill_pattern(positions, structure, column, start, stop):
    """Peer: Vicon-style pattern fill -- the donor's motion plus the gap-end offsets blended linearly."""
    donor = rope_donors(structure, positions, column, 1)[0]
    k, e = start - 1, stop
    weight = ((np.arange(start, stop) - k) / (e - k))[:, None]
    offset = (1 - weight) * (positions[k, column] - positions[k, donor]) + weight * (positions[e, column] - positions[e, donor])
    return positions[start:stop, donor] + offset


def fill_pca(positions, structure, column, start, stop):
    """Peer: PCA gap filling after Gløersen & Federolf (2016) over all markers (:func:`nrusd.repair.gaps.pca_fill`)."""
    return pca_fill(positions, column, start, stop)


def ours(params: GapParams = GapParams()) -> Filler:
    """Our filler (:func:`nrusd.repair.gaps.fill_gaps`) with ``params`` as a Fig. 3.8 filler."""

    def fill(positions, structure, column, start, stop):
        traces = LabeledTraces.from_positions(positions, CaptureMeta(rate=100.0))  # the rate plays no part in filling
        return fill_gaps(traces, structure, params).positions[start:stop, column]

    return fill


def optional_peers() -> dict[str, Filler]:
    """The PyPI ``gapfill`` fillers when installed (``pip install nrusd[peers]``).

    ``gapfill-spline`` (its Vicon-style local spline), ``gapfill-pattern``
    (donor = next marker along the rope) and ``gapfill-rbt`` (rigid-body fill
    from the three markers nearest along the rope). A gap the package
    declines to fill (too few frames around it) falls back to linear
    interpolation, so every filler answers every gap. Kinetics Toolkit's
    ``fill_missing_samples`` wraps ``scipy.interp1d`` and matches the ``spline``
    peer to 1e-6 mm, so it adds no column of its own.
    """
    try:
        if not hasattr(np, "int"):
            np.int = int  # gapfill 0.0.7 still uses the alias removed in numpy 1.24
        import gapfill
    except ImportError:
        return {}

    def run(fill, positions, structure, column, start, stop, *donors):
        target = positions[:, column].copy()
        fill(target, *donors)
        estimate = target[start:stop]
        if np.isnan(estimate).any():
            return fill_linear(positions, structure, column, start, stop)
        return estimate

    def fill_gapfill_spline(positions, structure, column, start, stop):
        return run(gapfill.fill_marker_gap_interp, positions, structure, column, start, stop)

    def fill_gapfill_pattern(positions, structure, column, start, stop):
        donor = positions[:, rope_donors(structure, positions, column, 1)[0]].copy()
        return run(gapfill.fill_marker_gap_pattern, positions, structure, column, start, stop, donor)

    def fill_gapfill_rbt(positions, structure, column, start, stop):
        cluster = np.stack([positions[:, d] for d in rope_donors(structure, positions, column, 3)])
        return run(gapfill.fill_marker_gap_rbt, positions, structure, column, start, stop, cluster)

    return {"gapfill-spline": fill_gapfill_spline, "gapfill-pattern": fill_gapfill_pattern,
            "gapfill-rbt": fill_gapfill_rbt}


def standard_fillers(include_optional: bool = True) -> dict[str, Filler]:
    """Ours (constrained and the dissertation's midpoint), then every peer, by name."""
    fillers: dict[str, Filler] = {
        "ours": ours(GapParams(method="constrained")),
        "midpoint": ours(GapParams(method="midpoint")),
        "linear": fill_linear,
        "spline": fill_spline,
        "pchip": fill_pchip,
        "pattern": fill_pattern,
        "pca": fill_pca,
    }
    if include_optional:
        fillers.update(optional_peers())
    return fillers


def random_gaps(data: list[RopeData], n_gaps: int, min_length: int = 5, max_length: int = 100, seed: int = 0) -> np.ndarray:
    """(G, 4) int64 rows ``(data index, column, start, stop)`` of held-back gaps.

    Lengths uniform in ``[min_length, max_length]``; the data set is drawn in
    proportion to its samples; every gap has a known frame before and after.
    """
    require(n_gaps >= 1, ParameterError, f"n_gaps must be >= 1, got {n_gaps}")
    require(1 <= min_length <= max_length, ParameterError, "need 1 <= min_length <= max_length")
    sizes = np.array([d.positions.shape[0] * d.positions.shape[1] for d in data], float)
    require(all(d.positions.shape[0] >= max_length + 2 for d in data), ParameterError,
            f"every data set needs at least {max_length + 2} frames for gaps up to {max_length}")
    rng = np.random.default_rng(seed)
    which = rng.choice(len(data), size=n_gaps, p=sizes / sizes.sum())
    lengths = rng.integers(min_length, max_length + 1, size=n_gaps)
    rows = np.empty((n_gaps, 4), np.int64)
    for g in range(n_gaps):
        n_frames, n_markers = data[which[g]].positions.shape[:2]
        start = rng.integers(1, n_frames - lengths[g])
        rows[g] = which[g], rng.integers(n_markers), start, start + lengths[g]
    return rows


def gap_errors(data: list[RopeData], gaps: np.ndarray, fillers: dict[str, Filler]) -> dict[str, np.ndarray]:
    """Mean Euclidean error (m) over each gap's frames, ``(G,)`` per filler name."""
    errors = {name: np.empty(len(gaps)) for name in fillers}
    for g, (index, column, start, stop) in enumerate(gaps):
        truth = data[index].positions
        held = truth.copy()
        held[start:stop, column] = np.nan
        for name, filler in fillers.items():
            estimate = filler(held, data[index].structure, int(column), int(start), int(stop))
            errors[name][g] = np.linalg.norm(estimate - truth[start:stop, column], axis=-1).mean()
    return errors


def error_by_length(gaps: np.ndarray, errors: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(lengths (L,), gap counts (L,), mean error (L,) per filler): Fig. 3.8's curve."""
    lengths = gaps[:, 3] - gaps[:, 2]
    values, inverse, counts = np.unique(lengths, return_inverse=True, return_counts=True)
    means = {name: np.bincount(inverse, weights=e) / counts for name, e in errors.items()}
    return values, counts, means


def write_csv(path: str | os.PathLike, lengths: np.ndarray, counts: np.ndarray, means: dict[str, np.ndarray]) -> None:
    """One row per gap length: ``gap_length, n_gaps, <filler>_mm ...``."""
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["gap_length", "n_gaps"] + [f"{name}_mm" for name in means])
        for row, (length, count) in enumerate(zip(lengths, counts)):
            writer.writerow([int(length), int(count)] + [f"{means[name][row] * 1000:.4f}" for name in means])

