"""Inextensible ropes and ribbons by position-based dynamics (PBD), vectorised over all particles.

The rigs need plausible, not exact, rope motion, but it must honour the one
assumption the dissertation's tracker makes: "the rope does not stretch"
(3.4). A rope is a chain of equal-mass particles joined by distance
constraints; a ribbon is a ladder of two chains with rungs and diagonals.
Each frame is split into ``substeps`` small steps (Mueller et al.,
"Position Based Dynamics", 2007, with the small steps of Macklin et al.,
SCA 2019): a Verlet-style prediction under gravity, linear air drag and any
driving acceleration, then contacts with the colliders (floor, bars, a
moving stick, the actor's trunk, other ropes: :class:`RopeContacts`) and an
exact projection onto the length constraints
(:class:`FastProjection`), the velocity being the change of position.
Segments stay within 1e-4 of their rest length.

Kinematic particles (pinned ends, hands, a wand tip) have zero inverse mass
and follow a given path. Before frame 0 the system settles with strong drag
and frozen kinematics, so a scene's stationary prefix really is at rest.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from scipy.linalg import solve_banded
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import reverse_cuthill_mckee
from scipy.spatial import cKDTree

from nrusd.errors import ParameterError, require

GRAVITY = 9.81  # m/s^2


@dataclass(frozen=True)
class SimParams:
    """Integrator settings of :func:`simulate_particles`."""

    substeps: int = 8  # per 10 ms frame: a 3 m/s stick moves 4 mm per step, less than its 17 mm contact radius
    iterations: int = 2  # contact + projection rounds per substep
    settle_substeps: int = 2  # per frame while settling: exact projection keeps large steps stable
    drag: float = 0.3  # 1/s linear air drag rate c/m; a 1 cm cotton rope (~50 g/m) loses little to air
    settle_drag: float = 8.0  # 1/s drag while settling into the rest pose before frame 0
    settle_seconds: float = 2.0  # s of settling so the stationary prefix starts at rest
    particle_radius: float = 0.005  # m, half a 1 cm rope: contact distance to colliders

    def __post_init__(self) -> None:
        require(int(self.substeps) == self.substeps and self.substeps >= 1, ParameterError,
                f"substeps must be an integer >= 1, got {self.substeps!r}")
        for name in ("iterations", "settle_substeps"):
            value = getattr(self, name)
            require(int(value) == value and value >= 1, ParameterError,
                    f"{name} must be an integer >= 1, got {value!r}")
        for name in ("drag", "settle_drag", "settle_seconds", "particle_radius"):
            value = getattr(self, name)
            require(np.isfinite(value) and value >= 0, ParameterError, f"{name} must be >= 0, got {value!r}")


# ---------------------------------------------------------------- colliders


@dataclass(frozen=True)
class Ground:
    """The floor ``y = height``."""

    height: float = 0.0

    def resolve(self, positions: np.ndarray, time: float, radius: float) -> None:
        np.maximum(positions[:, 1], self.height + radius, out=positions[:, 1])


@dataclass(frozen=True)
class Box:
    """A static axis-aligned box (a support beam); particles inside leave by the nearest face."""

    centre: tuple[float, float, float]
    half_extents: tuple[float, float, float]

    def resolve(self, positions: np.ndarray, time: float, radius: float) -> None:
        local = positions - np.asarray(self.centre)
        reach = np.asarray(self.half_extents) + radius
        depth = reach - np.abs(local)  # > 0 on all axes means inside
        inside = np.all(depth > 0, axis=1)
        if not inside.any():
            return
        rows = np.nonzero(inside)[0]
        axis = np.argmin(depth[rows], axis=1)
        side = np.where(local[rows, axis] >= 0, 1.0, -1.0)
        positions[rows, axis] = np.asarray(self.centre)[axis] + side * reach[axis]


@dataclass(frozen=True)
class Capsule:
    """A segment with radius whose end points may move (a stick, a bar).

    ``ends(time) -> ((3,), (3,))`` gives the end points in metres at ``time`` seconds.
    """

    ends: Callable[[float], tuple[np.ndarray, np.ndarray]]
    radius: float

    def resolve(self, positions: np.ndarray, time: float, radius: float) -> None:
        a, b = (np.asarray(end, dtype=np.float64) for end in self.ends(time))
        axis = b - a
        t = np.clip((positions - a) @ axis / max(axis @ axis, 1e-12), 0.0, 1.0)
        nearest = a + t[:, None] * axis
        offset = positions - nearest
        distance = np.linalg.norm(offset, axis=1)
        reach = self.radius + radius
        hit = distance < reach
        if not hit.any():
            return
        # a particle exactly on the axis is pushed straight up, any direction would do
        direction = np.where(distance[hit, None] > 1e-12, offset[hit] / np.maximum(distance[hit, None], 1e-12),
                             np.array([0.0, 1.0, 0.0]))
        positions[hit] = nearest[hit] + direction * reach


class RopeContacts:
    """Ropes do not pass through each other: segment-segment contacts between chains.

    Candidate pairs come from a ``cKDTree`` over segment midpoints; the
    closest points of two segments are found as in Ericson, *Real-Time
    Collision Detection* (2005), 5.1.9, and pushed apart to twice the particle
    radius, the push shared by the four end points by their barycentric
    weights (PBD's generalised inverse mass, all masses equal; pins are
    restored afterwards). Corrections on a particle from several contacts
    are averaged (Jacobi). Segments of the same chain closer than
    ``min_separation`` links apart never collide.

    Parameters
    ----------
    segments : (S, 2) int
        Particle pairs of the chain links that collide.
    chain : (S,) int
        Chain of each segment.
    index : (S,) int
        Position of each segment along its chain.
    """

    def __init__(self, segments: np.ndarray, chain: np.ndarray, index: np.ndarray, min_separation: int = 3) -> None:
        self.segments = np.asarray(segments, dtype=np.int64)
        self.chain = np.asarray(chain, dtype=np.int64)
        self.index = np.asarray(index, dtype=np.int64)
        self.min_separation = min_separation

    def resolve(self, positions: np.ndarray, time: float, radius: float) -> None:
        start, end = positions[self.segments[:, 0]], positions[self.segments[:, 1]]
        reach = np.linalg.norm(end - start, axis=1).max(initial=0.0) + 2 * radius
        pairs = cKDTree(0.5 * (start + end)).query_pairs(reach, output_type="ndarray")
        if len(pairs) == 0:
            return
        a, b = pairs[:, 0], pairs[:, 1]
        apart = (self.chain[a] != self.chain[b]) | (np.abs(self.index[a] - self.index[b]) >= self.min_separation)
        a, b = a[apart], b[apart]
        if len(a) == 0:  # the usual case: only neighbours along a chain are near each other
            return
        p1, d1, p2, d2 = start[a], end[a] - start[a], start[b], end[b] - start[b]
        s, t = _closest_segment_parameters(p1, d1, p2, d2)
        gap = (p1 + s[:, None] * d1) - (p2 + t[:, None] * d2)
        distance = np.linalg.norm(gap, axis=1)
        hit = distance < 2 * radius
        if not hit.any():
            return
        a, b, s, t, gap, distance = a[hit], b[hit], s[hit], t[hit], gap[hit], distance[hit]
        normal = gap / np.maximum(distance, 1e-12)[:, None]
        weights = np.stack([1 - s, s, -(1 - t), -t], axis=1)  # signed: segment a moves along +normal
        scale = (2 * radius - distance) / np.sum(weights**2, axis=1)
        particles = np.concatenate([self.segments[a], self.segments[b]], axis=1).ravel()
        pushes = (weights * scale[:, None])[..., None] * normal[:, None, :]
        total = np.zeros_like(positions)
        np.add.at(total, particles, pushes.reshape(-1, 3))
        count = np.bincount(particles, minlength=len(positions))
        moved = count > 0
        positions[moved] += total[moved] / count[moved, None]


def _closest_segment_parameters(p1, d1, p2, d2) -> tuple[np.ndarray, np.ndarray]:
    """Parameters (s, t) in [0, 1] of the closest points of segments p1 + s d1 and p2 + t d2 (Ericson 5.1.9)."""
    r = p1 - p2
    a = np.einsum("ij,ij->i", d1, d1)
    e = np.einsum("ij,ij->i", d2, d2)
    b = np.einsum("ij,ij->i", d1, d2)
    c = np.einsum("ij,ij->i", d1, r)
    f = np.einsum("ij,ij->i", d2, r)
    denominator = a * e - b * b
    safe_a, safe_e = np.maximum(a, 1e-18), np.maximum(e, 1e-18)
    s = np.where(denominator > 1e-18, np.clip((b * f - c * e) / np.maximum(denominator, 1e-18), 0, 1), 0.0)
    t = (b * s + f) / safe_e
    s = np.where(t < 0, np.clip(-c / safe_a, 0, 1), np.where(t > 1, np.clip((b - c) / safe_a, 0, 1), s))
    return s, np.clip(t, 0, 1)


Collider = Ground | Box | Capsule | RopeContacts


# ---------------------------------------------------------------- constraints


def chain_constraints(first: int, n_nodes: int) -> np.ndarray:
    """(n_nodes - 1, 2) links of a chain of particles ``first .. first + n_nodes - 1``."""
    nodes = np.arange(first, first + n_nodes)
    return np.stack([nodes[:-1], nodes[1:]], axis=1)


def ladder_constraints(left: int, right: int, n_nodes: int) -> np.ndarray:
    """Links of a ribbon made of two chains: rails, rungs and one diagonal per quad (shear).

    One diagonal per quad, alternating, makes the strip minimally rigid in its
    plane (2 P - 3 links); both diagonals would be redundant there and make
    the projection's system singular for a flat ribbon.
    """
    k = np.arange(n_nodes)
    rails = np.concatenate([chain_constraints(left, n_nodes), chain_constraints(right, n_nodes)])
    rungs = np.stack([left + k, right + k], axis=1)
    even = k[:-1] % 2 == 0
    diagonals = np.where(even[:, None], np.stack([left + k[:-1], right + k[1:]], axis=1),
                         np.stack([right + k[:-1], left + k[1:]], axis=1))
    return np.concatenate([rails, rungs, diagonals])


class FastProjection:
    """Exact inextensibility by fast projection (Goldenthal et al., "Efficient Simulation of Inextensible Cloth", 2007).

    Each Newton step linearises all distance constraints ``C = |x_j - x_i| - L``
    together and solves ``(J W J^T) lambda = C`` for the correction
    ``dx = -W J^T lambda`` (W = inverse masses). Plain Gauss-Seidel PBD
    converges too slowly along a long chain: on dangling-ropes, 16 substeps
    of 2 passes let a struck 1 m rope stretch by 6 %, 32 substeps still by
    3 %; two or three Newton steps reach 1e-4. ``J W J^T`` couples constraints
    that share a particle, so after a reverse Cuthill-McKee ordering it is
    banded (tridiagonal for a chain) and ``scipy.linalg.solve_banded`` solves it.
    """

    def __init__(self, constraints: np.ndarray, rest_lengths: np.ndarray, inverse_mass: np.ndarray) -> None:
        self.pairs = np.asarray(constraints, dtype=np.int64)
        self.rest = np.asarray(rest_lengths, dtype=np.float64)
        n_constraints = len(self.pairs)
        # incidences (constraint, particle, sign): the rows of J are -n at i and +n at j
        self.inc_constraint = np.repeat(np.arange(n_constraints), 2)
        self.inc_particle = self.pairs.ravel()
        signs = np.tile([-1.0, 1.0], n_constraints)
        self.inc_weight = signs * inverse_mass[self.inc_particle]
        # J W J^T entry (a, b) sums w_p s_a s_b (n_a . n_b) over the free particles p that a and b share
        by_particle: dict[int, list[tuple[int, float]]] = {}
        for c, p, sign in zip(self.inc_constraint, self.inc_particle, signs):
            if inverse_mass[p] > 0:
                by_particle.setdefault(int(p), []).append((int(c), float(sign)))
        a, b, factor = [], [], []
        for p, incident in by_particle.items():
            for ca, sa in incident:
                for cb, sb in incident:
                    a.append(ca)
                    b.append(cb)
                    factor.append(inverse_mass[p] * sa * sb)
        a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
        self.a, self.b, self.factor = a, b, np.asarray(factor)
        pattern = csr_matrix((np.ones(len(a)), (a, b)), shape=(n_constraints, n_constraints))
        self.order = reverse_cuthill_mckee(pattern, symmetric_mode=True)
        rank = np.empty(n_constraints, np.int64)
        rank[self.order] = np.arange(n_constraints)
        self.band = int(np.max(np.abs(rank[a] - rank[b]), initial=0))
        # flat index of each (a, b) entry in solve_banded's (2 band + 1, C) layout
        self.flat = (self.band + rank[a] - rank[b]) * n_constraints + rank[b]
        self.n_constraints = n_constraints

    def project(self, positions: np.ndarray, max_steps: int = 4, tolerance: float = 1e-4) -> None:
        """Move ``positions (P, 3)`` in place until every relative length error is below ``tolerance``."""
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        n = self.n_constraints
        for _ in range(max_steps):
            delta = positions[j] - positions[i]
            length = np.linalg.norm(delta, axis=1)
            error = length - self.rest
            if np.max(np.abs(error) / self.rest, initial=0.0) < tolerance:
                return
            direction = delta / np.maximum(length, 1e-12)[:, None]
            values = self.factor * np.einsum("ij,ij->i", direction[self.a], direction[self.b])
            banded = np.bincount(self.flat, weights=values, minlength=(2 * self.band + 1) * n).reshape(-1, n)
            banded[self.band] += 1e-12  # a constraint between two kinematic particles has no row
            lam = np.empty(n)
            lam[self.order] = solve_banded((self.band, self.band), banded, error[self.order])
            step = (self.inc_weight * lam[self.inc_constraint])[:, None] * direction[self.inc_constraint]
            for axis in range(3):
                positions[:, axis] -= np.bincount(self.inc_particle, weights=step[:, axis], minlength=len(positions))


# ---------------------------------------------------------------- integrator


def simulate_particles(
    initial: np.ndarray,
    constraints: np.ndarray,
    rest_lengths: np.ndarray,
    *,
    kinematic: np.ndarray,
    kinematic_path: Callable[[float], np.ndarray],
    n_frames: int,
    rate: float,
    colliders: Sequence[Collider] = (),
    params: SimParams = SimParams(),
    drag: np.ndarray | float | None = None,
    acceleration: Callable[[float, np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """Run the particle system and return its state at every frame.

    Parameters
    ----------
    initial : (P, 3) float
        Start positions in metres (a rough guess is fine: the system first
        settles for ``params.settle_seconds`` with the kinematic particles at
        their time-0 positions).
    constraints : (C, 2) int
        Particle pairs kept at ``rest_lengths (C,)`` metres.
    kinematic : (Q,) int
        Particles that do not respond to forces (pinned or driven).
    kinematic_path : callable
        ``kinematic_path(time) -> (Q, 3)`` their positions at ``time`` seconds
        (frame ``i`` is at ``i / rate``).
    colliders : sequence of Ground, Box or Capsule
    drag : float or (P,) float, optional
        Per-particle linear drag rate in 1/s (default ``params.drag``).
    acceleration : callable, optional
        ``acceleration(time, positions, velocities) -> (P, 3)`` m/s^2 of external
        forces besides gravity and drag (not applied while settling).

    Returns
    -------
    (n_frames, P, 3) float64
        Positions at frames ``0 .. n_frames - 1``.
    """
    positions = np.array(initial, dtype=np.float64)
    n_particles = len(positions)
    constraints = np.asarray(constraints, dtype=np.int64)
    rest_lengths = np.asarray(rest_lengths, dtype=np.float64)
    require(constraints.shape == (len(rest_lengths), 2), ParameterError, "need one rest length per constraint")
    inverse_mass = np.ones(n_particles)
    inverse_mass[kinematic] = 0.0  # equal masses: the mass per length cancels out of PBD
    is_free = inverse_mass > 0
    projection = FastProjection(constraints, rest_lengths, inverse_mass)
    drag_rate = np.broadcast_to(np.asarray(params.drag if drag is None else drag, dtype=np.float64), (n_particles,))
    gravity = np.array([0.0, -GRAVITY, 0.0])
    velocity = np.zeros_like(positions)
    positions[kinematic] = kinematic_path(0.0)

    def step(time: float, dt: float, damping: np.ndarray, driven: bool = True) -> None:
        nonlocal positions, velocity
        velocity[is_free] += gravity * dt
        if driven and acceleration is not None:
            velocity[is_free] += acceleration(time, positions, velocity)[is_free] * dt
        velocity *= damping[:, None]
        predicted = positions + velocity * dt
        predicted[kinematic] = kinematic_path(time + dt)
        # contacts first, inextensibility last: a rope squeezed between a stick and its pin
        # may touch the stick a little deeper for one substep, but it never stretches
        for _ in range(params.iterations):
            for collider in colliders:
                collider.resolve(predicted, time + dt, params.particle_radius)
            predicted[kinematic] = kinematic_path(time + dt)  # a pin wins over a contact
            projection.project(predicted)
        velocity = (predicted - positions) / dt
        positions = predicted

    dt = 1.0 / (rate * params.settle_substeps)
    settle_damping = np.exp(-np.maximum(drag_rate, params.settle_drag) * dt)
    for _ in range(int(round(params.settle_seconds * rate * params.settle_substeps))):
        step(-dt, dt, settle_damping, driven=False)  # time frozen just before 0: kinematics and colliders hold still
    velocity[:] = 0.0

    dt = 1.0 / (rate * params.substeps)
    damping = np.exp(-drag_rate * dt)  # exact decay of dv/dt = -c v over one step
    states = np.empty((n_frames, n_particles, 3))
    states[0] = positions
    for frame in range(1, n_frames):
        start = (frame - 1) / rate
        for sub in range(params.substeps):
            step(start + sub * dt, dt, damping)
        states[frame] = positions
    return states
