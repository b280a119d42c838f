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
    a share of its neighbours' spline residuals over the same frames, and
    its quintic spline (acceleration continuity too); (d) the rope's joint
    motion (principal components, :func:`pca_fill`); (e) the three nearest
    markers as a local rigid body (Kabsch). Which to trust is measured on
    the data: the same frames are held back in the nearest neighbouring
    traces, and same-length stretches nearby in the trace itself, every
    estimate fills those probe gaps, and the estimates are blended frame by
    frame by the inverse 4th power of their mean probe error at that
    distance from the gap's ends (:func:`blend_by_probes`). Filled samples
    are then kept within the stretch limit of eq. 3.4.

Gap sessions are handled in the dissertation's order: shorter gaps first,
among equal lengths traces with a smaller range of motion first; a filled gap
serves as a neighbour for the gaps after it. Gaps at the start or end of a
trace (and so at rope ends in time) are extrapolated by holding the offset to
the neighbours (or, with no neighbour, the last position) and get
``Provenance.EXTRAPOLATED``. Markers at the ends of a rope use the next two
markers inward as neighbours.

For speed, runs of equal-length large gaps that cannot read each other's
frames are estimated together, probes included, as arrays: the result is
that of filling them one after the other.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numba import njit
from scipy.interpolate import make_interp_spline
from threadpoolctl import threadpool_limits

from nrusd.capture.model import LabeledTraces, Provenance
from nrusd.errors import ParameterError, require
from nrusd.repair.stretch import check_alpha, limit_stretch
from nrusd.rope.structure import RopeStructure
from nrusd.vectors import norms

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
    leading batch dimensions ``(...)`` (broadcast together); all positions in metres.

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
        ``m_i^c = m_j^c + l^c d^c`` (eq. 3.8), computed by :func:`midpoint_point` row by row.
    """
    has_direction = neighbour_direction is not None
    arrays = [m_i_start, m_i_end, m_j_start, m_j_end, m_j_mid] + ([neighbour_direction] if has_direction else [])
    arrays = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in arrays))
    shape = arrays[0].shape
    rows = [np.ascontiguousarray(a).reshape(-1, 3) for a in arrays]
    if not has_direction:
        rows.append(np.full_like(rows[0], np.nan))
    out = np.empty_like(rows[0])
    _midpoint_rows(*rows, has_direction, float(alpha), float(beta), out)
    return out.reshape(shape)


@njit(cache=True)
def _midpoint_rows(m_i_start, m_i_end, m_j_start, m_j_end, m_j_mid, direction, has_direction, alpha, beta, out):
    for r in range(len(out)):
        midpoint_point(m_i_start[r], m_i_end[r], m_j_start[r], m_j_end[r], m_j_mid[r], direction[r], has_direction,
                       alpha, beta, out[r])


@njit(cache=True)
def midpoint_point(m_i_start, m_i_end, m_j_start, m_j_end, m_j_mid, neighbour_direction, has_direction, alpha, beta,
                   out):
    """Eq. 3.5-3.8 for one marker into ``out (3,)`` (all arguments (3,); see :func:`midpoint_estimate`).

    Compiled, because the tracker calls it frame by frame (3.4.5). Two
    printed typos are corrected (DESIGN.md): eq. 3.6 is the average
    ``(m_i^k + m_i^{k+n}) / 2``, and in eq. 3.7 the direction from ``m_j``
    towards the preliminary ``m_i`` is ``(m~_i^c - m_j^c)``.
    """
    start = end = 0.0
    preliminary = np.empty(3)
    for k in range(3):
        d_start, d_end = m_i_start[k] - m_j_start[k], m_i_end[k] - m_j_end[k]
        start += d_start * d_start
        end += d_end * d_end
        preliminary[k] = 0.5 * (m_i_start[k] + m_i_end[k])  # eq. 3.6, corrected: average, not half the difference
    length = 0.5 * (np.sqrt(start) + np.sqrt(end))  # eq. 3.5
    step_from_neighbour(m_j_mid, preliminary, length, neighbour_direction, has_direction, alpha, beta, out)


@njit(cache=True)
def step_from_neighbour(m_j, preliminary, length, neighbour_direction, has_direction, alpha, beta, out):
    """Eq. 3.7-3.8 into ``out (3,)``: ``length`` metres from ``m_j (3,)`` along the blended direction.

    The direction is ``Norm[alpha (m~_i - m_j) + beta neighbour_direction]``
    (eq. 3.7, sign corrected, DESIGN.md), the beta term dropped unless
    ``has_direction`` and ``neighbour_direction (3,)`` is finite.
    """
    usable = has_direction and np.isfinite(neighbour_direction).all()
    direction = np.empty(3)
    norm = 0.0
    for k in range(3):
        direction[k] = alpha * (preliminary[k] - m_j[k])  # eq. 3.7, corrected sign: from m_j towards m~_i
        if usable:
            direction[k] += beta * neighbour_direction[k]
        norm += direction[k] * direction[k]
    norm = np.sqrt(norm)
    for k in range(3):
        out[k] = m_j[k] + length * (direction[k] / norm if norm > 0 else 0.0)  # eq. 3.8


# cubic-spline influence decays by 2 - sqrt(3) ~ 0.27 per knot, so knots beyond this many on each side of a
# gap move the spline inside it by less than 1e-11 of the data's range: they are left out of the fit (the
# quintic's decays by ~0.43 per knot: under 1e-6 of the range, far below any capture's noise)
SPLINE_KNOTS = 20


def _unit(vectors: np.ndarray) -> np.ndarray:
    norm = norms(vectors)[..., None]
    return vectors / np.where(norm > 0, norm, 1.0)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


@lru_cache(maxsize=4096)
def _spline_weights(known: tuple[int, ...], length: int, degree: int = 3) -> np.ndarray:
    """(length, n) weights: the not-a-knot spline of odd ``degree`` through frames ``known``, at frames ``0..length-1``.

    The spline is linear in the known values, so it is applied as a matrix to
    any number of columns; a layout of known frames recurs from gap to gap,
    hence the cache. Through at most ``degree + 1`` points that spline is the
    single polynomial through them (scipy draws a line through 2 and a
    parabola through 3 points; not-a-knot joins all pieces of a 4-point cubic
    into one), so its weights are Lagrange's, without building a spline.
    """
    x = np.asarray(known, dtype=np.float64)
    t = np.arange(length, dtype=np.float64)
    if len(x) <= degree + 1:
        span = x[:, None] - x[None, :]  # (n, n): x_j - x_i
        np.fill_diagonal(span, 1.0)
        factors = (t[:, None, None] - x[None, None, :]) / span[None]  # (length, j, i): (t - x_i) / (x_j - x_i)
        factors[:, np.arange(len(x)), np.arange(len(x))] = 1.0
        weights = factors.prod(axis=-1)
    else:
        weights = make_interp_spline(x, np.eye(len(x)), k=degree)(t)  # not-a-knot by default, as CubicSpline
    weights.flags.writeable = False
    return weights


def _interpolate(weights: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(G, T, C): ``weights (T, n)`` applied to the known values ``(G, n, C)`` of G members, as one matrix product."""
    n_members, n_known, n_channels = values.shape
    flat = weights @ values.transpose(1, 0, 2).reshape(n_known, n_members * n_channels)
    return flat.reshape(len(weights), n_members, n_channels).transpose(1, 0, 2)


