"""Traces against ground truth (issue 3, Evaluation): labeling accuracy, swaps left, stretching, gap error.

The truth is a complete (or nearly complete) set of labeled traces of the
same session -- from a synthetic rig or a labeled capture. Output traces
carry their own ids, so each output trace is first mapped to the true marker
its measured samples lie on most often.
"""
from __future__ import annotations

import numpy as np

from nrusd.capture.model import LabeledTraces, Provenance
from nrusd.errors import CaptureContentError, ParameterError, require
from nrusd.repair.gaps import find_gaps
from nrusd.repair.stretch import check_alpha, stretch_ratios
from nrusd.rope.structure import RopeStructure
from nrusd.track.tracker import CAPTURED_CODES

GAP_BANDS = ((1, 5), (5, 10), (10, 20), (20, 50), (50, 100), (100, None))


def nearest_true_markers(traces: LabeledTraces, truth: LabeledTraces, tolerance: float) -> np.ndarray:
    """(F, M) int64: for each captured sample, the true marker within ``tolerance`` metres nearest to it, else -1."""
    identity = np.full((traces.n_frames, traces.n_markers), -1, dtype=np.int64)
    captured = np.isin(traces.provenance, CAPTURED_CODES)
    chunk = max(1, 4_000_000 // max(traces.n_markers * truth.n_markers, 1))
    for lo in range(0, traces.n_frames, chunk):
        out, true = traces.positions[lo : lo + chunk], truth.positions[lo : lo + chunk]
        distance = np.linalg.norm(out[:, :, None] - true[:, None], axis=-1)
        distance = np.nan_to_num(distance, nan=np.inf)
        nearest = np.argmin(distance, axis=2)
        close = np.take_along_axis(distance, nearest[..., None], axis=2)[..., 0] <= tolerance
        identity[lo : lo + chunk] = np.where(close & captured[lo : lo + chunk], nearest, -1)
    return identity


def map_traces(identity: np.ndarray, n_true: int) -> np.ndarray:
    """(M,) int64: the true marker each trace's captured samples lie on most often (-1 if none)."""
    mapping = np.full(identity.shape[1], -1, dtype=np.int64)
    for column in range(identity.shape[1]):
        labels = identity[:, column]
        labels = labels[labels >= 0]
        if len(labels):
            mapping[column] = int(np.argmax(np.bincount(labels, minlength=n_true)))
    return mapping


def count_label_changes(identity: np.ndarray) -> int:
    """Times a trace's captured samples move from one true marker to another (ghost samples skipped)."""
    changes = 0
    for column in range(identity.shape[1]):
        labels = identity[:, column]
        labels = labels[labels >= 0]
        changes += int(np.count_nonzero(np.diff(labels)))
    return changes


def gap_error_by_length(traces: LabeledTraces, truth: LabeledTraces, mapping: np.ndarray) -> dict[str, dict]:
    """Error of synthesized samples against the mapped true marker, by the length of the filled run.

    Returns ``{"5-9": {"n_gaps", "n_samples", "mean_error_mm", "max_error_mm"}, ...}`` for the bands that occur.
    """
    synthesized = np.isin(traces.provenance, list(Provenance.synthesized() - {Provenance.RECOVERED_UNUSED}))
    collected: dict[tuple, list] = {band: [] for band in GAP_BANDS}
    mapped = np.nonzero(mapping >= 0)[0]
    for run in find_gaps(~synthesized[:, mapped]):  # runs of synthesized samples, mapped trace by trace
        column, start, stop = mapped[run.column], run.start, run.stop
        error = np.linalg.norm(traces.positions[start:stop, column] - truth.positions[start:stop, mapping[column]], axis=-1)
        error = error[np.isfinite(error)]
        if not len(error):
            continue
        band = next(b for b in GAP_BANDS if run.length >= b[0] and (b[1] is None or run.length < b[1]))
        collected[band].append(error)
    result = {}
    for (lo, hi), errors in collected.items():
        if errors:
            values = np.concatenate(errors)
            result[f"{lo}-{hi - 1}" if hi else f"{lo}+"] = {
                "n_gaps": len(errors), "n_samples": int(len(values)),
                "mean_error_mm": float(values.mean() * 1000), "max_error_mm": float(values.max() * 1000),
            }
    return result


def stretch_statistics(traces: LabeledTraces, truth: LabeledTraces, structure: RopeStructure,
                       mapping: np.ndarray, alpha: float) -> dict:
    """Eq. 3.4 on the output's rope segments, and where the truth's matching segment is not stretched."""
    pairs, rest = structure.segments()
    ratios = stretch_ratios(traces.positions, structure)
    true_pairs = mapping[pairs]
    usable = (true_pairs >= 0).all(axis=1)
    true_lengths = np.full_like(ratios, np.nan)
    if usable.any():
        tp = true_pairs[usable]
        true_lengths[:, usable] = np.linalg.norm(truth.positions[:, tp[:, 0]] - truth.positions[:, tp[:, 1]], axis=-1)
    stretched = np.nan_to_num(ratios, nan=0.0) > 1 + alpha
    truth_stretched = np.nan_to_num(true_lengths / rest, nan=0.0) > 1 + alpha
    present = np.isfinite(ratios)
    n_present = int(present.sum())
    return {
        "alpha": alpha,
        "n_segment_frames": n_present,
        "stretched_share": float(stretched.sum() / max(n_present, 1)),
        "stretched_where_truth_is_not": int((stretched & ~truth_stretched).sum()),
        "max_ratio": float(np.nanmax(ratios)) if n_present else float("nan"),
        "mean_ratio": float(np.nanmean(ratios)) if n_present else float("nan"),
    }


def evaluate_traces(
    traces: LabeledTraces,
    truth: LabeledTraces,
    structure: RopeStructure | None = None,
    *,
    tolerance: float = 0.01,
    alpha: float = 0.12,
) -> dict:
    """Score output traces against the truth of the same session.

    Parameters
    ----------
    traces : LabeledTraces
        Output of tracking and/or repair, ``(F, M, 3)``.
    truth : LabeledTraces
        True marker paths ``(F, T, 3)`` over the same frames.
    structure : RopeStructure, optional
        The output's ropes (over ``traces`` columns), for stretch statistics.
    tolerance : float
        Metres: a captured sample farther than this from every true marker is a ghost.
    alpha : float
        Eq. 3.4 stretch tolerance.

    Returns
    -------
    dict
        ``labeling_accuracy`` -- share of captured samples (measured, swapped,
        recovered-unused) that lie on the true marker their trace is mapped
        to (each trace maps to the true marker its captured samples are
        nearest to most often); ``coverage`` -- share of true samples that
        some trace captured correctly; ``swaps_left`` -- times a trace's
        captured samples move from one true marker to another;
        ``n_traces``, ``n_unmapped_traces``, ``n_fragmented_markers`` (true
        markers with more than one trace); ``stretch`` (with a structure) and
        ``gap_error`` by filled-run length.
    """
    require(traces.n_frames == truth.n_frames, CaptureContentError,
            f"the traces have {traces.n_frames} frames but the truth {truth.n_frames}")
    require(np.isfinite(tolerance) and tolerance > 0, ParameterError, f"tolerance must be > 0 metres, got {tolerance!r}")
    check_alpha(alpha)
    identity = nearest_true_markers(traces, truth, tolerance)
    mapping = map_traces(identity, truth.n_markers)
    captured = np.isin(traces.provenance, CAPTURED_CODES)
    correct = captured & (identity == mapping[None, :]) & (mapping[None, :] >= 0)
    n_captured = int(captured.sum())
    true_present = ~np.isnan(truth.positions[..., 0])
    covered = np.zeros_like(true_present)
    frame_index, column_index = np.nonzero(correct)
    covered[frame_index, mapping[column_index]] = True
    mapped = mapping[mapping >= 0]
    result = {
        "n_frames": traces.n_frames,
        "n_traces": traces.n_markers,
        "n_true_markers": truth.n_markers,
        "n_captured_samples": n_captured,
        "labeling_accuracy": float(correct.sum() / n_captured) if n_captured else float("nan"),
        "coverage": float((covered & true_present).sum() / max(int(true_present.sum()), 1)),
        "swaps_left": count_label_changes(identity),
        "n_unmapped_traces": int((mapping < 0).sum()),
        "n_fragmented_markers": int((np.bincount(mapped, minlength=truth.n_markers) > 1).sum()),
        "gap_error": gap_error_by_length(traces, truth, mapping),
    }
    if structure is not None:
        result["stretch"] = stretch_statistics(traces, truth, structure, mapping, alpha)
    return result
