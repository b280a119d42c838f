"""The rope scenes of dissertation 3.5, simulated, with optical artifacts and ground truth.

* ``dangling-ropes`` -- five ropes of five markers pinned to a horizontal bar
  and struck with a moving stick (Fig. 3.9c); the ropes collide with the
  stick, the bar and each other.
* ``dropping-rope`` -- a rope with one end fixed, lying on a support bar,
  nudged over the edge with a stick so it drops and swings (Fig. 3.9d; the
  dissertation tracks it in reverse time, which is the tracker's choice).
* ``jump-rope`` -- an actor with 32 markers on a rigid-segment body jumping
  rope; the rope hangs from hooks in front of the actor during the T-pose
  prefix (3.3), is then handed to the actor and turned (Fig. 3.7).
* ``ribbon`` -- a light, high-drag ribbon on a wand waved freely (Figs. 3.9e, f).

All scenes run at 100 Hz (3.3) and start with a stationary prefix of
``stationary_seconds`` (>= 1 s, 3.4.1). Marker columns: actor or wand
markers first, then the rope markers rope after rope from the anchored end.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from nrusd.capture.rigs.actor import JumpRopeMotion, default_body, jump_rope_pose, pose_body, smoothstep
from nrusd.capture.rigs.artifacts import ArtifactParams, motion_blur_weight
from nrusd.capture.rigs.rope_sim import (
    Box,
    Capsule,
    Ground,
    RopeContacts,
    SimParams,
    chain_constraints,
    ladder_constraints,
    simulate_particles,
)
from nrusd.capture.rigs.scene import (
    CAPTURE_RATE,
    MIN_STATIONARY_SECONDS,
    RopeScene,
    capture_truth_and_frames,
    frame_count,
    register_scene,
    scene_streams,
)
from nrusd.errors import ParameterError, require
from nrusd.rope.structure import RopeStructure

ROPE_DIAMETER = 0.01  # m: a 1 cm cotton rope (about 50 g/m)
NODE_SPACING = 0.025  # m between simulated rope particles: 4-8 particles per marker segment
DOWN = np.array([0.0, -1.0, 0.0])


def _check_scene_args(stationary_seconds: float, **counts: int) -> None:
    require(stationary_seconds >= MIN_STATIONARY_SECONDS, ParameterError,
            f"stationary_seconds must be >= {MIN_STATIONARY_SECONDS:g} (3.4.1), got {stationary_seconds!r}")
    for name, value in counts.items():
        require(int(value) == value and value >= 1, ParameterError, f"{name} must be an integer >= 1, got {value!r}")


def _marker_nodes(n_nodes: int, n_markers: int, *, include_last: bool) -> np.ndarray:
    """Node index of each marker along a chain, evenly spaced, never on the anchored node 0."""
    divisions = n_markers if include_last else n_markers + 1
    return np.rint(np.arange(1, n_markers + 1) * (n_nodes - 1) / divisions).astype(np.int64)


def sampled_path(times: np.ndarray, values: np.ndarray):
    """``path(time) -> (Q, 3)``: linear interpolation of ``values (T, Q, 3)`` sampled at rising ``times (T,)``."""
    times = np.asarray(times, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)

    last = len(times) - 2

    def path(time: float) -> np.ndarray:
        # plain-Python scalar clamps: this runs for every substep and collider
        k = min(max(int(np.searchsorted(times, time)) - 1, 0), last)
        w = min(max((time - times[k]) / (times[k + 1] - times[k]), 0.0), 1.0)
        return (1.0 - w) * values[k] + w * values[k + 1]

    return path


def _substep_times(n_frames: int, sim: SimParams) -> np.ndarray:
    return np.arange(n_frames * sim.substeps + 1) / (CAPTURE_RATE * sim.substeps)


def _rope_scene(
    name: str,
    seed: int,
    *,
    artifacts: ArtifactParams,
    artifact_rng: np.random.Generator,
    stationary_frames: int,
    node_paths: list[np.ndarray],
    marker_nodes: list[np.ndarray],
    node_rest: list[float],
    other_positions: np.ndarray | None = None,
    other_names: tuple[str, ...] = (),
    normals: np.ndarray | None = None,
    widths: np.ndarray,
) -> RopeScene:
    """Assemble a RopeScene from simulated centrelines ``node_paths[r] (F, K, 3)``.

    Off-rope markers (actor, wand) come first as ``other_positions (F, Ma, 3)``.
    """
    n_other = len(other_names)
    columns, positions, names, rest_lengths = [], [], list(other_names), []
    if other_positions is not None:
        positions.append(other_positions)
    n_markers = n_other + sum(len(nodes) for nodes in marker_nodes)
    rope_of_trace = np.full(n_markers, -1, np.int64)
    order_along_rope = np.full(n_markers, -1, np.int64)
    first = n_other
    for rope, (path, nodes, spacing) in enumerate(zip(node_paths, marker_nodes, node_rest)):
        rope_columns = np.arange(first, first + len(nodes))
        columns.append(rope_columns)
        positions.append(path[:, nodes])
        names += [f"rope{rope}_m{k}" for k in range(len(nodes))]
        rest_lengths.append(np.diff(nodes) * spacing)  # arc length between markers
        rope_of_trace[rope_columns] = rope
        order_along_rope[rope_columns] = np.arange(len(nodes))
        first += len(nodes)
    positions = np.concatenate(positions, axis=1)
    truth, frames = capture_truth_and_frames(
        name, seed, positions, tuple(names), artifacts, artifact_rng, stationary_frames=stationary_frames,
        occlusion_weight=motion_blur_weight(positions, CAPTURE_RATE, artifacts),
    )
    return RopeScene(
        name=name, seed=seed, frames=frames, truth=truth, stationary_frames=stationary_frames,
        rope_of_trace=rope_of_trace, order_along_rope=order_along_rope,
        structure=RopeStructure(ropes=tuple(columns), rest_lengths=tuple(rest_lengths)),
        curves=np.stack(node_paths, axis=1), normals=normals, widths=np.asarray(widths, dtype=np.float64),
    )


# ---------------------------------------------------------------- dangling ropes


def _contacts_between(links: np.ndarray, n_chains: int) -> RopeContacts:
    """Contacts among ``n_chains`` equal chains whose ``links`` are listed chain after chain."""
    per_chain = len(links) // n_chains
    return RopeContacts(links, np.repeat(np.arange(n_chains), per_chain), np.tile(np.arange(per_chain), n_chains))


@dataclass(frozen=True)
class EasedKeys:
    """A path through keyframes, eased (smoothstep) between each pair and held outside them."""

    times: np.ndarray  # (T,) s, non-decreasing
    values: np.ndarray  # (T, 3) m

    def __call__(self, time: float) -> np.ndarray:
        k = int(np.clip(np.searchsorted(self.times, time, side="right") - 1, 0, len(self.times) - 2))
        span = self.times[k + 1] - self.times[k]
        blend = float(smoothstep((time - self.times[k]) / span)) if span > 0 else float(time >= self.times[k + 1])
        return (1.0 - blend) * self.values[k] + blend * self.values[k + 1]


def stick_strikes(
    rng: np.random.Generator, first: float, end: float, park: float, heights: tuple[float, float],
    withdraw: float = 0.6,
) -> EasedKeys:
    """Centre path of a stick (axis along z) swept along x through the plane of the ropes, z = 0.

    A person strikes every 0.6-1.4 s: the stick enters the plane at
    ``x = -+park``, clear of the ropes, sweeps across at 0.8-1.6 m/s mean
    speed at a height drawn from ``heights`` (m), and is withdrawn by
    ``withdraw`` m in z, where it waits and moves to the next start unseen
    by the ropes. Strikes alternate direction.
    """
    times, values = [], []
    start, side = first, -1.0
    while start < end or not times:  # at least one strike, however short the scene
        sweep = 2 * park / rng.uniform(0.8, 1.6)
        height = rng.uniform(*heights)
        times += [start - 0.3, start, start + sweep, start + sweep + 0.3]
        values += [[side * park, height, withdraw], [side * park, height, 0.0],
                   [-side * park, height, 0.0], [-side * park, height, withdraw]]
        start, side = start + sweep + rng.uniform(0.9, 1.7), -side
    return EasedKeys(np.asarray(times), np.asarray(values))


def make_dangling_ropes(
    seed: int,
    *,
    duration: float | None = None,
    artifacts: ArtifactParams,
    n_ropes: int = 5,  # 3.4.1, Fig. 3.4: "5 dangling ropes instrumented with 5 markers each"
    n_markers: int = 5,
    rope_length: float = 1.0,  # m
    rope_spacing: float = 0.2,  # m along the bar
    bar_height: float = 1.8,  # m
    stationary_seconds: float = 1.5,  # 3.4.1: >= 1 s
    sim: SimParams = SimParams(),
) -> RopeScene:
    """Ropes pinned to a bar, hit by sweeps of a stick after the stationary prefix (3.5, Fig. 3.9c)."""
    duration = 8.0 if duration is None else duration
    _check_scene_args(stationary_seconds, n_ropes=n_ropes, n_markers=n_markers)
    require(rope_length > 0 and rope_spacing > 0 and bar_height > rope_length, ParameterError,
            "rope_length and rope_spacing must be > 0 and the ropes must clear the floor (bar_height > rope_length)")
    n_frames = frame_count(duration, stationary_seconds)
    motion_rng, artifact_rng = scene_streams(seed)
    n_nodes = max(int(round(rope_length / NODE_SPACING)) + 1, n_markers + 1)
    spacing = rope_length / (n_nodes - 1)
    bar_radius = 0.015
    anchors = np.stack([(np.arange(n_ropes) - (n_ropes - 1) / 2) * rope_spacing,
                        np.full(n_ropes, bar_height - bar_radius - sim.particle_radius), np.zeros(n_ropes)], axis=1)
    hang = np.arange(n_nodes)[:, None] * spacing * DOWN
    initial = (anchors[:, None, :] + hang[None]).reshape(-1, 3)
    constraints = np.concatenate([chain_constraints(r * n_nodes, n_nodes) for r in range(n_ropes)])
    pinned = np.arange(n_ropes) * n_nodes

    # 3.5: "rope motions are relatively small": strikes low on the ropes, which slip off the stick
    park = (n_ropes - 1) / 2 * rope_spacing + 0.3
    # the first strike enters the plane 0-0.2 s after the prefix (it begins 0.3 s before its sweep)
    stick = stick_strikes(motion_rng, stationary_seconds + motion_rng.uniform(0.3, 0.5), duration, park,
                          (bar_height - 0.95 * rope_length, bar_height - 0.7 * rope_length))
    half_stick = np.array([0.0, 0.0, 0.4])  # m: the stick crosses the plane of the ropes

    def stick_ends(time: float):
        centre = stick(time)
        return centre - half_stick, centre + half_stick

    bar = Capsule(lambda time: (np.array([-park, bar_height, 0.0]), np.array([park, bar_height, 0.0])), bar_radius)
    states = simulate_particles(
        initial, constraints, np.full(len(constraints), spacing),
        kinematic=pinned, kinematic_path=lambda time: anchors, n_frames=n_frames, rate=CAPTURE_RATE,
        colliders=(Ground(), bar, Capsule(stick_ends, 0.012), _contacts_between(constraints, n_ropes)), params=sim,
    )
    paths = [states[:, r * n_nodes:(r + 1) * n_nodes] for r in range(n_ropes)]
    nodes = _marker_nodes(n_nodes, n_markers, include_last=True)
    return _rope_scene(
        "dangling-ropes", seed, artifacts=artifacts, artifact_rng=artifact_rng,
        stationary_frames=int(round(stationary_seconds * CAPTURE_RATE)),
        node_paths=paths, marker_nodes=[nodes] * n_ropes, node_rest=[spacing] * n_ropes,
        widths=np.full(n_ropes, ROPE_DIAMETER),
    )


# ---------------------------------------------------------------- dropping rope


def make_dropping_rope(
    seed: int,
    *,
    duration: float | None = None,
    artifacts: ArtifactParams,
    n_markers: int = 8,
    rope_length: float = 1.2,  # m
    bar_height: float = 1.6,  # m top of the support bar
    stationary_seconds: float = 1.5,  # 3.4.1: >= 1 s
    sim: SimParams = SimParams(),
) -> RopeScene:
    """A rope lying on a support bar, one end fixed, nudged off so it drops and swings (3.5, Fig. 3.9d)."""
    duration = 6.0 if duration is None else duration
    _check_scene_args(stationary_seconds, n_markers=n_markers)
    require(0 < rope_length < bar_height, ParameterError,
            "rope_length must be > 0 and shorter than bar_height so the hanging rope clears the floor")
    n_frames = frame_count(duration, stationary_seconds)
    motion_rng, artifact_rng = scene_streams(seed)
    n_nodes = max(int(round(rope_length / NODE_SPACING)) + 1, n_markers + 1)
    spacing = rope_length / (n_nodes - 1)
    half_depth = 0.05  # m: a 10 cm deep beam, wide enough for the rope to lie still on
    beam = Box(centre=(0.0, bar_height - 0.025, 0.0), half_extents=(rope_length, 0.025, half_depth))
    anchor = np.array([-rope_length / 2, bar_height + sim.particle_radius, 0.0])
    initial = anchor + np.arange(n_nodes)[:, None] * np.array([spacing, 0.0, 0.0])

    # the nudge: an upright stick pushes a stretch of the rope over the far edge, then withdraws
    nudge_x = motion_rng.uniform(0.0, 0.35) * rope_length
    nudge_start = stationary_seconds + motion_rng.uniform(0.2, 0.6)
    push_seconds = motion_rng.uniform(0.35, 0.6)
    reach = half_depth + motion_rng.uniform(0.03, 0.06)  # how far past the edge the rope is pushed

    def stick_ends(time: float):
        out = smoothstep((time - nudge_start) / push_seconds) - smoothstep(
            (time - nudge_start - push_seconds - 0.1) / push_seconds)
        z = -0.15 + (0.15 + reach) * out
        # the stick's rounded end slides on the bar's top (its 12 mm radius above it)
        return np.array([nudge_x, bar_height + 0.012, z]), np.array([nudge_x, bar_height + 0.2, z])

    links = chain_constraints(0, n_nodes)
    states = simulate_particles(
        initial, links, np.full(n_nodes - 1, spacing),
        kinematic=np.array([0]), kinematic_path=lambda time: anchor[None], n_frames=n_frames, rate=CAPTURE_RATE,
        colliders=(Ground(), beam, Capsule(stick_ends, 0.012), _contacts_between(links, 1)), params=sim,
    )
    return _rope_scene(
        "dropping-rope", seed, artifacts=artifacts, artifact_rng=artifact_rng,
        stationary_frames=int(round(stationary_seconds * CAPTURE_RATE)),
        node_paths=[states], marker_nodes=[_marker_nodes(n_nodes, n_markers, include_last=True)],
        node_rest=[spacing], widths=np.array([ROPE_DIAMETER]),
    )


# ---------------------------------------------------------------- jump rope


# (from joint, to joint, radius m): the rope slides around the trunk and head, never through them.
# The legs are left out: our hops are timed to the turning only approximately, and a rope that
# catches a shin in the simulation stops turning, where a jumper would have lifted the foot.
BODY_CAPSULES = (("pelvis", "chest", 0.13), ("chest", "head", 0.09))


def _body_capsules(body, times: np.ndarray, joints: np.ndarray) -> list[Capsule]:
    """Capsule colliders following the actor's trunk and head (``joints (T, J, 3)`` at ``times``)."""
    capsules = []
    for start, stop, radius in BODY_CAPSULES:
        path = sampled_path(times, joints[:, [body.joint(start), body.joint(stop)]])
        capsules.append(Capsule(path, radius))
    return capsules


