"""Tree branch motion repair (dissertation 2.5): spikes, small gaps, large gaps.

* 2.5.1 -- popping artifacts are found by filtering and replaced
  by a cubic Bezier curve whose control points keep position and velocity at
  both ends (``Provenance.SPIKE_REPLACED``).
* 2.5.2 -- gaps of 100 frames or less are filled from the two nearest
  neighbours with data: the missing marker follows their motion, with its
  offset to them interpolated linearly from one end of the gap to the other
  (``Provenance.NEIGHBOUR``).
* 2.5.3 -- a marker missing more than 40 % of its trace is predicted from its
  nearest topological neighbour on the skeleton by support vector regression
  trained on the frames where both have data at low wind (scikit-learn
  ``SVR``; ``Provenance.REGRESSION``). The dissertation sorts both training
  series by displacement to avoid phase differences; that is
  ``sort_by_displacement=True`` (the default); ``False`` trains on time-aligned
  3D displacements instead. The kernel is linear by default: an RBF kernel
  saturates outside its training range, and high-wind displacements lie
  outside the low-wind range the model is trained on.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import median_filter

from nrusd.capture.model import LabeledTraces, Provenance
from nrusd.errors import ParameterError, require
from nrusd.repair.gaps import find_gaps


@dataclass(frozen=True)
class TreeRepairParams:
    """Parameters of tree motion repair (2.5)."""

    spike_window: int = field(default=9, metadata={"help": "Hampel filter window, frames"})  # 2.5.1
    spike_threshold: float = field(default=8.0, metadata={"help": "spike if the filter residual exceeds this many robust standard deviations"})  # 2.5.1
    max_spike_frames: int = field(default=4, metadata={"help": "longest run of frames treated as one spike"})  # 2.5.1: sporadic pops
    small_gap_frames: int = field(default=100, metadata={"help": "gaps of at most this many frames are small"})  # 2.5.2
    n_neighbours: int = field(default=2, metadata={"help": "neighbours that drive a small-gap fill"})  # 2.5.2: two nearest
    large_gap_share: float = field(default=0.4, metadata={"help": "a trace missing more than this share has a large gap"})  # 2.5.3: 40 %
    sort_by_displacement: bool = field(default=True, metadata={"help": "train the SVR on displacement-sorted series"})  # 2.5.3
    svr_kernel: str = field(default="linear", metadata={"help": "SVR kernel: linear (extrapolates) or rbf"})  # see module doc
    svr_c: float = field(default=1.0, metadata={"help": "SVR regularization C"})  # sklearn SVR, scaled targets
    svr_epsilon: float = field(default=0.01, metadata={"help": "SVR epsilon tube, in standardized units"})
    max_training_samples: int = field(default=1500, metadata={"help": "subsample the SVR training set to this size"})  # SVR is O(n^2)

    def __post_init__(self) -> None:
        require(self.spike_window >= 3 and self.spike_window % 2 == 1, ParameterError,
                f"spike_window must be an odd number >= 3, got {self.spike_window}")
        require(self.spike_threshold > 0, ParameterError, f"spike_threshold must be > 0, got {self.spike_threshold}")
        require(self.max_spike_frames >= 1, ParameterError, f"max_spike_frames must be >= 1, got {self.max_spike_frames}")
        require(self.small_gap_frames >= 1, ParameterError, f"small_gap_frames must be >= 1, got {self.small_gap_frames}")
        require(self.n_neighbours >= 1, ParameterError, f"n_neighbours must be >= 1, got {self.n_neighbours}")
        require(0 < self.large_gap_share < 1, ParameterError,
                f"large_gap_share must be in (0, 1), got {self.large_gap_share}")
        require(self.svr_kernel in ("linear", "rbf", "poly"), ParameterError,
                f"svr_kernel must be linear, rbf or poly, got {self.svr_kernel!r}")
        require(self.svr_c > 0 and self.svr_epsilon >= 0, ParameterError, "svr_c must be > 0 and svr_epsilon >= 0")
        require(self.max_training_samples >= 10, ParameterError, "max_training_samples must be >= 10")


MIN_JITTER = 1e-5  # m: below the precision of any optical capture system; avoids dividing by zero


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of every run of True in a 1-D bool array."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(edges == 1)[0].tolist(), np.nonzero(edges == -1)[0].tolist()))


def detect_spikes(traces: LabeledTraces, params: TreeRepairParams = TreeRepairParams()) -> np.ndarray:
    """(F, M) bool: measured samples that pop away from their trace (2.5.1).

    Candidates: a Hampel filter (moving median and moving median absolute
    deviation of ``spike_window`` samples) on the second difference of each
    coordinate, where smooth sway leaves little and a pop of height P leaves
    (P, -2P, P). A sample is confirmed when it lies further than
    ``spike_threshold`` jitter standard deviations from the Bezier bridge over
    its candidate run, so the pop's neighbours are kept. Runs longer than
    ``max_spike_frames`` are motion, not pops.
    """
    spikes = np.zeros(traces.present.shape, dtype=bool)
    measured = traces.provenance == Provenance.MEASURED
    window = (params.spike_window, 1)
    for column in range(traces.n_markers):
        frames = np.nonzero(measured[:, column])[0]
        if len(frames) < params.spike_window + 2:
            continue
        samples = traces.positions[frames, column]
        curvature = np.diff(samples, n=2, axis=0)
        # robust std of the jitter: white noise has second differences of variance 6 sigma^2
        jitter = np.maximum(1.4826 * np.median(np.abs(curvature), axis=0) / np.sqrt(6), MIN_JITTER)
        residual = np.abs(curvature - median_filter(curvature, size=window, mode="nearest"))
        scale = np.maximum(1.4826 * median_filter(residual, size=window, mode="nearest"), jitter * np.sqrt(6))
        candidate = np.zeros(len(frames), dtype=bool)
        candidate[1:-1] = (residual > params.spike_threshold * scale).any(axis=1)
        for start, stop in _runs(candidate):
            if stop - start > params.max_spike_frames + 2 or start == 0 or stop == len(frames):
                continue
            before, after = start - 1, stop
            bridge = _bezier_bridge(samples[before], samples[after],
                                    samples[before] - samples[max(before - 1, 0)],
                                    samples[min(after + 1, len(frames) - 1)] - samples[after], stop - start)
            off = (np.abs(samples[start:stop] - bridge) > params.spike_threshold * jitter).any(axis=1)
            spikes[frames[start:stop][off], column] = True
    return spikes


def _bezier_bridge(before: np.ndarray, after: np.ndarray, v_before: np.ndarray, v_after: np.ndarray,
                   n_inner: int) -> np.ndarray:
    """(n_inner, 3) points of the cubic Bezier from ``before`` to ``after`` (frames 0 and n_inner + 1).

    Control points P1 = P0 + v0 h / 3 and P2 = P3 - v3 h / 3 keep the velocities
    ``v_before``, ``v_after`` (per frame) at both ends.
    """
    span = n_inner + 1
    p0, p3 = before, after
    p1, p2 = p0 + v_before * span / 3, p3 - v_after * span / 3
    s = (np.arange(1, n_inner + 1) / span)[:, None]
    return (1 - s) ** 3 * p0 + 3 * (1 - s) ** 2 * s * p1 + 3 * (1 - s) * s ** 2 * p2 + s ** 3 * p3


def _end_velocity(positions: np.ndarray, frame: int, step: int) -> np.ndarray:
    """Per-frame velocity at ``frame`` from the sample one ``step`` further out, zero if none."""
    other = frame - step
    if 0 <= other < len(positions) and not np.isnan(positions[other, 0]):
        return (positions[frame] - positions[other]) * step
    return np.zeros(3)


def replace_spikes(traces: LabeledTraces, spikes: np.ndarray) -> LabeledTraces:
    """Replace each run of spike samples by a cubic Bezier bridge (2.5.1).

    A run at either end of a trace, or next to a gap, is removed (it becomes a
    gap for the gap fillers), since a bridge needs data on both sides.
    """
    positions = traces.positions.copy()
    provenance = traces.provenance.copy()
    positions[spikes] = np.nan
    for column in range(traces.n_markers):
        for start, stop in _runs(spikes[:, column]):
            before, after = start - 1, stop
            if before < 0 or after >= traces.n_frames or np.isnan(positions[[before, after], column, 0]).any():
                provenance[start:stop, column] = Provenance.MISSING
                continue
            track = positions[:, column]
            positions[start:stop, column] = _bezier_bridge(
                track[before], track[after], _end_velocity(track, before, 1), _end_velocity(track, after, -1),
                stop - start,
            )
            provenance[start:stop, column] = Provenance.SPIKE_REPLACED
    return traces.replace(positions=positions, provenance=provenance)


def _rest_positions(traces: LabeledTraces) -> np.ndarray:
    """(M, 3) time average of each trace (the representative position of 2.4.1)."""
    with np.errstate(invalid="ignore"):
        return np.nanmean(traces.positions, axis=0)


def fill_small_gaps(traces: LabeledTraces, params: TreeRepairParams = TreeRepairParams(),
                    rest_positions: np.ndarray | None = None) -> LabeledTraces:
    """Fill gaps of at most ``small_gap_frames`` from the nearest neighbours' motion (2.5.2).

    For a gap of marker i over frames a..b, each neighbour n with data over
    a - 1..b + 1 gives ``m_n(t) + (1 - u) d(a - 1) + u d(b + 1)``, where
    ``d = m_i - m_n`` and u runs linearly from 0 to 1 across the gap; the
    neighbours are weighted by inverse rest distance. A gap at a trace end
    holds the offset of its one known end. Without a usable neighbour the gap
    is interpolated linearly (``Provenance.LINEAR``).
    """
    rest = _rest_positions(traces) if rest_positions is None else np.asarray(rest_positions, dtype=np.float64)
    positions = traces.positions.copy()
    provenance = traces.provenance.copy()
    present = traces.present
    for gap in find_gaps(present):
        if gap.length > params.small_gap_frames or gap.length == traces.n_frames:
            continue
        before, after = gap.start - 1, gap.stop
        ends = [frame for frame in (before, after) if 0 <= frame < traces.n_frames]
        span = slice(max(before, 0), min(after, traces.n_frames - 1) + 1)
        candidates = [
            n for n in np.argsort(np.linalg.norm(rest - rest[gap.column], axis=1))
            if n != gap.column and present[span, n].all()
        ][: params.n_neighbours]
        u = (np.arange(gap.start, gap.stop) - before) / (after - before)
        if len(ends) == 1:
            u = np.zeros_like(u) if ends[0] == before else np.ones_like(u)
        if candidates:
            weights = 1.0 / np.maximum(np.linalg.norm(rest[candidates] - rest[gap.column], axis=1), 1e-6)
            estimate = np.zeros((gap.length, 3))
            for n, weight in zip(candidates, weights, strict=True):
                offset_before = positions[before, gap.column] - positions[before, n] if before >= 0 else 0
                offset_after = positions[after, gap.column] - positions[after, n] if after < traces.n_frames else 0
                if len(ends) == 1:
                    offset_before = offset_after = offset_before if ends[0] == before else offset_after
                estimate += weight * (positions[gap.start:gap.stop, n] + (1 - u[:, None]) * offset_before
                                      + u[:, None] * offset_after)
            positions[gap.start:gap.stop, gap.column] = estimate / weights.sum()
            provenance[gap.start:gap.stop, gap.column] = Provenance.NEIGHBOUR
        elif len(ends) == 2:
            a, b = positions[before, gap.column], positions[after, gap.column]
            positions[gap.start:gap.stop, gap.column] = (1 - u[:, None]) * a + u[:, None] * b
            provenance[gap.start:gap.stop, gap.column] = Provenance.LINEAR
    return traces.replace(positions=positions, provenance=provenance)


def topological_neighbour(parent: np.ndarray, marker: int, usable: np.ndarray) -> int | None:
    """The nearest marker to ``marker`` on the skeleton (fewest edges) that is ``usable``.

    ``parent (M,)`` is the skeleton's parent of each marker (-1 at the root);
    ties go towards the branch base, where 2.5.3 finds the good data.
    """
    adjacency: list[list[int]] = [[] for _ in range(len(parent))]
    for child, par in enumerate(parent):
        if par >= 0:
            adjacency[par].append(child)
            adjacency[child].append(par)
    seen, frontier = {marker}, [marker]
    while frontier:
        # parent first at each ring: towards the base
        next_frontier = []
        for node in frontier:
            ring = sorted(adjacency[node], key=lambda n: n != parent[node])
            for n in ring:
                if n not in seen:
                    seen.add(n)
                    next_frontier.append(n)
        for n in next_frontier:
            if usable[n]:
                return n
        frontier = next_frontier
    return None


def _fit_svr(inputs: np.ndarray, targets: np.ndarray, params: TreeRepairParams):
    """One standardized SVR per target column; returns a predict function (K, D) -> (K, T)."""
    from sklearn.svm import SVR

    mean_in, scale_in = inputs.mean(0), inputs.std(0) + 1e-9
    mean_out, scale_out = targets.mean(0), targets.std(0) + 1e-9
    models = [
        SVR(kernel=params.svr_kernel, C=params.svr_c, epsilon=params.svr_epsilon, gamma="scale").fit(
            (inputs - mean_in) / scale_in, (targets[:, k] - mean_out[k]) / scale_out[k])
        for k in range(targets.shape[1])
    ]
    return lambda x: np.stack([m.predict((x - mean_in) / scale_in) for m in models], axis=1) * scale_out + mean_out


def fill_large_gaps(traces: LabeledTraces, parent: np.ndarray, training_frames: np.ndarray,
                    params: TreeRepairParams = TreeRepairParams()) -> LabeledTraces:
    """Predict markers missing more than ``large_gap_share`` of their trace by SVR (2.5.3).

    Parameters
    ----------
    traces : LabeledTraces
    parent : (M,) int
        Skeleton parent of each trace column (from the MST of 2.4.1), -1 at the root.
    training_frames : (F,) bool
        Frames to learn from (the low-wind phase, where all markers have data).

    For marker b and its nearest topological neighbour a with data, the model
    maps a's displacement from its training mean to b's. With
    ``sort_by_displacement`` each axis is learned separately from the two
    series sorted in ascending order (2.5.3); otherwise from time-aligned 3D
    displacements. Frames where a has no data stay gaps.
    """
    parent = np.asarray(parent, dtype=np.int64)
    training_frames = np.asarray(training_frames, dtype=bool)
    require(parent.shape == (traces.n_markers,), ParameterError,
            f"parent must have one entry per trace ({traces.n_markers}), got {parent.shape}")
    require(training_frames.shape == (traces.n_frames,), ParameterError,
            f"training_frames must have one entry per frame ({traces.n_frames})")
    positions = traces.positions.copy()
    provenance = traces.provenance.copy()
    present = traces.present
    rng = np.random.default_rng(0)
    missing_share = 1 - present.mean(axis=0)
    for b in np.nonzero(missing_share > params.large_gap_share)[0]:
        to_fill = ~present[:, b]
        usable = np.array([
            (present[:, a] & present[:, b] & training_frames).sum() >= 10 and (present[:, a] & to_fill).any()
            for a in range(traces.n_markers)
        ])
        usable[b] = False
        a = topological_neighbour(parent, int(b), usable)
        if a is None:
            continue
        train = np.nonzero(present[:, a] & present[:, b] & training_frames)[0]
        if len(train) > params.max_training_samples:
            train = np.sort(rng.choice(train, params.max_training_samples, replace=False))
        origin_a, origin_b = positions[train, a].mean(0), positions[train, b].mean(0)
        x, y = positions[train, a] - origin_a, positions[train, b] - origin_b
        targets = np.nonzero(to_fill & present[:, a])[0]
        query = positions[targets, a] - origin_a
        if params.sort_by_displacement:
            predicted = np.stack([
                _fit_svr(np.sort(x[:, k])[:, None], np.sort(y[:, k])[:, None], params)(query[:, k:k + 1])[:, 0]
                for k in range(3)
            ], axis=1)
        else:
            predicted = _fit_svr(x, y, params)(query)
        positions[targets, b] = origin_b + predicted
        provenance[targets, b] = Provenance.REGRESSION
    return traces.replace(positions=positions, provenance=provenance)


@dataclass(frozen=True)
class TreeRepairReport:
    """What :func:`repair_tree_motion` changed, sample counts by step."""

    n_spikes: int
    n_small_gap_samples: int
    n_regression_samples: int
    n_still_missing: int


def repair_tree_motion(traces: LabeledTraces, parent: np.ndarray, training_frames: np.ndarray,
                       params: TreeRepairParams = TreeRepairParams()) -> tuple[LabeledTraces, TreeRepairReport]:
    """The 2.5 chain: spikes (2.5.1), large gaps by regression (2.5.3), then small gaps (2.5.2).

    Large gaps go first so that a trace that is mostly missing is rebuilt from
    its skeleton neighbour, not stitched from many short neighbour fills.
    """
    spikes = detect_spikes(traces, params)
    repaired = replace_spikes(traces, spikes)
    repaired = fill_large_gaps(repaired, parent, training_frames, params)
    repaired = fill_small_gaps(repaired, params)
    codes = repaired.provenance
    report = TreeRepairReport(
        n_spikes=int(spikes.sum()),
        n_small_gap_samples=int(np.isin(codes, [Provenance.NEIGHBOUR, Provenance.LINEAR]).sum()),
        n_regression_samples=int((codes == Provenance.REGRESSION).sum()),
        n_still_missing=int((codes == Provenance.MISSING).sum()),
    )
    return repaired, report
