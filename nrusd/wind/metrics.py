"""Figures of merit for the wind path, shared by the tests and tools/bench_wind.py."""
from __future__ import annotations

import numpy as np
import scipy.signal

from nrusd.errors import ParameterError, require


def mean_wind_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-marker speed ratio and direction error of the time-mean wind.

    Parameters
    ----------
    estimate, truth : (F, M, 3) float
        Wind in m/s over the frames to compare (NaN in ``estimate`` ignored;
        a marker with no estimate in these frames gets NaN figures).

    Returns
    -------
    speed_ratio : (M,) float64, ``|mean estimate| / |mean truth|``.
    angle : (M,) float64, degrees between the two mean vectors.
    """
    is_estimated = np.isfinite(estimate).all(axis=-1)
    counts = is_estimated.sum(axis=0)[:, None]
    total = np.where(is_estimated[..., None], estimate, 0.0).sum(axis=0)
    mean_estimate = np.divide(total, counts, out=np.full(total.shape, np.nan), where=counts > 0)
    mean_truth = truth.mean(axis=0)
    norm_estimate = np.linalg.norm(mean_estimate, axis=1)
    norm_truth = np.linalg.norm(mean_truth, axis=1)
    cosine = np.sum(mean_estimate * mean_truth, axis=1) / np.maximum(norm_estimate * norm_truth, 1e-12)
    return norm_estimate / np.maximum(norm_truth, 1e-12), np.degrees(np.arccos(np.clip(cosine, -1, 1)))


def gust_correlation(estimate: np.ndarray, truth: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(M,) correlation in time of the wind component along ``direction``, per marker, over its estimated frames.

    ``estimate, truth`` are (F, M, 3) m/s; a marker with fewer than 3 estimates gets NaN.
    """
    along_estimate, along_truth = estimate @ direction, truth @ direction
    correlation = np.full(estimate.shape[1], np.nan)
    for marker in range(estimate.shape[1]):
        known = np.isfinite(along_estimate[:, marker])
        if known.sum() >= 3:
            correlation[marker] = np.corrcoef(along_estimate[known, marker], along_truth[known, marker])[0, 1]
    return correlation


def sway_amplitude(positions: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """(M,) RMS distance in metres of each point from its rest position over the frames given (NaN ignored)."""
    return np.sqrt(np.nanmean(np.sum((positions - rest[None]) ** 2, axis=-1), axis=0))


def spectrum_slope(series: np.ndarray, rate: float, band: tuple[float, float], nperseg: int = 1024) -> float:
    """Least-squares slope of log PSD against log frequency over ``band`` (Hz), Welch periodogram.

    Parameters
    ----------
    series : (T,) or (T, S) float
        Samples in time (several series are averaged in the spectrum).
    """
    series = np.asarray(series, dtype=np.float64)
    require(len(series) >= 16, ParameterError, f"need at least 16 samples for a spectrum, got {len(series)}")
    frequency, power = scipy.signal.welch(series, fs=rate, nperseg=min(nperseg, len(series)), axis=0)
    if power.ndim > 1:
        power = power.reshape(len(frequency), -1).mean(axis=1)
    keep = (frequency >= band[0]) & (frequency <= band[1]) & (power > 0)
    require(int(keep.sum()) >= 3, ParameterError, f"band {band} Hz holds fewer than 3 spectral lines")
    return float(np.polyfit(np.log(frequency[keep]), np.log(power[keep]), 1)[0])


__all__ = ["gust_correlation", "mean_wind_errors", "spectrum_slope", "sway_amplitude"]