@lru_cache(maxsize=1024)
def _midpoint_plan(n_steps: int, small_gap: int) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """The recursion of eq. 3.5-3.8 over frames ``0..n_steps`` (0 = frame k, n_steps = frame k+n), level by level.

    Returns the levels, each a (3, nodes) int array of ``(lo, c, hi)`` rows
    whose midpoints ``c`` depend only on earlier levels, and a (3, frames)
    int array ``(frame, lo, hi)`` of the frames interpolated linearly between
    the ends of the sub-gaps shorter than ``small_gap``.
    """
    levels, leaves, spans = [], [], [(0, n_steps)]
    while spans:
        nodes, deeper = [], []
        for lo, hi in spans:
            if hi - lo - 1 < small_gap:
                leaves.extend((frame, lo, hi) for frame in range(lo + 1, hi))
            else:
                c = (lo + hi) // 2
                nodes.append((lo, c, hi))
                deeper += [(lo, c), (c, hi)]
        if nodes:
            levels.append(np.array(nodes).T)
        spans = deeper
    plan = [*levels, np.array(leaves, dtype=np.int64).reshape(-1, 3).T]
    for part in plan:
        part.flags.writeable = False  # cached: shared by every call
    return tuple(plan[:-1]), plan[-1]


def _transport(vectors: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Carry ``vectors (..., 3)`` along the unit ``directions (..., T, 3)`` by minimal rotations, frame to frame.

    Returns (..., T, 3): at step 0 each vector made perpendicular to
    ``directions[..., 0, :]``; at step t the previous one rotated by the
    smallest rotation taking ``directions[t-1]`` to ``directions[t]``
    (parallel transport: no twist about the axis).
    """
    steps = directions.shape[-2]
    out = np.empty(directions.shape)
    v = vectors - directions[..., 0, :] * _dot(vectors, directions[..., 0, :])[..., None]
    # per-step minimal rotations R = c I + [w]x + w w^T / (1 + c), vectorised; the chaining is sequential
    c = _dot(directions[..., :-1, :], directions[..., 1:, :])
    w = np.cross(directions[..., :-1, :], directions[..., 1:, :])
    skew = np.zeros(w.shape + (3,))
    skew[..., 0, 1], skew[..., 0, 2], skew[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    skew -= np.swapaxes(skew, -1, -2)
    safe = np.maximum(1.0 + c, 1e-3)  # an about-turn between two frames has no unique minimal rotation
    rotations = c[..., None, None] * np.eye(3) + skew + w[..., :, None] * w[..., None, :] / safe[..., None, None]
    out[..., 0, :] = v
    for t in range(1, steps):
        v = np.matmul(rotations[..., t - 1, :, :], v[..., None])[..., 0]
        out[..., t, :] = v
    return out


def _circle_points(a: np.ndarray, b: np.ndarray, dist_a: np.ndarray, dist_b: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Points at distances ``dist_a`` from ``a`` and ``dist_b`` from ``b`` (eq. 3.5 distances), on the side of ``toward``.

    ``a, b, toward`` are (..., 3), distances (...). Where the two spheres do
    not meet, the nearest point on the axis (or its extension) is used.
    """
    axis = b - a
    span = norms(axis)
    d = axis / np.where(span > 0, span, 1.0)[..., None]
    along = (span**2 + dist_a**2 - dist_b**2) / np.where(span > 0, 2 * span, 1.0)
    along = np.clip(along, -dist_a, dist_a)
    radius = np.sqrt(np.maximum(dist_a**2 - along**2, 0.0))
    perpendicular = toward - d * _dot(toward, d)[..., None]
    return a + d * along[..., None] + _unit(perpendicular) * radius[..., None]


def _triangle_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-plane axes (..., 2, 3), unit normal (..., 3) and in-plane coordinates (..., 3, 2) of centred triangles (..., 3, 3)."""
    first = _unit(points[..., 1, :] - points[..., 0, :])
    normal = np.cross(first, points[..., 2, :] - points[..., 0, :])
    straight = norms(normal) <= 1e-15
    if straight.any():  # a straight triangle spans no plane: any normal of its line will do (Kabsch is not unique then either)
        normal[straight] = np.cross(first[straight], np.eye(3)[np.argmin(np.abs(first[straight]), axis=-1)])
    normal = _unit(normal)
    axes = np.stack([first, np.cross(normal, first)], axis=-2)
    return axes, normal, points @ np.swapaxes(axes, -1, -2)


def _rotate_by_triangles(reference: np.ndarray, current: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """``R v``: ``vectors (..., 3)`` turned by the proper rotations ``R`` minimising ``sum_p |R reference_p - current_p|^2``.

    ``reference, current`` are centred triangles (..., 3 points, 3): Kabsch's
    fit of three markers. For three points the cross-covariance has rank 2
    and the SVD solution ``U diag(1, 1, det) V^T`` has a closed form: the best
    orthogonal map between the two triangle planes (the polar factor of a
    2 x 2 matrix) plus the normal-to-normal term whose sign makes the
    determinant +1. Same result as the SVD, at a fraction of the cost of
    thousands of 3 x 3 decompositions.
    """
    ref_axes, ref_normal, ref_coords = _triangle_plane(reference)
    cur_axes, cur_normal, cur_coords = _triangle_plane(current)
    m = np.swapaxes(cur_coords, -1, -2) @ ref_coords  # (..., 2, 2) in-plane cross-covariance
    sign = np.where(m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0] < 0, -1.0, 1.0)
    # polar factor of m: a rotation [[c, -d], [d, c]] when det m >= 0, else a reflection [[c, d], [d, -c]]
    c = m[..., 0, 0] + sign * m[..., 1, 1]
    d = m[..., 1, 0] - sign * m[..., 0, 1]
    r = np.hypot(c, d)
    c, d = np.where(r > 0, c / np.where(r > 0, r, 1.0), 1.0), d / np.where(r > 0, r, 1.0)
    u = (ref_axes @ vectors[..., None])[..., 0]  # (..., 2) the vectors in the reference plane
    along = c * u[..., 0] - sign * d * u[..., 1]
    across = d * u[..., 0] + sign * c * u[..., 1]
    return (along[..., None] * cur_axes[..., 0, :] + across[..., None] * cur_axes[..., 1, :]
            + (sign * _dot(ref_normal, vectors))[..., None] * cur_normal)


# the blend's sharpness: weights go with the inverse 4th power of the probe error, nearly a choice of the
# best estimate where one is clearly better, an even mix where they tie
BLEND_POWER = 4


def fit_neighbour_share(spline: np.ndarray, corrected: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The spline corrected by the share of its neighbours' residuals that the probes support.

    ``corrected - spline`` is the mean spline residual of the marker's
    neighbours over the gap's frames (:meth:`_GapFiller.spline_estimates`):
    where the rope moves as one, the marker's own spline misses by about as
    much; where a neighbour is struck or bent on its own (a stick hit a
    marker away), not at all. The share ``beta`` in [0, 1] is the least-squares
    coefficient of the marker's own spline error on that correction, over
    the probe gaps (rows 1..P), where the truth is known. Each probe gets the
    share fitted on the other probes (leave one out), so its error measures
    the estimate fairly against the others in :func:`blend_by_probes`.

    Parameters
    ----------
    spline, corrected : (..., 1 + P, L, 3) float
        Per gap, row 0 the gap, rows 1..P its probe gaps; metres, NaN rows where not possible.
    truth : (..., 1 + P, L, 3) float
        The probes' true positions (row 0 is not read).

    Returns
    -------
    (..., 1 + P, L, 3) float
        ``spline + beta (corrected - spline)``: the gap with the share fitted
        on all usable probes, each probe with the share fitted on the others.
    """
    correction = corrected - spline
    probes = (Ellipsis, slice(1, None), slice(None), slice(None))  # rows 1..P
    usable = ~np.isnan(correction[probes]).any(axis=(-2, -1)) & ~np.isnan(spline[probes] - truth[probes]).any(axis=(-2, -1))
    correction_probes = np.where(usable[..., None, None], correction[probes], 0.0)
    miss = np.where(usable[..., None, None], truth[probes] - spline[probes], 0.0)
    covariance = (miss * correction_probes).sum(axis=(-2, -1))  # (..., P) per probe, summed below
    power = (correction_probes * correction_probes).sum(axis=(-2, -1))
    total_covariance, total_power = covariance.sum(axis=-1, keepdims=True), power.sum(axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):  # no usable probe or no correction: no share
        shares = (np.concatenate([total_covariance, total_covariance - covariance], axis=-1)
                  / np.concatenate([total_power, total_power - power], axis=-1))
    shares = np.clip(np.nan_to_num(shares, nan=0.0, posinf=0.0, neginf=0.0), 0.0, 1.0)
    return spline + shares[..., None, None] * correction


def blend_by_probes(found: dict[str, np.ndarray], truth: np.ndarray) -> np.ndarray:
    """Large gaps' estimates blended frame by frame by their errors on each gap's probe gaps (3.6).

    Each estimate's error on the probes is taken at each frame of the gap,
    averaged over the probes and over the frame and its mirror image about
    the gap's middle: an interpolant's error depends on how far a frame is
    from the nearest known end, not on the direction of time. A per-gap
    weight must compromise between the ends, where the marker's own spline
    is all but exact (velocity continuity, 3.6), and the middle, where the
    rope's constraints know more; per-frame weights need not. Weights go with
    the inverse :data:`BLEND_POWER` power of those errors. The spline
    corrected by its neighbours enters with the share of the correction its
    probes support (:func:`fit_neighbour_share`). An estimate that cannot
    fill a gap has no weight there, nor does a probe that not every one of
    the others can fill.

    Parameters
    ----------
    found : dict of str to (..., 1 + P, L, 3) float
        Every estimate (:meth:`_GapFiller.estimates`): per gap, row 0 the
        gap, rows 1..P its probe gaps; metres, a NaN row where an estimate
        is not possible (and for the probes a gap lacks). Must hold
        ``"spline"``, which fills every gap; ``"spline+neighbours"`` is
        refitted if present.
    truth : (..., 1 + P, L, 3) float
        The probes' true positions (row 0 is not read).

    Returns
    -------
    (..., L, 3) float64
        The blends; for a gap with no probe its estimates could fill, the
        first possible of the neighbour, midpoint and spline estimates alone.
    """
    found = dict(found)
    if "spline+neighbours" in found:
        found["spline+neighbours"] = fit_neighbour_share(found["spline"], found["spline+neighbours"], truth)
    names = list(found)
    stacked = np.stack([found[name] for name in names])  # (E, ..., 1 + P, L, 3)
    gap, probe_rows = stacked[..., 0, :, :], stacked[..., 1:, :, :]
    possible = ~np.isnan(gap).any(axis=(-2, -1))  # (E, ...)
    probes = ~(np.isnan(probe_rows).any(axis=(-2, -1)) & possible[..., None]).any(axis=0)  # (..., P): all could fill it
    n_probes = probes.sum(axis=-1)
    # masked sums over the probes add zeros where a probe is left out: the same sums as over the probes kept
    misses = norms(probe_rows - truth[..., 1:, :, :])  # (E, ..., P, L)
    with np.errstate(invalid="ignore", divide="ignore"):  # a gap with no probe is filled below
        errors = np.where(probes[..., None], misses, 0.0).sum(axis=-2) / n_probes[..., None]  # (E, ..., L)
        errors = np.where(possible[..., None], np.maximum(0.5 * (errors + errors[..., ::-1]), 1e-12), np.inf)
        weights = (errors.min(axis=0) / errors) ** BLEND_POWER
        blended = (weights / weights.sum(axis=0))[..., None] * np.where(possible[..., None, None], gap, 0.0)
    blended = blended.sum(axis=0)
    alone = n_probes == 0
    if alone.any():
        first = [names.index(name) for name in ("neighbour", "midpoint", "spline") if name in names]
        pick = np.array(first)[np.argmax(possible[first], axis=0)]  # (...) the first possible estimate
        blended[alone] = np.take_along_axis(gap, pick[None, ..., None, None], axis=0)[0][alone]
    return blended


class _GapFiller:
    """Fills one trace set's gaps in place (working arrays, not a public API).

    Large gaps are estimated in batches: a gap and its probe gaps (all of
    one length) are "members" of a batch, given as ``columns (B,)`` and
    ``starts (B,)`` int arrays plus the common ``length``; every estimate of
    a batch is one (B, length, 3) array, NaN for members it cannot fill.
    A member's own frames count as missing in every estimate of it, the
    probes' truth stays in place.
    """

    def __init__(self, traces: LabeledTraces, structure: RopeStructure, params: GapParams) -> None:
        self.positions = traces.positions.copy()
        self.provenance = traces.provenance.copy()
        self.params = params
        self.n_frames = traces.n_frames
        self.rope_of = structure.rope_of_trace(traces.n_markers)
        self.order = np.full(traces.n_markers, -1, dtype=np.int64)
        for rope in structure.ropes:
            self.order[rope] = np.arange(len(rope))
        self.present = self.provenance != Provenance.MISSING
        # each rope's samples again, contiguous, so the long windows of the rope's joint motion are cheap to cut
        # out: (R, F, K, 3) for R ropes of at most K markers, rope_columns (R, K) their traces, -1 and NaN padded
        longest = max([0] + [len(rope) for rope in structure.ropes])
        self.rope_columns = np.full((len(structure.ropes), longest), -1, dtype=np.int64)
        for rope_index, rope in enumerate(structure.ropes):
            self.rope_columns[rope_index, : len(rope)] = rope
        self.rope_positions = np.where((self.rope_columns >= 0)[None, :, :, None],
                                       self.positions[:, np.maximum(self.rope_columns, 0)], np.nan).transpose(1, 0, 2, 3).copy()
        # n_missing[m, f]: missing samples of trace m before frame f, so any run of frames is checked in O(1)
        self.n_missing = np.zeros((traces.n_markers, self.n_frames + 1), dtype=np.int64)
        self.n_missing[:, 1:] = np.cumsum(~self.present.T, axis=1)
        self.structure = structure
        # each trace's rope mates, nearest along the rope first; ties go to the marker further inside the rope,
        # so an interior marker gets one neighbour on each side; -1 pads (and fills the rows of traces on no rope)
        width = max([3] + [len(rope) - 1 for rope in structure.ropes])  # at least the three donors of the rigid estimate
        self.mates = np.full((traces.n_markers, width), -1, dtype=np.int64)
        for rope in structure.ropes:
            for position, column in enumerate(rope):
                offsets = np.arange(len(rope)) - position
                nearest = [k for k in np.argsort(np.abs(offsets) * 2 + (offsets > 0), kind="stable") if offsets[k] != 0]
                self.mates[column, : len(nearest)] = rope[nearest]

    def write(self, rows: slice, column: int, values: np.ndarray, code: Provenance | np.ndarray) -> None:
        """Set samples, their provenance and the present mask together."""
        self.positions[rows, column] = values
        self.provenance[rows, column] = code
        self.present[rows, column] = self.provenance[rows, column] != Provenance.MISSING
        start = rows.start  # the counts before the written frames stand
        self.n_missing[column, start + 1 :] = self.n_missing[column, start] + np.cumsum(~self.present[start:, column])
        self.copy_to_rope(rows, column)

    def copy_to_rope(self, rows: slice, column: int) -> None:
        """Bring the rope's copy of ``column`` up to date over ``rows``."""
        if self.rope_of[column] >= 0:
            self.rope_positions[self.rope_of[column], rows, self.order[column]] = self.positions[rows, column]

    def is_present(self, columns: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
        """Whether each trace of ``columns`` has every sample over frames ``first..last`` (broadcast int arrays)."""
        return self.n_missing[columns, last + 1] == self.n_missing[columns, first]

    def neighbour_table(self, columns: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
        """(B, K) int: per member, its rope mates present over frames ``first..last`` (clipped), nearest first, -1 padded."""
        first = np.clip(first, 0, self.n_frames - 1)[:, None]
        last = np.clip(last, 0, self.n_frames - 1)[:, None]
        mates = self.mates[columns]
        usable = (mates >= 0) & self.is_present(np.maximum(mates, 0), first, last)
        table = np.full(mates.shape, -1, dtype=np.int64)
        members, slots = np.nonzero(usable)
        table[members, (np.cumsum(usable, axis=1) - 1)[members, slots]] = mates[members, slots]  # usable ones first
        return table

    def neighbours(self, column: int, first: int, last: int) -> list[int]:
        """Markers on ``column``'s rope present over frames ``first..last``, nearest along the rope first."""
        table = self.neighbour_table(np.array([column]), np.array([first]), np.array([last]))[0]
        return [int(n) for n in table if n >= 0]

    def is_constrained(self, gap: Gap) -> bool:
        """Whether ``gap`` is an interior rope gap for the probe-weighted estimates (3.6)."""
        return (self.params.method == "constrained" and gap.start > 0 and gap.stop < self.n_frames
                and gap.length >= self.params.small_gap and self.rope_of[gap.column] >= 0)

    def read_span(self, length: int) -> int:
        """Frames either side of a large gap of ``length`` that its estimates and probes may read."""
        # own-trace probes end up to 3 lengths + 2 away; around each probe the widest read is pca's window,
        # the held splines' reach or the probe's context
        context = self.params.context
        return 3 * length + 2 + max(3 * length, 100, 2 * length + 2 * context, context + 1) + 1

    def fill_all(self, gaps: list[Gap]) -> None:
        """Fill ``gaps`` in their order; runs of equal-length large gaps that cannot see each other are filled as one batch.

        Gaps of one length are neighbours in the seed's order; one on another
        rope, or farther along the same rope than the frames it reads, fills
        the same whether the gap before it in the order is filled yet or
        not, so batching them changes nothing but the speed.
        """
        batch: list[Gap] = []
        for gap in gaps:
            if self.is_constrained(gap):
                span = self.read_span(gap.length)
                if batch and (batch[0].length != gap.length or any(
                        self.rope_of[other.column] == self.rope_of[gap.column]
                        and other.start < gap.stop + span and gap.start - span < other.stop for other in batch)):
                    self.fill_constrained(batch)
                    batch = []
                batch.append(gap)
                continue
            if batch:
                self.fill_constrained(batch)
                batch = []
            self.fill(gap)
        if batch:
            self.fill_constrained(batch)

    def fill(self, gap: Gap) -> None:
        """Fill one gap that is not :meth:`is_constrained`: linear, midpoint (eq. 3.5-3.8) or extrapolated."""
        has_before, has_after = gap.start > 0, gap.stop < self.n_frames
        if not (has_before or has_after):
            return  # a trace with no sample at all: nothing to start from
        if has_before and has_after:
            if gap.length < self.params.small_gap or self.rope_of[gap.column] < 0:
                self.fill_linear(gap, Provenance.LINEAR)
            else:
                self.fill_midpoint(gap)
        elif self.params.extrapolate and self.rope_of[gap.column] >= 0:
            # off the ropes (an actor's markers) there is nothing to hold an end to: leave it missing
            self.fill_extrapolated(gap)
        else:
            return
        self.limit_gaps_stretch([gap])

    def limit_gaps_stretch(self, gaps: list[Gap]) -> None:
        """Pull the gaps' filled samples back towards their rope neighbours where they would stretch a segment (eq. 3.4).

        Frame by frame, so gaps that do not read each other (:meth:`fill_all`) are limited as one.
        """
        frames = np.unique(np.concatenate([np.arange(gap.start, gap.stop) for gap in gaps]))
        movable = np.zeros((len(frames), self.positions.shape[1]), dtype=bool)
        for gap in gaps:
            movable[np.searchsorted(frames, gap.start) : np.searchsorted(frames, gap.stop), gap.column] = True
        points = self.positions[frames]
        limit_stretch(points, movable, self.structure, self.params.max_stretch)
        self.positions[frames] = points
        for gap in gaps:
            self.copy_to_rope(slice(gap.start, gap.stop), gap.column)

    def fill_linear(self, gap: Gap, code: Provenance) -> None:
        k, e = gap.start - 1, gap.stop
        weights = (np.arange(gap.start, gap.stop) - k)[:, None] / (e - k)
        start, end = self.positions[k, gap.column], self.positions[e, gap.column]
        self.write(slice(gap.start, gap.stop), gap.column, start + weights * (end - start), code)

    def fill_midpoint(self, gap: Gap) -> None:
        """Eq. 3.5-3.8, recursively halving the gap until sub-gaps are shorter than small_gap."""
        values = self.midpoint_estimates(np.array([gap.column]), np.array([gap.start]), gap.length)[0]
        if np.isnan(values).any():  # no neighbour present over the gap
            self.fill_linear(gap, Provenance.LINEAR)
            return
        self.write(slice(gap.start, gap.stop), gap.column, values, Provenance.MIDPOINT)

    def midpoint_estimates(self, columns: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
        """(B, L, 3) by recursive midpoint displacement (eq. 3.5-3.8); NaN for members with no neighbour present."""
        k, e = starts - 1, starts + length
        table = self.neighbour_table(columns, k, e)
        j = np.maximum(table[:, 0], 0)
        # eq. 3.7's "two other nearby markers": across m_i (from m_j to the
        # marker on m_i's other side), else along the rope continuing past m_j
        own = self.order[columns][:, None]
        across = (table[:, 1:] >= 0) & ((self.order[table[:, 1:]] - own) * (self.order[j][:, None] - own) < 0)
        first_across = table[np.arange(len(columns)), 1 + np.argmax(across, axis=1)]
        has_across = across.any(axis=1)
        second = table[:, 1]
        j1, j2 = np.where(has_across, first_across, j), np.where(has_across, j, second)
        has_direction = has_across | (second >= 0)
        p, params = self.positions, self.params
        values = np.empty((len(columns), length + 2, 3))  # index 0 is frame k
        values[:, 0], values[:, -1] = p[k, columns], p[e, columns]
        levels, leaves = _midpoint_plan(length + 1, params.small_gap)
        at = k[:, None]
        for lo, c, hi in levels:
            direction = p[at + c, np.maximum(j1, 0)[:, None]] - p[at + c, np.maximum(j2, 0)[:, None]]
            direction[~has_direction] = np.nan  # no second nearby marker: the beta term drops out
            values[:, c] = midpoint_estimate(values[:, lo], values[:, hi], p[at + lo, j[:, None]], p[at + hi, j[:, None]],
                                             p[at + c, j[:, None]], direction, params.alpha, params.beta)
        frame, lo, hi = leaves
        values[:, frame] = values[:, lo] + ((frame - lo) / (hi - lo))[:, None] * (values[:, hi] - values[:, lo])
        values[table[:, 0] < 0] = np.nan
        return values[:, 1:-1]

    def estimates(self, columns: np.ndarray, starts: np.ndarray, length: int) -> dict[str, np.ndarray]:
        """Every estimate of large gaps ``(columns, starts)`` of one ``length``: (B, L, 3) each by name, NaN where not possible."""
        return {
            "neighbour": self.neighbour_estimates(columns, starts, length),
            "midpoint": self.midpoint_estimates(columns, starts, length),
            "pca": self.pca_estimates(columns, starts, length),
            "rigid": self.rigid_estimates(columns, starts, length),
            **self.spline_estimates(columns, starts, length),
        }

    def fill_constrained(self, gaps: list[Gap]) -> None:
        """Blend the estimates of large gaps of one length by their errors on probe gaps (3.6).

        3.6 asks for velocity continuity and notes that the error depends on
        the phase of the motion; no single estimate wins everywhere (the
        marker's own spline for short gaps, the rope's constraints for long
        ones, the rope's joint motion when markers are sparse). Which to trust
        is measured, not assumed: the same frames are held back in the nearest
        neighbouring traces, and frames of the same length just before and
        after the gap in this trace, every estimate fills those probe gaps,
        and the estimates are blended frame by frame by their probe errors
        (:func:`blend_by_probes`) -- nearly a choice of the best, softened
        where they tie. ``gaps`` must not read each other's frames
        (:meth:`fill_all`); all their estimates, probes included, are made in
        one batch.
        """
        length = gaps[0].length
        if self.params.n_probes == 0:  # the fast path: the per-frame constrained estimate alone
            estimates = self.neighbour_estimates(np.array([g.column for g in gaps]), np.array([g.start for g in gaps]), length)
            for gap, estimate in zip(gaps, estimates):
                if np.isnan(estimate).any():
                    self.fill_midpoint(gap)
                else:
                    self.write(slice(gap.start, gap.stop), gap.column, estimate, Provenance.MIDPOINT)
                self.limit_gaps_stretch([gap])
            return
        members = [[gap, *probes] for gap, probes in zip(gaps, self.probe_gaps(gaps))]
        columns = np.array([m.column for group in members for m in group])
        starts = np.array([m.start for group in members for m in group])
        found = self.estimates(columns, starts, length)
        truth = self.positions[starts[:, None] + np.arange(length), columns[:, None]]  # NaN for the gaps themselves
        # (gaps, 1 + n_probes) rows into the members, -1 (a NaN row) for the probes a gap lacks
        sizes = np.array([len(group) for group in members])
        slots = np.arange(1 + self.params.n_probes)
        rows = np.where(slots < sizes[:, None], np.cumsum(sizes)[:, None] - sizes[:, None] + slots, -1)
        padded = {name: np.concatenate([estimate, np.full((1, length, 3), np.nan)])[rows] for name, estimate in found.items()}
        blended = blend_by_probes(padded, np.concatenate([truth, np.full((1, length, 3), np.nan)])[rows])
        for gap, values in zip(gaps, blended):
            self.write(slice(gap.start, gap.stop), gap.column, values, Provenance.MIDPOINT)
        self.limit_gaps_stretch(gaps)

    def probe_gaps(self, gaps: list[Gap]) -> list[list[Gap]]:
        """Per gap, same-length gaps with known truth: same frames in the nearest neighbours, nearby frames in this trace."""
        pad, n_each = self.params.context, (self.params.n_probes + 1) // 2
        columns, starts = np.array([g.column for g in gaps]), np.array([g.start for g in gaps])
        length = gaps[0].length
        lo, hi = starts - 1 - pad, starts + length + pad
        inside = (lo >= 0) & (hi < self.n_frames)
        neighbours = np.where(inside[:, None], self.neighbour_table(columns, lo, hi)[:, :n_each], -1)
        # own-trace probes sit a gap length away, so the gap itself does not bend their splines
        own = starts[:, None] + np.array([-1 - 2 * length, 1 + 2 * length, -2 - 3 * length, 2 + 3 * length])
        first, last = own - 1 - pad, own + length + pad
        fits = (first >= 0) & (last < self.n_frames)
        fits &= self.is_present(columns[:, None], np.clip(first, 0, self.n_frames), np.clip(last, 0, self.n_frames - 1))
        probes = []
        for gap, mates, starts_own, fit in zip(gaps, neighbours, own, fits):
            found = [Gap(int(n), gap.start, gap.stop) for n in mates if n >= 0]
            found += [Gap(gap.column, int(start), int(start) + length) for start in starts_own[fit]]
            probes.append(found[: self.params.n_probes])
        return probes

    def rigid_estimates(self, columns: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
        """(B, L, 3): the three nearest rope markers as a local rigid body (Kabsch fit), from both gap ends, blended.

        The marker's offset from the donors' centroid at each gap end is turned
        with the donors' best-fit rotation into every gap frame (the
        rigid-body fill of Vicon/Qualisys, here one candidate among the others).
        NaN for members with fewer than three donors present.
        """
        k, e = starts - 1, starts + length
        donors = self.neighbour_table(columns, k, e)[:, :3]
        p = self.positions
        rows = starts[:, None] + np.arange(length)
        cloud = p[rows[:, :, None], np.maximum(donors, 0)[:, None, :]]  # (B, L, 3, 3)
        centre = cloud.mean(axis=2)
        weight = (np.arange(1, length + 1) / (length + 1))[:, None]
        ends = np.stack([k, e])  # (2, B): both gap ends at once
        reference = p[ends[:, :, None], np.maximum(donors, 0)]  # (2, B, 3, 3)
        ref_centre = reference.mean(axis=2)
        turned = _rotate_by_triangles((reference - ref_centre[:, :, None])[:, :, None], cloud - centre[:, :, None],
                                      (p[ends, columns] - ref_centre)[:, :, None])  # (2, B, L, 3)
        estimate = (1 - weight) * (centre + turned[0])
        estimate += weight * (centre + turned[1])
        estimate[(donors < 0).any(axis=1)] = np.nan
        return estimate

    def pca_estimates(self, columns: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
        """(B, L, 3) from the joint motion of the rope's markers present over each gap (:func:`pca_fill`), NaN where not possible."""
        estimate = np.full((len(columns), length, 3), np.nan)
        # the rope's recent joint motion, not the whole session's: patterns change over a capture
        reach = max(3 * length, 100)
        window = np.arange(-reach, length + reach)
        rope_index = self.rope_of[columns]
        mates = self.rope_columns[rope_index]  # (B, K) the rope's traces, -1 padded
        target = self.order[columns]
        included = (mates >= 0) & self.is_present(np.maximum(mates, 0), starts[:, None], starts[:, None] + length - 1)
        included[np.arange(len(columns)), target] = True
        members = np.nonzero(included.sum(axis=1) >= 3)[0]  # the target and at least two donors
        if not len(members):
            return estimate
        # members at the same frames of one rope (a gap and its neighbour probes) share one window; every rope's
        # windows go in one batch
        keys, window_of = np.unique(rope_index[members] * self.n_frames + starts[members], return_inverse=True)
        window_rope, window_start = np.divmod(keys, self.n_frames)
        rows = window_start[:, None] + window
        windows = self.rope_positions[window_rope[:, None], np.clip(rows, 0, self.n_frames - 1)]  # (n, W, K, 3)
        windows[(rows < 0) | (rows >= self.n_frames)] = np.nan
        estimate[members] = _pca_fill_batch(windows, window_of.ravel(), target[members], included[members], reach,
                                            reach + length)
        return estimate

    def held_splines(self, columns: np.ndarray, starts: np.ndarray, length: int, degrees: tuple[int, ...] = (3,)) -> np.ndarray:
        """(D, B, L, 3): per member, splines of ``degrees`` through its column's present samples near the gap, skipping the gap's frames.

        The samples within ``2 L + 2 context`` frames of the gap count, at most
        :data:`SPLINE_KNOTS` on each side; members whose known frames lie
        alike share the spline weights. A spline of a degree above 3 is NaN
        for members with fewer than ``(degree + 1) / 2`` samples on a side:
        there its end conditions, not samples, would bound the gap, and a
        high degree extrapolates wildly (metres off over a long gap at the
        start of a take); the probes, with samples all round, would not show it.
        """
        reach = 2 * length + 2 * self.params.context
        offsets = np.arange(-reach, length + reach)
        rows = starts[:, None] + offsets
        inside = (rows >= 0) & (rows < self.n_frames)
        known = inside & self.present[np.clip(rows, 0, self.n_frames - 1), columns[:, None]]
        known[:, reach : reach + length] = False
        before = np.cumsum(known[:, reach - 1 :: -1], axis=1)[:, ::-1] <= SPLINE_KNOTS
        after = np.cumsum(known[:, reach + length :], axis=1) <= SPLINE_KNOTS
        known[:, :reach] &= before
        known[:, reach + length :] &= after
        packed = np.ascontiguousarray(np.packbits(known, axis=1))
        _, first, which = np.unique(packed.view(f"V{packed.shape[1]}").ravel(), return_index=True, return_inverse=True)
        splines = np.empty((len(degrees), len(columns), length, 3))
        n_side = np.minimum(known[:, :reach].sum(axis=1), known[:, reach + length :].sum(axis=1))
        for index, member in enumerate(first):
            members = np.nonzero(which.ravel() == index)[0]
            frames = tuple(offsets[known[member]].tolist())
            values = self.positions[starts[members, None] + np.array(frames), columns[members, None]]  # (G, n, 3)
            # all degrees in one product: their weights stacked along the frames
            weights = np.concatenate([_spline_weights(frames, length, degree) for degree in degrees])
            splines[:, members] = np.swapaxes(_interpolate(weights, values).reshape(len(members), len(degrees), length, 3), 0, 1)
        for slot, degree in enumerate(degrees):
            if degree > 3:
                splines[slot, n_side < (degree + 1) // 2] = np.nan
        return splines

    def spline_estimates(self, columns: np.ndarray, starts: np.ndarray, length: int) -> dict[str, np.ndarray]:
        """The marker's own cubic and quintic splines, and the cubic corrected by its neighbours; (B, L, 3) each.

        A spline held across the same frames of each neighbour misses that
        neighbour's true path by a residual; neighbours on a rope move
        together, so the mean of those residuals is added to the marker's
        spline (NaN for members with no neighbour present near the gap;
        :func:`fit_neighbour_share` later takes the share the probes support).
        The quintic spline is continuous in acceleration and jerk as well
        (3.6: "velocity or acceleration"): closer than the cubic over short
        gaps in smooth motion, further where the samples are noisy -- the
        probes tell which.
        """
        reach = 2 * length + 2 * self.params.context
        donors = self.neighbour_table(columns, starts - reach, starts + length + reach - 1)[:, :2]
        donor_members, donor_slots = np.nonzero(donors >= 0)
        cubic, quintic = self.held_splines(np.concatenate([columns, donors[donor_members, donor_slots]]),
                                           np.concatenate([starts, starts[donor_members]]), length, (3, 5))
        own, held = cubic[: len(columns)], cubic[len(columns) :]
        rows = starts[donor_members, None] + np.arange(length)
        residuals = np.zeros(donors.shape + (length, 3))
        residuals[donor_members, donor_slots] = self.positions[rows, donors[donor_members, donor_slots, None]] - held
        n_donors = (donors >= 0).sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            corrected = own + residuals.sum(axis=1) / n_donors[:, None, None]
        return {"spline": own, "spline+neighbours": corrected, "quintic": quintic[: len(columns)]}

    def neighbour_estimates(self, columns: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
        """(B, L, 3): eq. 3.5 distances to two neighbours and a direction splined in a transported frame.

        The offset of the marker from neighbour ``a`` is expressed in a frame
        whose first axis points from ``a`` to ``b`` and whose other axes are
        carried along by parallel transport, so the rope's own swinging is
        taken out; those local coordinates and the two distances change
        slowly and are interpolated by cubic splines through ``context``
        known frames on each side, then the marker is put on the circle of
        the interpolated distances around ``a`` and ``b`` (eq. 3.5, 3.8).
        NaN for members with fewer than two neighbours present over the gap.
        """
        k, e = starts - 1, starts + length
        reach = self.params.context - 1
        lo, hi = np.maximum(k - reach, 0), np.minimum(e + reach, self.n_frames - 1)
        for i in np.nonzero(~(self.is_present(columns, lo, k) & self.is_present(columns, e, hi)))[0]:
            lo[i] = self.run_start(int(columns[i]), int(k[i]), reach)
            hi[i] = self.run_stop(int(columns[i]), int(e[i]), reach) - 1
        table = self.neighbour_table(columns, lo, hi)
        few = table[:, 1] < 0
        table[few] = self.neighbour_table(columns[few], k[few], e[few])
        lo[few], hi[few] = k[few], e[few]
        estimate = np.full((len(columns), length, 3), np.nan)
        p = self.positions
        contexts = (k - lo) * (reach + 1) + (hi - e)  # known frames before and after the gap beyond its ends
        for context in np.unique(contexts[table[:, 1] >= 0]):
            before, after = divmod(int(context), reach + 1)
            members = np.nonzero((contexts == context) & (table[:, 1] >= 0))[0]
            frames = lo[members, None] + np.arange(length + 2 + before + after)
            a = p[frames, table[members, 0, None]]
            b = p[frames, table[members, 1, None]]
            m = p[frames, columns[members, None]]
            axes = _unit(b - a)
            seed = np.eye(3)[np.argmin(np.abs(axes[:, 0]), axis=-1)]
            side = _unit(_transport(seed, axes))
            frame = np.stack([axes, side, np.cross(axes, side)], axis=-2)  # (G, T, 3, 3) rows = axes
            known = np.r_[0 : before + 1, length + before + 1 : length + before + after + 2]
            gap = np.arange(before + 1, before + 1 + length)
            offset = m[:, known] - a[:, known]
            local = np.einsum("gtij,gtj->gti", frame[:, known], offset)
            dist_a = norms(offset)
            dist_b = norms(m[:, known] - b[:, known])
            curves = _interpolate(_spline_weights(tuple((known - before - 1).tolist()), length),
                                  np.concatenate([local, dist_a[..., None], dist_b[..., None]], axis=-1))
            toward = np.einsum("gtji,gtj->gti", frame[:, gap], curves[..., :3])
            estimate[members] = _circle_points(a[:, gap], b[:, gap], curves[..., 3], curves[..., 4], toward)
        return estimate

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
        """Hold the offset from the known end to the midpoint of the two neighbours of an interior marker, else
        to the nearest neighbour (or the position, with none).

        Between two neighbours a marker bends off their midpoint by little,
        while its offset to one neighbour is a whole segment that turns as the
        rope swings (dangling-ropes seed 42: a middle marker lost for the last
        6 s was extrapolated 9-20 cm off, too far for 3.4.4 to find it again).
        """
        known = gap.stop if gap.start == 0 else gap.start - 1
        first, last = min(known, gap.start), max(known, gap.stop - 1)
        neighbours = self.neighbours(gap.column, first, last)
        rope = self.structure.ropes[self.rope_of[gap.column]]
        sides = [int(m) for m in self.mates[gap.column, :2]]
        if gap.column in (rope[0], rope[-1]) or not set(sides) <= set(neighbours):
            sides = neighbours[:1]
        p = self.positions
        rows = slice(gap.start, gap.stop)
        if sides:
            offset = p[known, gap.column] - p[known, sides].mean(axis=0)
            self.write(rows, gap.column, p[rows][:, sides].mean(axis=1) + offset, Provenance.EXTRAPOLATED)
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
    included = np.ones((1, positions.shape[1]), bool)
    return _pca_fill_batch(positions[None], np.array([0]), np.array([column]), included, start, stop, variance)[0]


def _pca_fill_batch(windows: np.ndarray, window_of: np.ndarray, target: np.ndarray, included: np.ndarray,
                    start: int, stop: int, variance: float = 0.99) -> np.ndarray:
    """:func:`pca_fill` of a batch: marker ``target[g]`` of ``windows[window_of[g]]`` over frames ``start:stop``.

    Parameters
    ----------
    windows : (N, F, M, 3) float
        Metres, NaN where missing (in all of x, y, z). Frames ``start:stop``
        count as missing for every target, whatever they hold, so the
        members of a window can be different markers held back over the
        same frames.
    window_of : (G,) int
        Each member's window.
    target : (G,) int
    included : (G, M) bool
        The markers that take part (the target among them); the others are ignored.
    start, stop : int
    variance : float

    Returns
    -------
    (G, stop - start, 3) float64, NaN for a member with fewer than 3 frames where all its markers are present.
    """
    n_windows, n_frames, n_markers, _ = windows.shape
    n_batch = len(target)
    members = np.arange(n_batch)
    missing = np.isnan(windows[..., 0])  # (N, F, M)
    complete = ~(missing[window_of] @ included[:, :, None])[..., 0]  # (G, F): no included marker missing
    complete[:, start:stop] = False
    n_complete = complete.sum(axis=1)
    # moments over the complete frames as matrix products, about the first sample of each marker (so no precision
    # is lost to the distance from the origin, and a coordinate that never moves has exactly zero spread)
    origin = np.nan_to_num(windows[np.arange(n_windows)[:, None], np.argmax(~missing, axis=1), np.arange(n_markers)])  # (N, M, 3)
    shifted = windows - origin[:, None]
    shifted[missing] = 0.0
    shifted = shifted.reshape(n_windows, n_frames, n_markers * 3)
    # members of a window usually share their complete frames, and then their moments: one set per distinct case
    firsts = np.unique(window_of, return_index=True)[1]
    own = ~(complete == complete[firsts[window_of]]).all(axis=1)
    set_of = np.where(own, n_windows + np.cumsum(own) - 1, window_of)
    set_shifted = np.concatenate([shifted, shifted[window_of[own]]]) if own.any() else shifted  # (S, F, 3M)
    set_frames = np.concatenate([complete[firsts], complete[own]]).astype(np.float64)[:, None, :]  # (S, 1, F)
    set_count = np.maximum(set_frames.sum(axis=2), 1.0)  # (S, 1)
    set_mean = (set_frames @ set_shifted)[:, 0] / set_count  # (S, 3M)
    set_covariance = ((np.swapaxes(set_shifted, 1, 2) * set_frames) @ set_shifted / set_count[:, :, None]
                      - set_mean[:, :, None] * set_mean[:, None, :])
    first_moment, covariance = set_mean[set_of], set_covariance[set_of]
    std = np.sqrt(np.maximum(np.diagonal(covariance, axis1=1, axis2=2), 0.0))
    std = np.where(std > 0, std, 1.0)
    coords = np.repeat(included, 3, axis=1)  # (G, 3M)
    # each marker's mean distance to the target over the frames both are present; the median over the
    # included others sets the scale of the weights
    distance = _mean_distances_to_target(windows, window_of, target, start, stop)  # (G, M)
    others = included & (np.arange(n_markers) != target[:, None]) & ~np.isnan(distance)
    ranked = np.sort(np.where(others, distance, np.inf), axis=1)
    n_others = np.maximum(others.sum(axis=1), 1)
    middle = 0.5 * (ranked[members, (n_others - 1) // 2] + ranked[members, n_others // 2])
    scale = np.maximum(middle, 1e-9)
    weights = np.where(coords, np.repeat(1.0 / (1.0 + (distance / scale[:, None]) ** 2), 3, axis=1), 0.0)
    factor = weights / std  # (G, 3M): coordinates are centred, divided by their spread and weighted
    scatter = covariance * (n_complete[:, None, None] * factor[:, :, None] * factor[:, None, :])
    # principal axes from the eigenvectors of the (3M, 3M) scatter matrix: same as an SVD of the frames, far cheaper
    eigenvalues, eigenvectors = np.linalg.eigh(scatter)
    eigenvalues, components = np.maximum(eigenvalues[:, ::-1], 0.0), eigenvectors[:, :, ::-1]  # columns = axes
    share = np.cumsum(eigenvalues, axis=1) / np.maximum(eigenvalues.sum(axis=1), 1e-300)[:, None]
    missing_coords = 3 * target[:, None] + np.arange(3)  # (G, 3)
    pick = (members[:, None], missing_coords)
    known = coords.copy()
    known[pick] = False
    n_keep = np.minimum((share < variance).sum(axis=1) + 1, known.sum(axis=1))
    kept = np.arange(int(n_keep.max())) < n_keep[:, None]  # (G, K)
    basis = np.where(kept[:, None, :], components[:, :, : kept.shape[1]], 0.0)  # (G, 3M, K)
    # least squares of the scores on the known coordinates (zero rows: the target's and the excluded markers'
    # coordinates; zero columns: beyond a member's own components). The kept axes are orthonormal, so the normal
    # matrix is I - T^T T with T their (3, K) target rows, and by Woodbury's identity the fill T scores is
    # (I - T T^T)^-1 T (axes^T data): a 3 x 3 solve. Where that is near singular (an axis almost wholly in the
    # target's own coordinates) the least squares proper, by pseudo-inverse, settles it.
    gap_data = np.where(known[:, None, :], (shifted[window_of, start:stop] - first_moment[:, None]) * factor[:, None], 0.0)
    projected = np.swapaxes(basis, 1, 2) @ np.swapaxes(gap_data, 1, 2)  # (G, K, L)
    rows = basis[pick]  # (G, 3, K)
    normal = np.eye(3) - rows @ np.swapaxes(rows, 1, 2)
    steady = np.linalg.det(normal) > 1e-9
    fill = np.empty((n_batch, 3, stop - start))
    fill[steady] = np.linalg.solve(normal[steady], rows[steady] @ projected[steady])
    unsteady = ~steady
    if unsteady.any():
        design = np.where(known[unsteady, :, None], basis[unsteady], 0.0)
        fill[unsteady] = rows[unsteady] @ (np.linalg.pinv(design, rtol=None) @ np.swapaxes(gap_data[unsteady], 1, 2))
    fill = np.swapaxes(fill, 1, 2)  # (G, L, 3)
    estimate = fill / factor[pick][:, None] + first_moment[pick][:, None] + origin.reshape(n_windows, -1)[window_of][pick][:, None]
    estimate[n_complete < 3] = np.nan
    return estimate


@njit(cache=True)
def _mean_distances_to_target(windows, window_of, target, start, stop):
    """(G, M): each marker's mean distance to member ``g``'s target over the frames of its window, outside
    ``start:stop``, where both are present; NaN where they never are (frames summed in order, as numpy's
    reduction over them would)."""
    n_frames, n_markers = windows.shape[1], windows.shape[2]
    distance = np.empty((len(target), n_markers))
    total = np.empty(n_markers)
    count = np.empty(n_markers, dtype=np.int64)
    for g in range(len(target)):
        window, marker = windows[window_of[g]], target[g]
        total[:] = 0.0
        count[:] = 0
        for f in range(n_frames):
            if start <= f < stop:
                continue
            x, y, z = window[f, marker, 0], window[f, marker, 1], window[f, marker, 2]
            for m in range(n_markers):
                dx, dy, dz = window[f, m, 0] - x, window[f, m, 1] - y, window[f, m, 2] - z
                d = np.sqrt(dx * dx + dy * dy + dz * dz)
                if not np.isnan(d):
                    total[m] += d
                    count[m] += 1
        for m in range(n_markers):
            distance[g, m] = total[m] / count[m] if count[m] else np.nan
    return distance


def motion_ranges(positions: np.ndarray) -> np.ndarray:
    """(M,) float: diagonal of each trace's bounding box over its present samples, metres (0 if empty)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN traces give NaN, mapped to 0 below
        extent = np.nanmax(positions, axis=0) - np.nanmin(positions, axis=0)
    return np.nan_to_num(norms(extent), nan=0.0)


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
        ``small_gap``, or no usable neighbour), ``MIDPOINT`` (eq. 3.5-3.8, and
        the constrained variant's probe-weighted blend of rope and spline
        estimates, 3.6) or ``EXTRAPOLATED`` (before the first or after
        the last sample of a trace). A trace with no sample at all stays empty.
    """
    filler = _GapFiller(traces, structure, params)
    # thousands of tiny factorisations: BLAS threads only add overhead (3x slower on a shared 2-core machine)
    with threadpool_limits(limits=1, user_api="blas"):
        filler.fill_all(order_gaps(find_gaps(traces.present), traces.positions))
    # each gap was held to its neighbours as they were when it was filled; a neighbour filled later
    # (two markers lost together, at a rope's end) may still leave their segment stretched
    limit_stretch(filler.positions, filler.present & ~traces.present, structure, params.max_stretch)
    return traces.replace(positions=filler.positions, provenance=filler.provenance)
