"""Gap repair (3.4.3): linear interpolation of small gaps, neighbour-based filling of large ones.

A gap is a run of frames in which a trace has no sample. Gaps shorter than
``small_gap`` (5) frames are interpolated linearly. Longer gaps are filled
from neighbouring markers on the same rope, in one of two ways:

``method="midpoint"``
    The dissertation's recursive midpoint displacement (eq. 3.5-3.8): the
    marker at the middle frame ``c`` of gap ``[k, k + n]`` is placed at the
    averaged end-frame distance ``l^c`` (eq. 3.5) from an adjacent marker
    ``m_j``, in a direction blending the way to the preliminary midpoint
    (eq. 3.6) and the direction between two nearby markers (eq. 3.7); the two
    halves are filled recursively until a sub-gap is shorter than
    ``small_gap``, then linearly.
``method="constrained"`` (default)
    3.6 names what the midpoint scheme lacks -- "consideration of other
    factors, such as velocity or acceleration, might improve gap-filling
    results" -- and 3.5 that the error depends on the phase of the motion.
    Several estimates of the whole gap are made: (a) the eq. 3.5-3.8 idea at
    every frame: the marker on the circle where spheres of the interpolated
    end-frame distances (eq. 3.5) around two neighbours meet, at the angle
    the end-frame offsets give when carried through the gap by the
    neighbours' own rotation (parallel transport, a per-frame eq. 3.7
    direction); (b) the recursive midpoint displacement above; (c) the
    marker's own cubic spline (velocity continuity), plain and corrected by
    its neighbours' spline residuals over the same frames; (d) the rope's
    joint motion (principal components, :func:`pca_fill`); (e) the three
    nearest markers as a local rigid body (Kabsch). Which to trust is
    measured on the data: the same frames are held back in the nearest
    neighbouring traces, and same-length stretches nearby in the trace
    itself, every estimate fills those probe gaps, and the estimates are
    blended by the inverse 4th power of their mean probe error. Filled
    samples are then kept within the stretch limit of eq. 3.4.

Gap sessions are handled in the dissertation's order: shorter gaps first,
among equal lengths traces with a smaller range of motion first; a filled gap
serves as a neighbour for the gaps after it. Gaps at the start or end of a
trace (and so at rope ends in time) are extrapolated by holding the offset to
the neighbours (or, with no neighbour, the last position) and get
``Provenance.EXTRAPOLATED``. Markers at the ends of a rope use the next two
markers inward as neighbours.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from threadpoolctl import threadpool_limits

from nrusd.capture.model import LabeledTraces, Provenance
from nrusd.errors import ParameterError, require
from nrusd.repair.stretch import check_alpha, segments_of_traces
from nrusd.rope.structure import RopeStructure

METHODS = ("constrained", "midpoint")


@dataclass(frozen=True)
class GapParams:
    """Parameters of gap repair (3.4.3)."""

    small_gap: int = field(default=5, metadata={"help": "gaps shorter than this many frames are linearly interpolated (3.4.3)"})  # 3.4.3: "less than five continuous missing frames"
    alpha: float = field(default=1.0, metadata={"help": "eq. 3.7 weight of the direction from m_j to the preliminary m_i"})  # eq. 3.7, weight not given in the text
    beta: float = field(default=1.0, metadata={"help": "eq. 3.7 weight of the direction between two nearby markers"})  # eq. 3.7, weight not given in the text
    method: str = field(default="constrained", metadata={"help": "large gaps: 'constrained' (probe-weighted estimates, 3.6) or 'midpoint' (eq. 3.5-3.8 as printed)"})
    context: int = field(default=2, metadata={"help": "known frames on each side of a large gap that set its velocity continuity (3.6)"})  # 3.6: velocity continuity; short so fast swings do not leak in
    n_probes: int = field(default=8, metadata={"help": "probe gaps that weigh the estimates of a large gap (0: neighbour estimate only)"})  # more probes choose better, each costs one more set of estimates
    max_stretch: float = field(default=0.12, metadata={"help": "filled samples never stretch a segment beyond (1 + this) x rest length (eq. 3.4 alpha)"})  # eq. 3.4, [0.1, 0.15]
    extrapolate: bool = field(default=True, metadata={"help": "also fill gaps at the start and end of a trace"})  # 3.4.3 "rope ends handled too"

    def __post_init__(self) -> None:
        require(isinstance(self.small_gap, int) and self.small_gap >= 1, ParameterError,
                f"small_gap must be a whole number of frames >= 1, got {self.small_gap!r}")
        for name in ("alpha", "beta"):
            value = getattr(self, name)
            require(np.isfinite(value) and value >= 0, ParameterError, f"{name} must be a weight >= 0, got {value!r}")
        check_alpha(self.max_stretch, "max_stretch")
        require(self.alpha + self.beta > 0, ParameterError, "alpha and beta cannot both be 0 (eq. 3.7)")
        require(isinstance(self.context, int) and self.context >= 1, ParameterError,
                f"context must be a whole number of frames >= 1, got {self.context!r}")
        require(isinstance(self.n_probes, int) and 0 <= self.n_probes <= 8, ParameterError,
                f"n_probes must be a whole number in 0..8, got {self.n_probes!r}")
        require(self.method in METHODS, ParameterError, f"method must be one of {', '.join(METHODS)}, got {self.method!r}")


@dataclass(frozen=True)
class Gap:
    """Frames ``start`` to ``stop - 1`` of trace column ``column`` are missing."""

    column: int
    start: int
    stop: int

    @property
    def length(self) -> int:
        return self.stop - self.start


def find_gaps(present: np.ndarray) -> list[Gap]:
    """All runs of missing samples.

    Parameters
    ----------
    present : (F, M) bool
        Whether each trace has a sample at each frame.

    Returns
    -------
    list of Gap, column by column, in time order; a trace missing in every frame is one gap.
    """
    gaps = []
    for column in range(present.shape[1]):
        missing = np.concatenate([[False], ~present[:, column], [False]]).astype(np.int8)
        edges = np.diff(missing)
        for start, stop in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]):
            gaps.append(Gap(column, int(start), int(stop)))
    return gaps


def midpoint_estimate(
    m_i_start: np.ndarray,
    m_i_end: np.ndarray,
    m_j_start: np.ndarray,
    m_j_end: np.ndarray,
    m_j_mid: np.ndarray,
    neighbour_direction: np.ndarray | None = None,
    alpha: float = 1.0,
    beta: float = 1.0,
) -> np.ndarray:
    """Eq. 3.5-3.8: estimate marker ``m_i`` at the middle frame of its gap from a neighbour ``m_j``.

    Also the ``N`` prediction of eq. 3.10 (3.4.5). Every argument may carry
    leading batch dimensions ``(...)``; all positions in metres.

    Parameters
    ----------
    m_i_start, m_i_end : (..., 3) float
        ``m_i^k`` and ``m_i^{k+n}``: the marker at the frames bounding the gap.
    m_j_start, m_j_end, m_j_mid : (..., 3) float
        ``m_j^k``, ``m_j^{k+n}``, ``m_j^c``: the adjacent marker at those frames and at the middle frame ``c``.
    neighbour_direction : (..., 3) float or None
        ``m_{j1}^c - m_{j2}^c``: the direction between two other nearby
        markers at frame ``c`` (e.g. from ``m_j`` across to the marker on
        ``m_i``'s other side); None or NaN drops the beta term.
    alpha, beta : float
        Weights of eq. 3.7.

    Returns
    -------
    (..., 3) float
        ``m_i^c = m_j^c + l^c d^c`` (eq. 3.8).

    Notes
    -----
    Two printed typos are corrected (DESIGN.md): eq. 3.6 is the average
    ``(m_i^k + m_i^{k+n}) / 2``, and in eq. 3.7 the direction from ``m_j``
    towards the preliminary ``m_i`` is ``(m~_i^c - m_j^c)``.
    """
    length = 0.5 * (np.linalg.norm(m_i_start - m_j_start, axis=-1) + np.linalg.norm(m_i_end - m_j_end, axis=-1))  # eq. 3.5
    preliminary = 0.5 * (m_i_start + m_i_end)  # eq. 3.6, corrected: average, not half the difference
    toward = preliminary - m_j_mid  # eq. 3.7, corrected sign: from m_j towards m~_i
    direction = alpha * toward
    if neighbour_direction is not None:
        usable = np.isfinite(neighbour_direction).all(axis=-1, keepdims=True)
        direction = direction + beta * np.where(usable, neighbour_direction, 0.0)
    norm = np.linalg.norm(direction, axis=-1, keepdims=True)
    unit = np.where(norm > 0, direction / np.where(norm > 0, norm, 1.0), 0.0)
    return m_j_mid + length[..., None] * unit  # eq. 3.8


def _unit(vectors: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return vectors / np.where(norm > 0, norm, 1.0)


def _transport(vector: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Carry ``vector (3,)`` along the unit ``directions (T, 3)`` by minimal rotations, frame to frame.

    Returns (T, 3): at step 0 the vector made perpendicular to ``directions[0]``;
    at step t the previous one rotated by the smallest rotation taking
    ``directions[t-1]`` to ``directions[t]`` (parallel transport: no twist about the axis).
    """
    steps = directions.shape[0]
    out = np.empty((steps, 3))
    v = vector - directions[0] * (vector @ directions[0])
    # per-step minimal rotations R = c I + [w]x + w w^T / (1 + c), vectorised; the chaining is sequential
    c = np.einsum("ij,ij->i", directions[:-1], directions[1:])
    w = np.cross(directions[:-1], directions[1:])
    skew = np.zeros((steps - 1, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    skew -= skew.transpose(0, 2, 1)
    safe = np.maximum(1.0 + c, 1e-3)  # an about-turn between two frames has no unique minimal rotation
    rotations = c[:, None, None] * np.eye(3) + skew + w[:, :, None] * w[:, None, :] / safe[:, None, None]
    out[0] = v
    for t in range(1, steps):
        v = rotations[t - 1] @ v
        out[t] = v
    return out


def _circle_points(a: np.ndarray, b: np.ndarray, dist_a: np.ndarray, dist_b: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Points at distances ``dist_a`` from ``a`` and ``dist_b`` from ``b`` (eq. 3.5 distances), on the side of ``toward``.

    ``a, b, toward`` are (T, 3), distances (T,). Where the two spheres do
    not meet, the nearest point on the axis (or its extension) is used.
    """
    axis = b - a
    span = np.linalg.norm(axis, axis=-1)
    d = axis / np.where(span > 0, span, 1.0)[:, None]
    along = (span**2 + dist_a**2 - dist_b**2) / np.where(span > 0, 2 * span, 1.0)
    along = np.clip(along, -dist_a, dist_a)
    radius = np.sqrt(np.maximum(dist_a**2 - along**2, 0.0))
    perpendicular = toward - d * np.einsum("ij,ij->i", toward, d)[:, None]
    return a + d * along[:, None] + _unit(perpendicular) * radius[:, None]


class _GapFiller:
    """Fills one trace set's gaps in place, gap by gap (working arrays, not a public API)."""

    def __init__(self, traces: LabeledTraces, structure: RopeStructure, params: GapParams) -> None:
        self.positions = traces.positions.copy()
        self.provenance = traces.provenance.copy()
        self.params = params
        self.n_frames = traces.n_frames
        rope_of = structure.rope_of_trace(traces.n_markers)
        self.rope_of = rope_of
        self.order = np.full(traces.n_markers, -1, dtype=np.int64)
        for rope in structure.ropes:
            self.order[rope] = np.arange(len(rope))
        self.ropes = structure.ropes
        self.present = self.provenance != Provenance.MISSING
        self.pairs, self.rest = structure.segments()
        self.incident = segments_of_traces(structure, traces.n_markers)

    def write(self, rows: slice, column: int, values: np.ndarray, code: Provenance | np.ndarray) -> None:
        """Set samples, their provenance and the present mask together."""
        self.positions[rows, column] = values
        self.provenance[rows, column] = code
        self.present[rows, column] = self.provenance[rows, column] != Provenance.MISSING

    def neighbours(self, column: int, first: int, last: int) -> list[int]:
        """Markers on ``column``'s rope present over frames ``first..last``, nearest along the rope first.

        Ties in rope distance go to the marker further inside the rope, so an
        interior marker gets one neighbour on each side.
        """
        rope_index = self.rope_of[column]
        if rope_index < 0:
            return []
        rope = self.ropes[rope_index]
        position = self.order[column]
        lo, hi = max(first, 0), min(last, self.n_frames - 1)
        usable = self.present[lo : hi + 1][:, rope].all(axis=0)
        offsets = np.arange(len(rope)) - position
        candidates = [k for k in np.argsort(np.abs(offsets) * 2 + (offsets > 0), kind="stable") if usable[k] and offsets[k] != 0]
        return [int(rope[k]) for k in candidates]

    def fill(self, gap: Gap) -> None:
        has_before, has_after = gap.start > 0, gap.stop < self.n_frames
        if not (has_before or has_after):
            return  # a trace with no sample at all: nothing to start from
        if has_before and has_after:
            if gap.length < self.params.small_gap or self.rope_of[gap.column] < 0:
                self.fill_linear(gap, Provenance.LINEAR)
            elif self.params.method == "midpoint":
                self.fill_midpoint(gap)
            else:
                self.fill_constrained(gap)
        elif self.params.extrapolate and self.rope_of[gap.column] >= 0:
            # off the ropes (an actor's markers) there is nothing to hold an end to: leave it missing
            self.fill_extrapolated(gap)
        else:
            return
        self.limit_stretch(gap)

    def limit_stretch(self, gap: Gap) -> None:
        """Pull filled samples back towards their rope neighbours where they would stretch a segment (eq. 3.4)."""
        rows = slice(gap.start, gap.stop)
        # two segments per marker: alternating projections settle both where both limits can hold; where
        # the neighbours themselves are too far apart (a measured error), the last pass wins
        for _ in range(10):
            changed = False
            for s in self.incident[gap.column]:
                other = self.pairs[s, 1] if self.pairs[s, 0] == gap.column else self.pairs[s, 0]
                offset = self.positions[rows, gap.column] - self.positions[rows, other]
                length = np.linalg.norm(offset, axis=-1)
                limit = (1.0 + self.params.max_stretch) * self.rest[s]
                too_long = np.nan_to_num(length, nan=0.0) > limit
                if too_long.any():
                    changed = True
                    self.positions[rows, gap.column][too_long] = (
                        self.positions[rows, other][too_long] + offset[too_long] * (limit / length[too_long])[:, None])
            if not changed:
                break

    def fill_linear(self, gap: Gap, code: Provenance) -> None:
        k, e = gap.start - 1, gap.stop
        weights = (np.arange(gap.start, gap.stop) - k)[:, None] / (e - k)
        start, end = self.positions[k, gap.column], self.positions[e, gap.column]
        self.write(slice(gap.start, gap.stop), gap.column, start + weights * (end - start), code)

    def fill_midpoint(self, gap: Gap) -> None:
        """Eq. 3.5-3.8, recursively halving the gap until sub-gaps are shorter than small_gap."""
        values = self.midpoint_values(gap)
        if values is None:
            self.fill_linear(gap, Provenance.LINEAR)
            return
        self.write(slice(gap.start, gap.stop), gap.column, values, Provenance.MIDPOINT)

    def midpoint_values(self, gap: Gap) -> np.ndarray | None:
        """(L, 3) by recursive midpoint displacement (eq. 3.5-3.8), or None with no neighbour present."""
        k, e = gap.start - 1, gap.stop
        neighbours = self.neighbours(gap.column, k, e)
        if not neighbours:
            return None
        j = neighbours[0]
        # eq. 3.7's "two other nearby markers": across m_i (from m_j to the
        # marker on m_i's other side), else along the rope continuing past m_j
        others = [n for n in neighbours[1:] if (self.order[n] - self.order[gap.column]) * (self.order[j] - self.order[gap.column]) < 0]
        j1, j2 = (others[0], j) if others else (j, neighbours[1]) if len(neighbours) > 1 else (None, None)
        p, params = self.positions, self.params
        values = p[k : e + 1, gap.column].copy()  # index 0 is frame k

        def recurse(lo: int, hi: int) -> None:
            if hi - lo - 1 < params.small_gap:
                weights = (np.arange(lo + 1, hi) - lo)[:, None] / (hi - lo)
                values[lo + 1 : hi] = values[lo] + weights * (values[hi] - values[lo])
                return
            c = (lo + hi) // 2
            direction = None if j1 is None else p[k + c, j1] - p[k + c, j2]
            values[c] = midpoint_estimate(values[lo], values[hi], p[k + lo, j], p[k + hi, j], p[k + c, j],
                                          direction, params.alpha, params.beta)
            recurse(lo, c)
            recurse(c, hi)

        recurse(0, e - k)
        return values[1:-1]

    def estimates(self, gap: Gap) -> dict[str, np.ndarray]:
        """Every estimate of a large gap that the present data allow, (L, 3) each, by name."""
        found = {
            "neighbour": self.neighbour_estimate(gap),
            "midpoint": self.midpoint_values(gap),
            "pca": self.pca_estimate(gap),
            "rigid": self.rigid_estimate(gap),
            **self.spline_estimates(gap),
        }
        return {name: value for name, value in found.items() if value is not None}

    def fill_constrained(self, gap: Gap) -> None:
        """Blend the estimates of a large gap by their errors on probe gaps (3.6).

        3.6 asks for velocity continuity and notes that the error depends on
        the phase of the motion; no single estimate wins everywhere (the
        marker's own spline for short gaps, the rope's constraints for long
        ones, the rope's joint motion when markers are sparse). Which to trust
        is measured, not assumed: the same frames are held back in the nearest
        neighbouring traces, and frames of the same length just before and
        after the gap in this trace, every estimate fills those probe gaps,
        and the estimates are blended by the inverse 4th power of their mean
        probe error -- nearly a choice of the best, softened where they tie.
        """
        if self.params.n_probes == 0:  # the fast path: the per-frame constrained estimate alone
            estimate = self.neighbour_estimate(gap)
            if estimate is None:
                self.fill_midpoint(gap)
            else:
                self.write(slice(gap.start, gap.stop), gap.column, estimate, Provenance.MIDPOINT)
            return
        found = self.estimates(gap)
        errors = self.probe_errors(gap, tuple(found))
        if errors is None:
            choice = next(name for name in ("neighbour", "midpoint", "spline") if name in found)
            blended = found[choice]
        else:
            best = max(min(errors.values()), 1e-12)
            weights = {name: (best / max(errors[name], 1e-12)) ** 4 for name in found}
            total = sum(weights.values())
            blended = sum(weights[name] / total * found[name] for name in found)
        self.write(slice(gap.start, gap.stop), gap.column, blended, Provenance.MIDPOINT)

    def probe_gaps(self, gap: Gap) -> list[Gap]:
        """Same-length gaps with known truth: same frames in the nearest neighbours, nearby frames in this trace."""
        length, column, pad = gap.length, gap.column, self.params.context
        lo, hi = gap.start - 1 - pad, gap.stop + pad
        n_each = (self.params.n_probes + 1) // 2
        probes = [Gap(n, gap.start, gap.stop) for n in self.neighbours(column, max(lo, 0), min(hi, self.n_frames - 1))[:n_each]
                  if lo >= 0 and hi < self.n_frames]
        # own-trace probes sit a gap length away, so the gap itself does not bend their splines
        starts = (gap.start - 1 - 2 * length, gap.stop + 1 + length, gap.start - 2 - 3 * length, gap.stop + 2 + 2 * length)
        for start in starts:
            probe = Gap(column, start, start + length)
            if len(probes) < self.params.n_probes and probe.start - 1 - pad >= 0 and probe.stop + pad < self.n_frames \
                    and self.present[probe.start - 1 - pad : probe.stop + pad + 1, column].all():
                probes.append(probe)
        return probes

    def probe_errors(self, gap: Gap, names: tuple[str, ...]) -> dict[str, float] | None:
        """Mean over the probe gaps of each named estimate's mean error (m), or None if no probe fits."""
        errors: dict[str, list[float]] = {name: [] for name in names}
        for probe in self.probe_gaps(gap):
            rows = slice(probe.start, probe.stop)
            truth = self.positions[rows, probe.column].copy()
            codes = self.provenance[rows, probe.column].copy()
            self.write(rows, probe.column, np.nan, Provenance.MISSING)
            try:
                found = self.estimates(probe)
            finally:
                self.write(rows, probe.column, truth, codes)
            if all(name in found for name in names):
                for name in names:
                    errors[name].append(float(np.linalg.norm(found[name] - truth, axis=-1).mean()))
        if not errors[names[0]]:
            return None
        return {name: float(np.mean(values)) for name, values in errors.items()}

    def rigid_estimate(self, gap: Gap) -> np.ndarray | None:
        """(L, 3): the three nearest rope markers as a local rigid body (Kabsch fit), from both gap ends, blended.

        The marker's offset from the donors' centroid at each gap end is turned
        with the donors' best-fit rotation into every gap frame (the
        rigid-body fill of Vicon/Qualisys, here one candidate among the others).
        """
        k, e = gap.start - 1, gap.stop
        donors = self.neighbours(gap.column, k, e)[:3]
        if len(donors) < 3:
            return None
        p = self.positions
        inside = slice(gap.start, gap.stop)
        cloud = p[inside][:, donors]  # (L, 3, 3)
        centre = cloud.mean(axis=1)
        weight = ((np.arange(gap.start, gap.stop) - k) / (e - k))[:, None]
        estimate = np.zeros((gap.length, 3))
        for end, share in ((k, 1 - weight), (e, weight)):
            reference = p[end, donors]
            ref_centre = reference.mean(axis=0)
            # Kabsch: rotation taking the reference donors onto each frame's donors
            cross = np.einsum("tki,kj->tij", cloud - centre[:, None], reference - ref_centre)
            u, _, vt = np.linalg.svd(cross)
            flip = np.sign(np.linalg.det(u @ vt))
            u[:, :, -1] *= flip[:, None]
            rotation = u @ vt
            estimate += share * (centre + np.einsum("tij,j->ti", rotation, p[end, gap.column] - ref_centre))
        return estimate

    def pca_estimate(self, gap: Gap) -> np.ndarray | None:
        """(L, 3) from the joint motion of the rope's markers (:func:`pca_fill`), or None."""
        rope_index = self.rope_of[gap.column]
        if rope_index < 0:
            return None
        rope = self.ropes[rope_index]
        donors = [int(c) for c in rope if c != gap.column and self.present[gap.start : gap.stop, c].all()]
        if len(donors) < 2:
            return None
        # the rope's recent joint motion, not the whole session's: patterns change over a capture
        reach = max(3 * gap.length, 100)
        lo, hi = max(gap.start - reach, 0), min(gap.stop + reach, self.n_frames)
        estimate = pca_fill(self.positions[lo:hi, donors + [gap.column]], len(donors), gap.start - lo, gap.stop - lo)
        return None if np.isnan(estimate).any() else estimate

    def held_splines(self, gap: Gap, columns: list[int]) -> list[np.ndarray]:
        """(L, 3) per column: a cubic spline through its present samples near ``gap``, skipping the gap's frames.

        Columns known at the same frames share one spline fit (the usual case).
        """
        reach = 2 * gap.length + 2 * self.params.context
        lo, hi = max(gap.start - reach, 0), min(gap.stop + reach, self.n_frames)
        inside = np.arange(gap.start, gap.stop)
        known = self.present[lo:hi, columns].copy()
        known[gap.start - lo : gap.stop - lo] = False
        if (known == known[:, :1]).all():
            frames = lo + np.nonzero(known[:, 0])[0]
            values = CubicSpline(frames, self.positions[frames][:, columns].reshape(len(frames), -1), axis=0)(inside)
            return list(values.reshape(len(inside), len(columns), 3).transpose(1, 0, 2))
        splines = []
        for index, column in enumerate(columns):
            frames = lo + np.nonzero(known[:, index])[0]
            splines.append(CubicSpline(frames, self.positions[frames, column], axis=0)(inside))
        return splines

    def spline_estimates(self, gap: Gap) -> dict[str, np.ndarray]:
        """The marker's own cubic spline, and the same corrected by its neighbours.

        A spline held across the same frames of each neighbour misses that
        neighbour's true path by a residual; neighbours on a rope move
        together, so the mean of those residuals is added to the marker's spline.
        """
        reach = 2 * gap.length + 2 * self.params.context
        donors = self.neighbours(gap.column, max(gap.start - reach, 0), min(gap.stop + reach, self.n_frames) - 1)[:2]
        own, *held = self.held_splines(gap, [gap.column] + donors)
        if not donors:
            return {"spline": own}
        residual = np.mean([self.positions[gap.start : gap.stop, d] - spline for d, spline in zip(donors, held)], axis=0)
        return {"spline": own, "spline+neighbours": own + residual}

    def neighbour_estimate(self, gap: Gap) -> np.ndarray | None:
        """(L, 3): eq. 3.5 distances to two neighbours and a direction splined in a transported frame.

        The offset of the marker from neighbour ``a`` is expressed in a frame
        whose first axis points from ``a`` to ``b`` and whose other axes are
        carried along by parallel transport, so the rope's own swinging is
        taken out; those local coordinates and the two distances change
        slowly and are interpolated by cubic splines through ``context``
        known frames on each side, then the marker is put on the circle of
        the interpolated distances around ``a`` and ``b`` (eq. 3.5, 3.8).
        None when fewer than two neighbours are present over the gap.
        """
        k, e = gap.start - 1, gap.stop
        h = self.params.context
        lo = self.run_start(gap.column, k, h - 1)
        hi = self.run_stop(gap.column, e, h - 1) - 1
        neighbours = self.neighbours(gap.column, lo, hi)
        if len(neighbours) < 2:
            neighbours = self.neighbours(gap.column, k, e)
            lo, hi = k, e
        if len(neighbours) < 2:
            return None
        a_col, b_col = neighbours[:2]
        p = self.positions
        frames = np.arange(lo, hi + 1)
        a, b, m = p[lo : hi + 1, a_col], p[lo : hi + 1, b_col], p[lo : hi + 1, gap.column]
        axes = _unit(b - a)
        seed = np.eye(3)[np.argmin(np.abs(axes[0]))]
        side = _unit(_transport(seed, axes))
        frame = np.stack([axes, side, np.cross(axes, side)], axis=1)  # (T, 3, 3) rows = axes
        known = (frames < gap.start) | (frames >= gap.stop)
        offset = m - a
        local = np.einsum("tij,tj->ti", frame[known], offset[known])
        dist_a = np.linalg.norm(offset[known], axis=-1)
        dist_b = np.linalg.norm(m[known] - b[known], axis=-1)
        curves = CubicSpline(frames[known], np.column_stack([local, dist_a, dist_b]), axis=0)(frames[~known])
        toward = np.einsum("tji,tj->ti", frame[~known], curves[:, :3])
        return _circle_points(a[~known], b[~known], curves[:, 3], curves[:, 4], toward)

    def run_start(self, column: int, frame: int, reach: int) -> int:
        """First frame, at most ``reach`` back, of the run of present samples of ``column`` ending at ``frame``."""
        lo = max(frame - reach, 0)
        missing = np.nonzero(~self.present[lo : frame + 1, column])[0]
        return lo + int(missing[-1]) + 1 if len(missing) else lo

    def run_stop(self, column: int, frame: int, reach: int) -> int:
        """One past the last frame, at most ``reach`` on, of the run of present samples of ``column`` from ``frame``."""
        hi = min(frame + reach + 1, self.n_frames)
        missing = np.nonzero(~self.present[frame:hi, column])[0]
        return frame + int(missing[0]) if len(missing) else hi

    def fill_extrapolated(self, gap: Gap) -> None:
        """Hold the offset to the nearest neighbour from the known end (or the position, with none)."""
        known = gap.stop if gap.start == 0 else gap.start - 1
        first, last = min(known, gap.start), max(known, gap.stop - 1)
        neighbours = self.neighbours(gap.column, first, last)
        p = self.positions
        rows = slice(gap.start, gap.stop)
        if neighbours:
            j = neighbours[0]
            self.write(rows, gap.column, p[rows, j] + (p[known, gap.column] - p[known, j]), Provenance.EXTRAPOLATED)
        else:
            self.write(rows, gap.column, p[known, gap.column], Provenance.EXTRAPOLATED)


def pca_fill(positions: np.ndarray, column: int, start: int, stop: int, variance: float = 0.99) -> np.ndarray:
    """Fill ``positions[start:stop, column]`` from the other markers' joint motion (after Gløersen & Federolf 2016).

    Coordinates are centred and scaled by their standard deviation over the
    frames where every marker is present, weighted by the inverse squared
    distance of each marker to the missing one (nearby markers dominate, as
    in the paper), and decomposed by SVD, keeping the components that hold
    ``variance`` of the weighted data. At each gap frame the component scores
    are the least-squares fit to the known coordinates; the missing
    coordinates are read back from them.

    Parameters
    ----------
    positions : (F, M, 3) float
        Metres; the other markers must be present over ``start:stop``.
    column, start, stop : int
        The gap.
    variance : float
        Share of variance the kept components explain.

    Returns
    -------
    (stop - start, 3) float64
    """
    n_frames, n_markers, _ = positions.shape
    flat = positions.reshape(n_frames, n_markers * 3)
    complete = ~np.isnan(flat).any(axis=1)
    if complete.sum() < 3:
        return np.full((stop - start, 3), np.nan)
    mean, std = flat[complete].mean(axis=0), flat[complete].std(axis=0)
    std = np.where(std > 0, std, 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        distance = np.nanmean(np.linalg.norm(positions - positions[:, [column]], axis=-1), axis=0)
    others = np.arange(n_markers) != column
    scale = max(float(np.median(distance[others])), 1e-9)
    weights = np.repeat(1.0 / (1.0 + (distance / scale) ** 2), 3)
    weighted = (flat - mean) / std * weights
    # principal axes from the eigenvectors of the (3M, 3M) scatter matrix: same as an SVD of the frames, far cheaper
    eigenvalues, eigenvectors = np.linalg.eigh(weighted[complete].T @ weighted[complete])
    eigenvalues, components = np.maximum(eigenvalues[::-1], 0.0), eigenvectors[:, ::-1].T
    share = np.cumsum(eigenvalues) / max(float(np.sum(eigenvalues)), 1e-300)
    missing = np.zeros(n_markers * 3, bool)
    missing[column * 3 : column * 3 + 3] = True
    n_keep = min(int(np.searchsorted(share, variance)) + 1, int((~missing).sum()))
    basis = components[:n_keep].T  # (3M, K)
    scores, *_ = np.linalg.lstsq(basis[~missing], weighted[start:stop][:, ~missing].T, rcond=None)
    return (basis[missing] @ scores).T / weights[missing] * std[missing] + mean[missing]


def motion_ranges(positions: np.ndarray) -> np.ndarray:
    """(M,) float: diagonal of each trace's bounding box over its present samples, metres (0 if empty)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN traces give NaN, mapped to 0 below
        extent = np.nanmax(positions, axis=0) - np.nanmin(positions, axis=0)
    return np.nan_to_num(np.linalg.norm(extent, axis=-1), nan=0.0)


def order_gaps(gaps: list[Gap], positions: np.ndarray) -> list[Gap]:
    """The seed's order for a gap session (3.4.3): shorter gaps first, then traces with less motion."""
    ranges = motion_ranges(positions)
    return sorted(gaps, key=lambda gap: (gap.length, ranges[gap.column], gap.column, gap.start))


def fill_gaps(traces: LabeledTraces, structure: RopeStructure, params: GapParams = GapParams()) -> LabeledTraces:
    """Fill every gap of every trace (3.4.3).

    Parameters
    ----------
    traces : LabeledTraces
        ``(F, M, 3)`` metres with NaN gaps.
    structure : RopeStructure
        Ropes, marker order and rest lengths; traces on no rope (an actor's
        markers) get only their interior gaps filled, linearly.
    params : GapParams

    Returns
    -------
    LabeledTraces
        Same ids and names; filled samples carry ``LINEAR`` (gaps shorter than
        ``small_gap``, or no usable neighbour), ``MIDPOINT`` (eq. 3.5-3.8 and
        the constrained variant) or ``EXTRAPOLATED`` (before the first or after
        the last sample of a trace). A trace with no sample at all stays empty.
    """
    filler = _GapFiller(traces, structure, params)
    # thousands of tiny factorisations: BLAS threads only add overhead (3x slower on a shared 2-core machine)
    with threadpool_limits(limits=1, user_api="blas"):
        for gap in order_gaps(find_gaps(traces.present), traces.positions):
            filler.fill(gap)
    return traces.replace(positions=filler.positions, provenance=filler.provenance)