def _turning_guide(times: np.ndarray, hands: np.ndarray, motion: JumpRopeMotion, along: np.ndarray,
                   stiffness: float = 30.0, damping: float = 6.0):
    """The wrists' torque that turns the rope, as a guiding acceleration.

    Our hands only circle (two arm angles); a real jumper also rolls the
    wrists, which is what starts and sustains the rotation. We stand in for
    it with a PD pull of each rope particle's angle about the hand-to-hand
    axis towards the turn phase, strongest mid-rope (``sin(pi s / L)``),
    phased so the rope passes under the feet at the top of each hop.
    Units: ``stiffness`` 1/s^2 on the angle error times the radius, ``damping``
    1/s on the tangential speed error.
    """
    hand_path = sampled_path(times, hands)
    weight = np.sin(np.pi * along)
    omega = 2 * np.pi * motion.turn_frequency
    start = motion.stationary_seconds + motion.pose_seconds

    def guide(time: float, positions: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        gain = smoothstep((time - start) / motion.ramp_seconds)
        if gain == 0.0:
            return np.zeros_like(positions)
        left, right = hand_path(time)
        axis = (left - right) / max(np.linalg.norm(left - right), 1e-9)
        offset = positions - 0.5 * (left + right)
        offset -= np.outer(offset @ axis, axis)
        radius = np.linalg.norm(offset, axis=1)
        down = DOWN - axis * (axis @ DOWN)  # "down" across the axis: angle 0 is the rope under the hands
        down /= np.linalg.norm(down)
        back = np.cross(axis, down)
        angle = np.arctan2(offset @ back, offset @ down)
        target = omega * time + motion.phase - np.pi / 2  # under the feet at the top of a hop
        error = np.angle(np.exp(1j * (target - angle)))
        tangent = np.cross(axis, offset / np.maximum(radius, 1e-9)[:, None])
        speed_error = omega * radius - np.einsum("ij,ij->i", velocity, tangent)
        magnitude = gain * weight * (stiffness * error * radius + damping * speed_error)
        return magnitude[:, None] * tangent

    return guide


def make_jump_rope(
    seed: int,
    *,
    duration: float | None = None,
    artifacts: ArtifactParams,
    n_markers: int = 10,  # rope markers; the actor carries 32 more
    rope_length: float = 2.7,  # m: the usual jump rope for a 1.75 m adult
    stationary_seconds: float = 1.5,  # T pose with the rope hanging apart (3.3), >= 1 s (3.4.1)
    sim: SimParams = SimParams(),
) -> RopeScene:
    """An actor jumping rope (3.5, Fig. 3.7): actor markers have rope_of_trace -1.

    During the prefix the actor stands in a T pose and the rope hangs in a U
    from two hooks 0.8 m in front of it (3.3: "the rope hangs vertically and
    separate from the actor"). Then the rope's ends are carried to the
    hands (a hand-over we do not animate a helper for) while the actor
    takes the stance, and the hands start turning it.
    """
    duration = 8.0 if duration is None else duration
    _check_scene_args(stationary_seconds, n_markers=n_markers)
    require(1.0 < rope_length < 4.0, ParameterError, f"rope_length must be in (1, 4) m, got {rope_length!r}")
    n_frames = frame_count(duration, stationary_seconds)
    motion_rng, artifact_rng = scene_streams(seed)
    motion = JumpRopeMotion(stationary_seconds=stationary_seconds,
                            turn_frequency=motion_rng.uniform(1.4, 1.8), phase=motion_rng.uniform(0, 2 * np.pi))
    body = default_body()
    times = _substep_times(n_frames, sim)
    root, rotations = jump_rope_pose(body, times, motion)
    joints, markers = pose_body(body, root, rotations)
    frame_markers = markers[:: sim.substeps][:n_frames]
    hands = joints[:, [body.joint("l_hand"), body.joint("r_hand")]]

    # rope ends: on two hooks 0.8 m in front of the actor (left end on the left), then carried to
    # the hands over the stance change, in front of the body so the rope never crosses it
    hooks = np.array([[0.15, 1.75, 0.8], [-0.15, 1.75, 0.8]])
    carry = smoothstep((times - stationary_seconds) / motion.pose_seconds)[:, None, None]
    ends = (1 - carry) * hooks[None] + carry * hands
    ends_path = sampled_path(times, ends)

    n_nodes = int(round(rope_length / 0.05)) + 1  # 5 cm: a jump rope swings wide, fewer particles suffice
    spacing = rope_length / (n_nodes - 1)
    # start as a U (down, across, up) of the right length; settling rounds it
    gap = np.linalg.norm(hooks[1] - hooks[0])
    across = (hooks[1] - hooks[0]) / gap
    drop = (rope_length - gap) / 2
    arc = np.linspace(0.0, rope_length, n_nodes)[:, None]
    u_shape = np.where(arc < drop, hooks[0] + arc * DOWN,
                       np.where(arc < drop + gap, hooks[0] + drop * DOWN + (arc - drop) * across,
                                hooks[1] + (rope_length - arc) * DOWN))
    states = simulate_particles(
        u_shape, chain_constraints(0, n_nodes), np.full(n_nodes - 1, spacing),
        kinematic=np.array([0, n_nodes - 1]), kinematic_path=ends_path, n_frames=n_frames, rate=CAPTURE_RATE,
        colliders=(Ground(), *_body_capsules(body, times, joints)), params=sim,
        acceleration=_turning_guide(times, hands, motion, arc[:, 0] / rope_length),
    )
    return _rope_scene(
        "jump-rope", seed, artifacts=artifacts, artifact_rng=artifact_rng,
        stationary_frames=int(round(stationary_seconds * CAPTURE_RATE)),
        node_paths=[states], marker_nodes=[_marker_nodes(n_nodes, n_markers, include_last=False)],
        node_rest=[spacing], other_positions=frame_markers, other_names=body.marker_names,
        widths=np.array([ROPE_DIAMETER]),
    )


# ---------------------------------------------------------------- ribbon


def make_ribbon(
    seed: int,
    *,
    duration: float | None = None,
    artifacts: ArtifactParams,
    n_markers: int = 8,
    ribbon_length: float = 1.2,  # m
    ribbon_width: float = 0.04,  # m
    drag: float = 4.0,  # 1/s: a ~5 g/m satin ribbon; linearised 1/2 rho Cd w |v| / m at ~1 m/s is 4-6 /s
    wave_frequency: float = 0.8,  # Hz of the waving wand
    stationary_seconds: float = 1.5,  # 3.4.1: >= 1 s
    sim: SimParams = SimParams(),
) -> RopeScene:
    """A free ribbon on a wand waved freely (3.5, Figs. 3.9e-f); the wand's 3 markers have rope_of_trace -1.

    The ribbon is a ladder of two particle chains (edges) with rungs and
    diagonals; its markers sit on the centreline and ``normals`` are the
    ribbon's surface normals along it (3.5: ribbons are lighter and slower
    to accelerate than rope, hence the high drag).
    """
    duration = 8.0 if duration is None else duration
    _check_scene_args(stationary_seconds, n_markers=n_markers)
    require(ribbon_length > 0 and 0 < ribbon_width < ribbon_length, ParameterError,
            "ribbon_length must be > 0 and ribbon_width in (0, ribbon_length)")
    require(np.isfinite(drag) and drag >= 0, ParameterError, f"drag must be >= 0, got {drag!r}")
    n_frames = frame_count(duration, stationary_seconds)
    motion_rng, artifact_rng = scene_streams(seed)
    times = _substep_times(n_frames, sim)

    # the wand pivots in the hand: yaw and pitch Lissajous waves, the hand itself drifts
    wand_length = 0.5
    amplitude = smoothstep((times - stationary_seconds) / 1.0)
    omega = 2 * np.pi * wave_frequency * motion_rng.uniform(0.85, 1.15)
    phases = motion_rng.uniform(0, 2 * np.pi, 4)
    yaw = amplitude * 0.9 * np.sin(omega * times + phases[0])
    pitch = np.deg2rad(40.0) + amplitude * 0.5 * np.sin(2 * omega * times + phases[1])
    handle = np.stack([0.15 * amplitude * np.sin(0.5 * omega * times + phases[2]),
                       1.3 + 0.1 * amplitude * np.sin(omega * times + phases[3]), np.zeros_like(times)], axis=1)
    frame = Rotation.from_euler("y", yaw[:, None]) * Rotation.from_euler("z", pitch[:, None])
    along, side = frame.apply([1.0, 0.0, 0.0]), frame.apply([0.0, 0.0, 1.0])
    tip = handle + wand_length * along
    wand = np.stack([handle, handle + 0.5 * wand_length * along, tip], axis=1)
    top = np.stack([tip + 0.5 * ribbon_width * side, tip - 0.5 * ribbon_width * side], axis=1)

    n_nodes = max(int(round(ribbon_length / 0.05)) + 1, n_markers + 1)
    spacing = ribbon_length / (n_nodes - 1)
    hang = np.arange(n_nodes)[:, None] * spacing * DOWN
    initial = np.concatenate([top[0, 0] + hang, top[0, 1] + hang])
    constraints = ladder_constraints(0, n_nodes, n_nodes)
    states = simulate_particles(
        initial, constraints, np.linalg.norm(initial[constraints[:, 1]] - initial[constraints[:, 0]], axis=1),
        kinematic=np.array([0, n_nodes]), kinematic_path=sampled_path(times, top), n_frames=n_frames,
        rate=CAPTURE_RATE, colliders=(Ground(),), params=sim, drag=drag,
    )
    left, right = states[:, :n_nodes], states[:, n_nodes:]
    centre = 0.5 * (left + right)
    tangent = np.gradient(centre, axis=1)
    normal = np.cross(tangent, right - left)
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    return _rope_scene(
        "ribbon", seed, artifacts=artifacts, artifact_rng=artifact_rng,
        stationary_frames=int(round(stationary_seconds * CAPTURE_RATE)),
        node_paths=[centre], marker_nodes=[_marker_nodes(n_nodes, n_markers, include_last=True)],
        node_rest=[spacing], other_positions=wand[:: sim.substeps][:n_frames],
        other_names=("WAND_HANDLE", "WAND_MID", "WAND_TIP"), normals=normal[:, None],
        widths=np.array([ribbon_width]),
    )


register_scene("dangling-ropes", make_dangling_ropes)
register_scene("dropping-rope", make_dropping_rope)
register_scene("jump-rope", make_jump_rope)
register_scene("ribbon", make_ribbon)
