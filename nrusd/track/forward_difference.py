"""Forward-differencing prediction of the next marker location (dissertation 3.4.1, eq. 3.1-3.2).

The printed eq. 3.1-3.2 carry typos (DESIGN.md); the prediction implemented
here is the corrected one: order ``s`` uses the ``s`` previous samples,

    D_j^i = sum_{w=1..s} (-1)^(w+1) C(s, w) m_j^(i-w),

i.e. it extrapolates the unique polynomial of degree ``s - 1`` through the
last ``s`` samples: order 1 holds the last position, order 2 keeps the last
velocity, order 3 keeps the last acceleration.
"""
from __future__ import annotations

import numpy as np
from scipy.special import comb

from nrusd.errors import ParameterError, require

MAX_ORDER = 3  # 3.4.1: orders 1..3 are the useful ones; higher orders amplify jitter


def forward_difference_weights(order: int) -> np.ndarray:
    """Weights of the previous samples in the order-``s`` prediction (corrected eq. 3.1-3.2).

    Parameters
    ----------
    order : int
        Differencing order ``s``, 1 to :data:`MAX_ORDER`.

    Returns
    -------
    (s,) float64
        ``weights[w - 1]`` multiplies ``m^(i - w)``; the weights sum to 1.

    Examples
    --------
    >>> forward_difference_weights(3)
    array([ 3., -3.,  1.])
    """
    require(1 <= order <= MAX_ORDER, ParameterError, f"order must be 1..{MAX_ORDER}, got {order}")
    w = np.arange(1, order + 1)
    return (-1.0) ** (w + 1) * comb(order, w)


def weight_table(max_order: int) -> np.ndarray:
    """(max_order + 1, max_order) weights; row ``k`` is the order-``k`` prediction, row 0 all zero."""
    table = np.zeros((max_order + 1, max_order))
    for order in range(1, max_order + 1):
        table[order, :order] = forward_difference_weights(order)
    return table


def predict_positions(history: np.ndarray, orders: np.ndarray, table: np.ndarray | None = None) -> np.ndarray:
    """Predict every trace's location in the next frame from its recent samples (eq. 3.1-3.2).

    Parameters
    ----------
    history : (S, M, 3) float64
        ``history[w - 1, j]`` is trace ``j``'s location ``w`` frames ago, metres.
        Entries beyond a trace's order are ignored (may be NaN).
    orders : (M,) int
        Order used per trace, 0..S; a trace with order 0 predicts NaN (no history).
    table : (S + 1, S) float64, optional
        Precomputed :func:`weight_table` (speeds up per-frame calls).

    Returns
    -------
    (M, 3) float64
        Predicted positions ``D_j^i``; NaN where ``orders == 0``.
    """
    n_history = history.shape[0]
    if table is None:
        table = weight_table(n_history)
    if bool((orders == n_history).all()):  # the usual frame: every trace at full order
        return np.tensordot(table[n_history], history, axes=1)
    weights = table[orders]  # (M, S)
    if np.isfinite(history).all():  # the tracker's history always is: one contraction
        predicted = np.einsum("ms,smk->mk", weights, history)
    else:
        # zero-weighted slots may hold NaN (no sample that far back); keep them out of the sum
        predicted = np.where((weights != 0.0).T[:, :, None], history, 0.0)
        predicted = (predicted * weights.T[:, :, None]).sum(axis=0)
    predicted[orders == 0] = np.nan
    return predicted


def predict_series(positions: np.ndarray, order: int) -> np.ndarray:
    """Order-``s`` prediction of every frame of a gap-free series from its ``s`` predecessors.

    Parameters
    ----------
    positions : (F, ..., 3) float64
        Samples in metres, time first.
    order : int
        Differencing order ``s``.

    Returns
    -------
    (F, ..., 3) float64
        ``out[i]`` predicts ``positions[i]`` from ``positions[i - s:i]``; the first ``s`` frames are NaN.
    """
    weights = forward_difference_weights(order)
    out = np.full_like(np.asarray(positions, dtype=np.float64), np.nan)
    n_frames = len(positions)
    if n_frames > order:
        out[order:] = sum(weights[w - 1] * positions[order - w : n_frames - w] for w in range(1, order + 1))
    return out
