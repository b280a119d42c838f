"""Branch dynamics: a hierarchy of damped angular springs driven by aerodynamic drag.

The tree rigs sway with it (2.3, 2.5.3) and the wind chapter reuses it to
animate trees in a wind field (6.3.3, eq. 6.1: F_wind = m s'' + c s' + k s).

Model
-----
Every non-root node ``i`` is the end of a rigid segment from its parent
``p(i)``; the segment can turn about the joint at ``p(i)`` by two small angles
about axes perpendicular to its rest direction. A turn carries the whole
subtree, so the joints form a hierarchy: node ``j`` moves by
``sum_k a_k x (r_j - r_p(k))`` over the joints ``k`` on its path to the root.

* Stiffness: each joint is an elastic rod hinge, ``k = E I / l`` with
  ``I = pi r^4 / 4`` (discrete elastic rod of the branch's radius ``r`` and
  segment length ``l``).
* Mass: wood ``rho_wood pi r^2 l`` plus leaves on twigs, lumped at the nodes;
  the joint mass matrix is ``J^T M J``, so the joints are coupled as in a real
  branch (a parent's sway swings its children).
* Modes: ``K phi = omega^2 M phi`` (scipy.linalg.eigh); each mode gets the
  damping ratio ``zeta`` and is stepped exactly over a frame (zero-order hold
  of the force), so any capture rate is stable.
* Drag on every node: ``F = 1/2 rho_air C_d A |u - v| (u - v)`` with the
  node's velocity ``v`` (the wind relative to the moving branch, eq. 6.5) and
  the free wind ``u`` attenuated through the crown upstream:
  ``u = u_free exp(-a d / D)`` with ``d`` the crown depth upstream of the node
  along the wind and ``D`` the crown's full depth (the exponential in-canopy
  wind profile of Cionco 1965, attenuation coefficient ``a``), so the leeward
  side is sheltered.

Positions are rebuilt from the joint angles by rotating every segment
(Rodrigues), so segment lengths - marker distances along a branch - stay
exactly constant, as with the rigid linkages of 2.3.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse

from nrusd.errors import ParameterError, require
from nrusd.tree.model import TreeStructure

WindFunction = Callable[[float, np.ndarray], np.ndarray]  # (time s, (N, 3) points m) -> (N, 3) velocity m/s


@dataclass(frozen=True)
class BranchMaterial:
    """Biomechanical constants of a small broadleaf tree."""

    youngs_modulus: float = field(default=8.0e9, metadata={"help": "wood modulus of elasticity, Pa"})
    # green hardwood 6-12 GPa (Wood Handbook, FPL 2010, table 5-3a; Niklas 1992, Plant Biomechanics)
    wood_density: float = field(default=900.0, metadata={"help": "fresh wood density, kg/m^3"})  # Niklas 1992: 700-1100 green
    damping_ratio: float = field(default=0.08, metadata={"help": "modal damping ratio"})
    # Wytham pull-release fits: ~0.05 leafless (winter), ~0.12 in leaf (summer), Jackson et al. 2019
    drag_coefficient: float = field(default=0.5, metadata={"help": "drag coefficient of branches and leaves"})
    # foliated crowns 0.2-0.8, falling with speed as leaves reconfigure (Vollsinger et al. 2005)
    air_density: float = field(default=1.2, metadata={"help": "air density, kg/m^3"})  # 20 C at sea level
    leaf_area_per_length: float = field(default=0.06, metadata={"help": "one-sided leaf area per metre of twig, m^2/m"})
    leaf_mass_per_area: float = field(default=0.2, metadata={"help": "fresh leaf mass per area, kg/m^2"})
    # fresh LMA of broadleaves 0.1-0.3 kg/m^2 (dry 50-100 g/m^2 at ~60% water)
    twig_radius: float = field(default=0.004, metadata={"help": "branches thinner than this carry leaves, m"})
    shelter_coefficient: float = field(default=1.5, metadata={"help": "in-crown wind attenuation coefficient a"})
    # exponential canopy wind profile u = u_h exp(a (z/h - 1)), a = 1-4 (Cionco 1965; Inoue 1963)
    shelter_radius: float = field(default=0.25, metadata={"help": "lateral radius of the upstream shelter column, m"})
    max_frequency_share: float = field(default=0.25, metadata={"help": "modes above this share of the frame rate are dropped"})

    def __post_init__(self) -> None:
        for name in ("youngs_modulus", "wood_density", "drag_coefficient", "air_density", "twig_radius", "shelter_radius"):
            require(getattr(self, name) > 0, ParameterError, f"{name} must be positive, got {getattr(self, name)!r}")
        for name in ("leaf_area_per_length", "leaf_mass_per_area", "shelter_coefficient"):
            require(getattr(self, name) >= 0, ParameterError, f"{name} must be >= 0, got {getattr(self, name)!r}")
        require(0 < self.damping_ratio < 1, ParameterError, f"damping_ratio must be in (0, 1), got {self.damping_ratio}")
        require(0 < self.max_frequency_share <= 0.5, ParameterError,
                f"max_frequency_share must be in (0, 0.5], got {self.max_frequency_share}")


@dataclass(frozen=True)
class BranchModes:
    """The linearised hierarchy of springs of one tree, in modal form.

    Parameters
    ----------
    tree : TreeStructure
        Rest pose (metres); a node with zero radius is given the smallest positive radius.
    axes : (N, 2, 3) float64
        The two hinge axes of the joint that turns segment ``p(i) -> i`` (zero for the root).
    jacobian : (3 N, 2 N) float64
        Node displacement per joint angle (linearised, rad -> m); columns of the root are zero.
    mass : (N,) float64
        Lumped node mass, kg.
    area : (N,) float64
        Frontal area of branch and leaves lumped at each node, m^2.
    frequencies : (K,) float64
        Natural frequencies in Hz, ascending; ``frequencies[0]`` is the first sway mode.
    shapes : (2 N, K) float64
        Mass-normalised mode shapes in joint angles.
    material : BranchMaterial
    """

    tree: TreeStructure
    axes: np.ndarray
    jacobian: np.ndarray
    mass: np.ndarray
    area: np.ndarray
    frequencies: np.ndarray
    shapes: np.ndarray
    material: BranchMaterial

    @property
    def first_frequency(self) -> float:
        """First-mode sway frequency in Hz."""
        return float(self.frequencies[0])


@dataclass(frozen=True)
class SwayResult:
    """Motion of every tree node over a capture.

    Parameters
    ----------
    positions : (F, N, 3) float64
        Node positions in metres per frame.
    velocities : (F, N, 3) float64
        Node velocities in m/s (linearised).
    wind : (F, N, 3) float64
        Wind at each node after crown sheltering, m/s: what drove the tree.
    shelter : (N,) float64
        Attenuation factor of the free wind at each node, in (0, 1].
    """

    positions: np.ndarray
    velocities: np.ndarray
    wind: np.ndarray
    shelter: np.ndarray


def _segment_axes(tree: TreeStructure) -> np.ndarray:
    offsets = tree.nodes[1:] - tree.nodes[tree.parent[1:]]
    length = np.linalg.norm(offsets, axis=1, keepdims=True)
    require(bool(np.all(length > 0)), ParameterError, "tree has a zero-length segment (two nodes at one place)")
    direction = offsets / length
    helper = np.where((np.abs(direction[:, 1]) < 0.9)[:, None], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    first = np.cross(direction, helper)
    first /= np.linalg.norm(first, axis=1, keepdims=True)
    second = np.cross(direction, first)
    axes = np.zeros((tree.n_nodes, 2, 3))
    axes[1:, 0], axes[1:, 1] = first, second
    return axes


def ancestor_matrix(tree: TreeStructure) -> scipy.sparse.csr_matrix:
    """(N, N) sparse 0/1: ``A[j, k] = 1`` if joint ``k`` (a non-root node) is on the path from the root to ``j``."""
    rows, cols = [], []
    for node in range(1, tree.n_nodes):
        walker = node
        while walker > 0:
            rows.append(node)
            cols.append(walker)
            walker = tree.parent[walker]
    return scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(tree.n_nodes, tree.n_nodes))


def build_branch_modes(tree: TreeStructure, material: BranchMaterial | None = None, rate: float = 100.0) -> BranchModes:
    """Mass, stiffness and modes of the spring hierarchy of ``tree``.

    Parameters
    ----------
    tree : TreeStructure
        Rest pose; radii in metres (zero radii are raised to the smallest positive one).
    material : BranchMaterial
    rate : float
        Frame rate the motion will be sampled at; modes above
        ``material.max_frequency_share * rate`` are dropped.
    """
    material = material or BranchMaterial()
    require(rate > 0, ParameterError, f"rate must be positive, got {rate}")
    require(tree.n_nodes >= 2, ParameterError, "a tree needs at least two nodes to sway")
    radius = tree.radius.copy()
    positive = radius[radius > 0]
    radius[radius <= 0] = positive.min() if positive.size else 0.005
    n = tree.n_nodes
    axes = _segment_axes(tree)
    length = np.zeros(n)
    length[1:] = np.linalg.norm(tree.nodes[1:] - tree.nodes[tree.parent[1:]], axis=1)
    is_twig = radius < material.twig_radius
    leaf_area = np.where(is_twig, material.leaf_area_per_length * length, 0.0)
    mass = material.wood_density * np.pi * radius**2 * length + material.leaf_mass_per_area * leaf_area
    area = 2 * radius * length + leaf_area
    ancestors = ancestor_matrix(tree).tocoo()
    jacobian = np.zeros((n, 3, n, 2))
    lever = tree.nodes[ancestors.row] - tree.nodes[tree.parent[ancestors.col]]
    for d in range(2):
        jacobian[ancestors.row, :, ancestors.col, d] = np.cross(axes[ancestors.col, d], lever)
    jacobian = jacobian.reshape(3 * n, 2 * n)
    moving = np.arange(2, 2 * n)  # the root's two columns are identically zero
    jac = jacobian[:, moving]
    mass_matrix = jac.T @ (np.repeat(mass, 3)[:, None] * jac)
    second_moment = np.pi * radius**4 / 4
    stiffness = np.repeat(material.youngs_modulus * second_moment[1:] / length[1:], 2)
    # K is diagonal, so K phi = w^2 M phi is the standard problem A psi = psi / w^2 with
    # A = K^-1/2 M K^-1/2 and phi = K^-1/2 psi: one symmetric eigh, much faster than the generalised one
    inv_sqrt_k = 1 / np.sqrt(stiffness)
    compliance_mass = inv_sqrt_k[:, None] * mass_matrix * inv_sqrt_k[None, :]
    inverse_omega2, psi = scipy.linalg.eigh(compliance_mass, driver="evd")
    omega2 = 1 / inverse_omega2[::-1]
    # psi^T A psi = 1 / w^2, so phi = w K^-1/2 psi is mass-normalised (phi^T M phi = 1)
    shapes = inv_sqrt_k[:, None] * psi[:, ::-1] * np.sqrt(omega2)[None, :]
    # only the modes a capture can sample are kept (the first one always)
    n_kept = max(1, int(np.sum(omega2 <= (2 * np.pi * material.max_frequency_share * rate) ** 2)))
    omega2, shapes = omega2[:n_kept], shapes[:, :n_kept]
    frequencies = np.sqrt(np.maximum(omega2, 0)) / (2 * np.pi)
    full_shapes = np.zeros((2 * n, len(frequencies)))
    full_shapes[moving] = shapes
    return BranchModes(tree=tree, axes=axes, jacobian=jacobian, mass=mass, area=area,
                       frequencies=frequencies, shapes=full_shapes, material=material)


def crown_shelter(nodes: np.ndarray, direction: np.ndarray, coefficient: float, lateral_radius: float) -> np.ndarray:
    """Attenuation ``exp(-a d / D)`` of the free wind at every node by the crown upstream of it.

    Parameters
    ----------
    nodes : (N, 3) float
        Node positions, metres.
    direction : (3,) float
        Direction the wind blows towards (need not be unit).
    coefficient : float
        Attenuation coefficient ``a`` (Cionco 1965).
    lateral_radius : float
        Nodes within this distance (metres) of the line through a node along
        the wind form its upstream column.

    Returns
    -------
    (N,) float64 in (0, 1]: 1 on the windward surface, ``exp(-a)`` behind the full crown depth.
    """
    direction = np.asarray(direction, dtype=np.float64)
    norm = np.linalg.norm(direction)
    if norm == 0:
        return np.ones(len(nodes))
    direction = direction / norm
    along = nodes @ direction
    across = nodes - along[:, None] * direction
    crown_depth = max(float(np.ptp(along)), 1e-9)
    lateral = np.linalg.norm(across[:, None] - across[None, :], axis=-1) <= lateral_radius
    upstream = np.where(lateral, along[:, None] - along[None, :], 0.0).max(axis=1)  # depth of crown before each node
    return np.exp(-coefficient * upstream / crown_depth)


def rotate_segments(modes: BranchModes, angles: np.ndarray) -> np.ndarray:
    """Node positions from joint angles, keeping every segment length (Rodrigues rotations).

    Parameters
    ----------
    angles : (F, 2 N) float
        Joint angles in radians.

    Returns
    -------
    (F, N, 3) float64 positions in metres.
    """
    tree = modes.tree
    ancestors = ancestor_matrix(tree)
    turn = np.einsum("fnd,ndk->fnk", angles.reshape(len(angles), tree.n_nodes, 2), modes.axes)
    # small-angle composition: a segment turns by the sum of its joints' rotation vectors
    total = np.stack([(ancestors @ turn[:, :, k].T).T for k in range(3)], axis=-1)
    offsets = np.zeros((tree.n_nodes, 3))
    offsets[1:] = tree.nodes[1:] - tree.nodes[tree.parent[1:]]
    theta = np.linalg.norm(total, axis=-1, keepdims=True)
    axis = np.divide(total, theta, out=np.zeros_like(total), where=theta > 0)
    cos, sin = np.cos(theta), np.sin(theta)
    rotated = (offsets * cos + np.cross(axis, offsets) * sin
               + axis * np.sum(axis * offsets, axis=-1, keepdims=True) * (1 - cos))
    return tree.nodes[0] + np.stack([(ancestors @ rotated[:, :, k].T).T for k in range(3)], axis=-1)


def _modal_steps(frequencies: np.ndarray, zeta: float, dt: float):
    """Exact one-step transition of every damped modal oscillator with the force held over the step."""
    omega = 2 * np.pi * frequencies
    transition = np.empty((len(omega), 2, 2))
    forcing = np.empty((len(omega), 2))
    for index, w in enumerate(omega):
        system = np.array([[0.0, 1.0, 0.0], [-w * w, -2 * zeta * w, 1.0], [0.0, 0.0, 0.0]])
        step = scipy.linalg.expm(system * dt)
        transition[index] = step[:2, :2]
        forcing[index] = step[:2, 2]
    return transition, forcing


def simulate_sway(
    modes: BranchModes,
    wind: WindFunction,
    n_frames: int,
    rate: float,
    *,
    wind_direction: np.ndarray,
    initial_angles: np.ndarray | None = None,
) -> SwayResult:
    """Sway the tree in ``wind`` for ``n_frames`` frames at ``rate`` Hz (eq. 6.1 forward).

    Parameters
    ----------
    modes : BranchModes
    wind : callable (t, points (N, 3)) -> (N, 3)
        Free-stream wind velocity in m/s at time ``t`` seconds.
    n_frames : int
    rate : float
        Frames per second; one exact modal step per frame (dt = 1 / rate).
    wind_direction : (3,) float
        Dominant direction the wind blows towards (for crown sheltering).
    initial_angles : (2 N,) float, optional
        Joint angles at frame 0 (radians), released at rest; default the rest pose.

    Returns
    -------
    SwayResult
    """
    require(n_frames >= 1, ParameterError, f"n_frames must be >= 1, got {n_frames}")
    require(rate > 0, ParameterError, f"rate must be positive, got {rate}")
    material = modes.material
    tree = modes.tree
    n = tree.n_nodes
    dt = 1.0 / rate
    shelter = crown_shelter(tree.nodes, wind_direction, material.shelter_coefficient, material.shelter_radius)
    to_nodes = modes.jacobian @ modes.shapes  # (3N, K): modal coordinate -> node displacement
    to_modes = to_nodes.T  # generalised modal force of node forces (mass-normalised shapes)
    transition, forcing = _modal_steps(modes.frequencies, material.damping_ratio, dt)
    drag = 0.5 * material.air_density * material.drag_coefficient * modes.area
    drag[0] = 0.0  # the root is clamped
    n_modes = len(modes.frequencies)
    state = np.zeros((n_modes, 2))
    if initial_angles is not None:
        # the kept modes span only part of the joint space: project the pose onto them
        state[:, 0] = np.linalg.lstsq(modes.shapes, np.asarray(initial_angles, dtype=np.float64), rcond=None)[0]
    coordinates = np.empty((n_frames, n_modes))
    velocities = np.empty((n_frames, n, 3))
    winds = np.empty((n_frames, n, 3))
    for frame in range(n_frames):
        displacement = (to_nodes @ state[:, 0]).reshape(n, 3)
        velocity = (to_nodes @ state[:, 1]).reshape(n, 3)
        free = np.asarray(wind(frame * dt, tree.nodes + displacement), dtype=np.float64)
        local = free * shelter[:, None]
        relative = local - velocity  # eq. 6.5: wind relative to the moving branch
        force = drag[:, None] * np.linalg.norm(relative, axis=1, keepdims=True) * relative
        coordinates[frame] = state[:, 0]
        velocities[frame] = velocity
        winds[frame] = local
        generalised = to_modes @ force.reshape(-1)
        state = np.einsum("kij,kj->ki", transition, state) + forcing * generalised[:, None]
    positions = rotate_segments(modes, coordinates @ modes.shapes.T)
    return SwayResult(positions=positions, velocities=velocities, wind=winds, shelter=shelter)


@dataclass(frozen=True)
class FanWind:
    """A fan's wind through the capture phases of 2.5.3: stationary, low wind, high wind.

    The speed ramps between phases over ``ramp`` seconds (a fan spinning up);
    gusts are a sum of sinusoids with a Kolmogorov spectrum (amplitude
    ~ f^(-5/6), i.e. energy ~ f^(-5/3)) convected along the wind at the mean
    speed, so nearby nodes feel correlated gusts and far ones lagged gusts.

    Parameters
    ----------
    direction : (3,) float
        Direction the wind blows towards (from the fan to the tree), normalised.
    phase_durations : tuple of float
        Seconds of each phase.
    phase_speeds : tuple of float
        Mean speed in m/s of each phase.
    turbulence_intensity : float
        Standard deviation of the gusts / mean speed.
    seed : int
    """

    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    phase_durations: tuple[float, ...] = (2.0, 8.0, 8.0)  # 2.5.3: no wind, low, high
    phase_speeds: tuple[float, ...] = (0.0, 1.5, 4.0)  # m/s, a household fan's low and high setting at ~1.5 m
    turbulence_intensity: float = 0.3  # fan jets 0.2-0.4; FACTS.md measures 0.64 sub-canopy outdoors
    ramp: float = 1.0
    n_components: int = 24
    seed: int = 0

    def __post_init__(self) -> None:
        direction = np.asarray(self.direction, dtype=np.float64)
        require(direction.shape == (3,) and np.linalg.norm(direction) > 0, ParameterError,
                "direction must be a non-zero 3-vector")
        object.__setattr__(self, "direction", tuple(direction / np.linalg.norm(direction)))
        require(len(self.phase_durations) == len(self.phase_speeds) >= 1, ParameterError,
                "phase_durations and phase_speeds need one value per phase")
        require(all(d > 0 for d in self.phase_durations), ParameterError, "phase_durations must be positive")
        require(all(s >= 0 for s in self.phase_speeds), ParameterError, "phase_speeds must be >= 0")
        require(0 <= self.turbulence_intensity < 1.5, ParameterError, "turbulence_intensity must be in [0, 1.5)")
        rng = np.random.default_rng(self.seed)
        freqs = np.geomspace(0.1, 5.0, self.n_components)
        amplitude = freqs ** (-5 / 6)
        # three velocity components: along, across and vertical (half the along intensity)
        amplitude = amplitude * np.sqrt(2 / np.sum(amplitude**2))
        object.__setattr__(self, "_freqs", freqs)
        object.__setattr__(self, "_amplitude", amplitude)
        object.__setattr__(self, "_phases", rng.uniform(0, 2 * np.pi, (3, self.n_components)))

    @property
    def duration(self) -> float:
        return float(sum(self.phase_durations))

    def mean_speed(self, t: np.ndarray | float) -> np.ndarray:
        """Mean speed in m/s at time(s) ``t`` seconds, ramped between phases."""
        edges = np.concatenate([[0.0], np.cumsum(self.phase_durations)])
        speeds = np.asarray(self.phase_speeds, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        index = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(speeds) - 1)
        since = t - edges[index]
        previous = speeds[np.maximum(index - 1, 0)]
        blend = np.clip(since / self.ramp, 0, 1) if self.ramp > 0 else 1.0
        return previous + (speeds[index] - previous) * blend

    def phase_of(self, t: np.ndarray | float) -> np.ndarray:
        """Phase index (0 = first phase) at time(s) ``t`` seconds."""
        edges = np.cumsum(self.phase_durations)
        return np.minimum(np.searchsorted(edges, np.asarray(t), side="right"), len(edges) - 1)

    def __call__(self, t: float, points: np.ndarray) -> np.ndarray:
        """(N, 3) wind velocity in m/s at ``points`` (N, 3) metres and time ``t`` seconds."""
        direction = np.asarray(self.direction)
        mean = float(self.mean_speed(t))
        if mean == 0:
            return np.zeros((len(points), 3))
        lag = points @ direction / max(mean, 0.1)  # gusts travel downstream with the flow
        arg = 2 * np.pi * self._freqs[None, :] * (t - lag[:, None])
        gust = np.stack([np.sin(arg + phase[None, :]) @ self._amplitude for phase in self._phases], axis=1)
        helper = np.array([0.0, 1.0, 0.0]) if abs(direction[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        across = np.cross(helper, direction)
        across /= np.linalg.norm(across)
        vertical = np.cross(direction, across)
        scale = self.turbulence_intensity * mean * np.array([1.0, 0.5, 0.5])
        return (mean + scale[0] * gust[:, :1]) * direction + scale[1] * gust[:, 1:2] * across + scale[2] * gust[:, 2:3] * vertical
