"""Wind velocity at the branch tips from their captured motion (dissertation 6.3.3, eq. 6.1-6.5).

Each tip marker is a damped mass-spring about its rest position,
``F_wind = m s'' + c s' + k s`` (eq. 6.1-6.3 as corrected in DESIGN.md: the
restoring forces are ``-c s' - k s``, so they are *added* to ``m s''``, and
``s`` is the displacement from rest, not the frame-to-frame step of the
printed eq. 6.2). The drag equation 6.4 turned around (eq. 6.5) gives the wind
relative to the moving tip; adding the tip's own velocity gives the wind.

Where the per-marker constants come from ("from biomechanical parameters")
-----------------------------------------------------------------------------
* With the tree model (:func:`marker_dynamics_from_modes`): the tip's
  ``omega^2`` is the harmonic mean of the tree's modal ``omega^2``
  (:func:`nrusd.tree.dynamics.build_branch_modes`) weighted by each mode's
  share of the tip's static deflection, ``m`` the mass
  lumped at the tip's node, ``k = m omega^2``, ``c = 2 zeta m omega``; the
  aerodynamic cross section ``A`` is a 3x3 *effective area tensor* chosen so
  that a uniform free wind reproduces the tree model's static tip deflection,
  ``k s = 1/2 rho C_D A |V| V``, with the tree's crown sheltering included.
  A tip is bent by the drag on the whole tree, not only its own leaves, and
  more easily across its branch than along it: on the tree-tips rig one
  scalar ``m, k, A`` for every tip puts the tips' mean wind off by 0.5-2.3x
  and 14 degrees (median), the sheltered tensor by 0.82-1.04x and 3 degrees
  (tools/bench_wind.py).
  Because of the sheltering in the calibration the estimate is the *free*
  wind, which any other tree then shelters itself (:mod:`nrusd.wind.replay`).
* Without a tree model (:func:`marker_dynamics_default`): one mass, sway
  frequency and isotropic area for every tip from :class:`EstimateParams`;
  the estimate is then the wind the tips felt, and it is corrected for the
  crown's sheltering with :func:`~nrusd.tree.dynamics.crown_shelter` of the
  tips' rest positions.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.spatial

from nrusd.errors import CaptureContentError, ParameterError, require
from nrusd.tree.dynamics import BranchMaterial, BranchModes, crown_shelter


@dataclass(frozen=True)
class EstimateParams:
    """Parameters of the drag inversion (6.3.3)."""

    rest_frames: int = field(default=100, metadata={"help": "frames of the stationary prefix whose mean is the rest pose"})
    # 3.4.1/2.5.3: the capture starts with about one second of stillness (100 frames at 100 Hz)
    derivative_time: float = field(default=0.21, metadata={"help": "Savitzky-Golay window for s' and s'', seconds"})
    # 21 frames at 100 Hz, under the ~0.37 s sway period of a sapling: with 0.5 mm marker jitter a 9-frame
    # window biased the low-wind estimate to 0.70 of the truth, 21 frames to 0.89 (tools/bench_wind.py)
    area_rcond: float = field(default=0.05, metadata={"help": "relative cut-off when inverting the area tensor"})
    # the tip cannot move along its own branch: that direction of A is nearly singular and is left out
    tip_mass: float = field(default=0.01, metadata={"help": "tip mass without a tree model, kg"})
    # a 10-15 cm twig with its leaves (BranchMaterial: 0.06 m^2/m leaves at 0.2 kg/m^2)
    sway_frequency: float = field(default=3.0, metadata={"help": "tip sway frequency without a tree model, Hz"})
    # sapling branches sway at 1-5 Hz (Spatz & Theckes 2013); the default rig's tips at 3.0-3.6 Hz
    tip_area: float = field(default=0.02, metadata={"help": "effective tip cross section without a tree model, m^2"})
    # the drag of the whole sapling bends a tip: 0.02 m^2 gets the tree-tips rig's mean tip wind within ~20 %

    def __post_init__(self) -> None:
        require(self.rest_frames >= 1, ParameterError, f"rest_frames must be >= 1, got {self.rest_frames}")
        require(self.derivative_time > 0, ParameterError, f"derivative_time must be positive, got {self.derivative_time}")
        require(0 < self.area_rcond < 1, ParameterError, f"area_rcond must be in (0, 1), got {self.area_rcond}")
        for name in ("tip_mass", "sway_frequency", "tip_area"):
            require(getattr(self, name) > 0, ParameterError, f"{name} must be positive, got {getattr(self, name)!r}")

    def derivative_window(self, rate: float) -> int:
        """Odd number of frames (>= 5) of the Savitzky-Golay window at ``rate`` Hz."""
        return max(5, 2 * round(self.derivative_time * rate / 2) + 1)


@dataclass(frozen=True)
class MarkerDynamics:
    """Effective mass-spring-drag constants of every tip marker (eq. 6.3, 6.4).

    Parameters
    ----------
    mass : (M,) float64
        ``m``, kg.
    damping : (M,) float64
        ``c``, kg/s.
    stiffness : (M,) float64
        ``k``, N/m.
    area : (M, 3, 3) float64
        Effective aerodynamic cross section ``A`` (3x3, m^2; not symmetric in general), so that
        the drag is ``1/2 rho C_D A |V| V``.
    drag_coefficient, air_density : float
        ``C_D`` and ``rho`` (kg/m^3) of eq. 6.4.
    is_free_wind : bool
        True if ``A`` was calibrated with the crown's sheltering, so the
        estimate is the free wind; False if it still needs de-sheltering.
    """

    mass: np.ndarray
    damping: np.ndarray
    stiffness: np.ndarray
    area: np.ndarray
    drag_coefficient: float
    air_density: float
    is_free_wind: bool

    @property
    def n_markers(self) -> int:
        return len(self.mass)


def rest_positions(positions: np.ndarray, n_frames: int) -> np.ndarray:
    """(M, 3) rest pose: the mean of the first ``n_frames`` (the stationary prefix, 3.4.1), NaN ignored.

    Raises CaptureContentError if a marker is never seen in the prefix.
    """
    prefix = positions[: max(1, n_frames)]
    seen = np.isfinite(prefix[..., 0]).any(axis=0)
    require(bool(seen.all()), CaptureContentError,
            f"{int((~seen).sum())} marker(s) have no sample in the first {n_frames} frames (the rest pose)")
    return np.nanmean(prefix, axis=0)


def _present_runs(present: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of every run of True in a 1-D mask."""
    edges = np.diff(np.concatenate([[0], present.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def differentiate_traces(positions: np.ndarray, rate: float, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration of every trace by Savitzky-Golay differentiation over its gap-free runs.

    The printed eq. 6.2 halves each difference (``(s^t - s^(t-1)) / 2``), a
    typo: a derivative divides by the time step. A cubic Savitzky-Golay fit is
    a smoothing central difference with the real step ``1 / rate``; runs
    shorter than ``window`` frames give NaN.

    Parameters
    ----------
    positions : (F, M, 3) float
        Metres, NaN in gaps.
    rate : float
        Frames per second.
    window : int
        Odd number of frames of the fit.

    Returns
    -------
    velocity, acceleration : (F, M, 3) float64, m/s and m/s^2, NaN where unknown.
    """
    import scipy.signal  # 0.35 s of imports: here, not in every nrusd command that lists EstimateParams' flags

    velocity = np.full(positions.shape, np.nan)
    acceleration = np.full(positions.shape, np.nan)
    present = np.isfinite(positions).all(axis=-1)
    for marker in range(positions.shape[1]):
        for start, stop in _present_runs(present[:, marker]):
            if stop - start < window:
                continue
            run = positions[start:stop, marker]
            velocity[start:stop, marker] = scipy.signal.savgol_filter(run, window, 3, deriv=1, delta=1 / rate, axis=0)
            acceleration[start:stop, marker] = scipy.signal.savgol_filter(run, window, 3, deriv=2, delta=1 / rate, axis=0)
    return velocity, acceleration


def _static_tip_compliance(modes: BranchModes, marker_node: np.ndarray, shelter: np.ndarray):
    """(M, 3, 3) tip deflection per unit ``|V| V`` of a uniform free wind, and (M, K) modal shares of it."""
    material = modes.material
    n = modes.tree.n_nodes
    to_nodes = (modes.jacobian @ modes.shapes).reshape(n, 3, -1)  # (N, 3, K) node displacement per modal coordinate
    omega2 = (2 * np.pi * modes.frequencies) ** 2
    drag = 0.5 * material.air_density * material.drag_coefficient * modes.area * shelter**2
    drag[0] = 0.0  # the root is clamped, as in simulate_sway
    compliance = np.zeros((len(marker_node), 3, 3))
    share = np.zeros((len(marker_node), len(omega2)))
    for axis in range(3):
        generalised = to_nodes[:, axis, :].T @ drag  # (K,) modal force of the uniform load along ``axis``
        response = to_nodes[marker_node] * (generalised / omega2)[None, None, :]  # (M, 3, K)
        compliance[:, :, axis] = response.sum(axis=-1)
        share += np.abs(response).sum(axis=1)
    return compliance, share


def marker_dynamics_from_modes(modes: BranchModes, marker_node: np.ndarray,
                               wind_direction: np.ndarray | None = None) -> MarkerDynamics:
    """Per-tip ``m, c, k, A`` from the tree's spring hierarchy (module docstring).

    Parameters
    ----------
    modes : BranchModes
        The tree the markers sit on.
    marker_node : (M,) int
        Tree node of each marker; a marker on the clamped root gets a zero
        area and no estimate.
    wind_direction : (3,) float, optional
        Dominant wind direction for the crown sheltering of the calibration;
        None calibrates without sheltering (the estimate is the wind the tips felt).
    """
    marker_node = np.asarray(marker_node, dtype=np.int64)
    material = modes.material
    require(marker_node.ndim == 1 and len(marker_node) > 0 and bool(np.all((marker_node >= 0) & (marker_node < modes.tree.n_nodes))),
            ParameterError, "marker_node must list tree nodes")
    if wind_direction is None:
        shelter = np.ones(modes.tree.n_nodes)
    else:
        shelter = crown_shelter(modes.tree.nodes, wind_direction, material.shelter_coefficient, material.shelter_radius)
    compliance, share = _static_tip_compliance(modes, marker_node, shelter)
    omega2 = (2 * np.pi * modes.frequencies) ** 2
    # the tip oscillator: harmonic mean of the modal omega^2, weighted by each mode's share of the static deflection
    weight = (share / omega2[None, :]).sum(axis=1)
    # the clamped root has no share in any mode: give it the first mode's (its area is zero anyway)
    omega = np.sqrt(np.divide(share.sum(axis=1), weight, out=np.full(len(weight), omega2[0]), where=weight > 0))
    mass = modes.mass[marker_node]
    stiffness = mass * omega**2
    half_rho_cd = 0.5 * material.air_density * material.drag_coefficient
    # k s = 1/2 rho C_D A q with s = compliance q for every q: A = k compliance / (1/2 rho C_D)
    area = stiffness[:, None, None] * compliance / half_rho_cd
    return MarkerDynamics(mass=mass, damping=2 * material.damping_ratio * mass * omega, stiffness=stiffness,
                          area=area, drag_coefficient=material.drag_coefficient, air_density=material.air_density,
                          is_free_wind=wind_direction is not None)


def nearest_tree_nodes(tree_nodes: np.ndarray, rest: np.ndarray, max_distance: float) -> np.ndarray:
    """(M,) int64 tree node nearest to each marker's rest position (a marker sits on a branch).

    Raises CaptureContentError naming the first marker farther than ``max_distance`` metres
    (the traces do not come from this tree, or the layers disagree on units or placement).
    """
    distance, index = scipy.spatial.cKDTree(tree_nodes).query(rest)
    far = np.flatnonzero(distance > max_distance)
    require(len(far) == 0, CaptureContentError,
            f"marker {int(far[0]) if len(far) else 0} rests {float(distance.max()):.3g} m from the nearest tree node "
            f"(more than {max_distance} m): is the tree the captured one?")
    return index.astype(np.int64)


def marker_dynamics_default(n_markers: int, params: EstimateParams,
                            material: BranchMaterial | None = None) -> MarkerDynamics:
    """The same ``m, c, k, A`` for every tip from ``params`` and ``material`` (no tree model)."""
    material = material or BranchMaterial()
    require(n_markers >= 1, CaptureContentError, "no markers to estimate the wind from")
    omega = 2 * np.pi * params.sway_frequency
    mass = np.full(n_markers, params.tip_mass)
    return MarkerDynamics(mass=mass, damping=2 * material.damping_ratio * mass * omega, stiffness=mass * omega**2,
                          area=np.tile(params.tip_area * np.eye(3), (n_markers, 1, 1)),
                          drag_coefficient=material.drag_coefficient, air_density=material.air_density,
                          is_free_wind=False)


def estimate_tip_wind(positions: np.ndarray, rest: np.ndarray, rate: float, dynamics: MarkerDynamics,
                      params: EstimateParams | None = None) -> np.ndarray:
    """Wind velocity at every tip and frame (eq. 6.3-6.5, corrected).

    Parameters
    ----------
    positions : (F, M, 3) float
        Labeled tip traces, metres, NaN in gaps.
    rest : (M, 3) float
        Rest positions, metres (:func:`rest_positions`).
    rate : float
        Capture rate, frames per second (time step ``1 / rate``).
    dynamics : MarkerDynamics
    params : EstimateParams

    Returns
    -------
    (F, M, 3) float64 wind velocity in m/s at the tips, NaN where a tip is
    missing or too close to a gap to be differentiated, and for a marker of zero area.
    """
    params = params or EstimateParams()
    positions = np.asarray(positions, dtype=np.float64)
    require(positions.ndim == 3 and positions.shape[2] == 3, CaptureContentError,
            f"tip traces must have shape (F, M, 3), got {positions.shape}")
    require(positions.shape[1] == dynamics.n_markers and np.shape(rest) == (dynamics.n_markers, 3), ParameterError,
            f"need {dynamics.n_markers} markers in the traces, the rest pose and the dynamics")
    require(rate > 0, ParameterError, f"rate must be positive, got {rate}")
    velocity, acceleration = differentiate_traces(positions, rate, params.derivative_window(rate))
    displacement = positions - rest[None]  # s: displacement from rest (DESIGN.md), not q^t - q^(t-1)
    force = (dynamics.mass[None, :, None] * acceleration + dynamics.damping[None, :, None] * velocity
             + dynamics.stiffness[None, :, None] * displacement)  # eq. 6.3 with the restoring forces' signs corrected
    half_rho_cd = 0.5 * dynamics.air_density * dynamics.drag_coefficient
    inverse = np.linalg.pinv(half_rho_cd * dynamics.area, rcond=params.area_rcond)
    pressure = np.einsum("mab,fmb->fma", inverse, force)  # |V| V, m^2/s^2 (eq. 6.4 solved for V^2)
    magnitude = np.linalg.norm(pressure, axis=-1, keepdims=True)
    relative = pressure / np.sqrt(np.where(magnitude > 0, magnitude, 1.0))  # eq. 6.5: direction F/|F|, size sqrt
    wind = relative + velocity  # eq. 6.5 is relative to the moving branch (DESIGN.md)
    wind[:, ~np.any(dynamics.area != 0, axis=(1, 2))] = np.nan  # a marker no wind can move (the clamped root)
    return wind


def dominant_direction(tip_wind: np.ndarray) -> np.ndarray:
    """(3,) unit mean direction of an (F, M, 3) wind estimate (NaN ignored); +x if there is no wind."""
    mean = np.nanmean(tip_wind.reshape(-1, 3), axis=0) if np.isfinite(tip_wind).any() else np.zeros(3)
    norm = np.linalg.norm(mean)
    return mean / norm if norm > 0 else np.array([1.0, 0.0, 0.0])


def estimate_capture_wind(positions: np.ndarray, rate: float, params: EstimateParams | None = None, *,
                          modes: BranchModes | None = None, marker_node: np.ndarray | None = None,
                          material: BranchMaterial | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Free wind at the tips of a tip capture, with or without the tree model.

    With ``modes`` and ``marker_node`` the calibration needs the wind
    direction for the sheltering, so it runs twice: unsheltered to find the
    dominant direction, then sheltered along it. Without them the default
    constants are used and the estimate is divided by the tips' own
    :func:`crown_shelter`.

    Parameters
    ----------
    positions : (F, M, 3) float
        Tip traces, metres, NaN gaps; the first ``params.rest_frames`` frames are still.
    rate : float
        Frames per second.

    Returns
    -------
    tip_wind : (F, M, 3) float64, free wind in m/s at the tips (NaN where unknown).
    rest : (M, 3) float64, rest positions.
    """
    params = params or EstimateParams()
    positions = np.asarray(positions, dtype=np.float64)
    require(positions.ndim == 3 and positions.shape[1] >= 1 and positions.shape[2] == 3, CaptureContentError,
            f"tip traces must have shape (F, M, 3) with M >= 1, got {positions.shape}")
    require(bool(np.isfinite(positions).any()), CaptureContentError, "the tip traces hold no finite sample")
    require(positions.shape[0] > params.rest_frames, CaptureContentError,
            f"{positions.shape[0]} frames: need more than the {params.rest_frames} rest frames")
    rest = rest_positions(positions, params.rest_frames)
    if modes is not None:
        require(marker_node is not None, ParameterError, "marker_node is needed with a tree model")
        felt = estimate_tip_wind(positions, rest, rate, marker_dynamics_from_modes(modes, marker_node), params)
        direction = dominant_direction(felt)
        dynamics = marker_dynamics_from_modes(modes, marker_node, wind_direction=direction)
        return estimate_tip_wind(positions, rest, rate, dynamics, params), rest
    material = material or BranchMaterial()
    felt = estimate_tip_wind(positions, rest, rate, marker_dynamics_default(positions.shape[1], params, material), params)
    shelter = crown_shelter(rest, dominant_direction(felt), material.shelter_coefficient, material.shelter_radius)
    return felt / shelter[None, :, None], rest


__all__ = [
    "EstimateParams",
    "MarkerDynamics",
    "differentiate_traces",
    "dominant_direction",
    "estimate_capture_wind",
    "estimate_tip_wind",
    "marker_dynamics_default",
    "marker_dynamics_from_modes",
    "nearest_tree_nodes",
    "rest_positions",
]
