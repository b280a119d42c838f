"""The grid-based wind velocity field (dissertation 6.3.3, "Wind Velocity Field").

The sparse per-tip estimates of each frame are interpolated linearly onto a
10 x 10 x 10 grid over the capture volume (Delaunay-linear inside the tips'
hull, nearest tip outside it: Fig. 6.3's blue arrows), then every cell is
averaged over 5 neighbouring frames for temporal continuity.

Arrays are (F, nx, ny, nz[, 3]) with x, y, z the stage axes; cell ``(i, j, l)``
is centred at ``origin + (i, j, l) * spacing``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.interpolate
import scipy.ndimage
import scipy.spatial

from nrusd.errors import CaptureContentError, ParameterError, require


@dataclass(frozen=True)
class GridParams:
    """Parameters of the gridded wind field (6.3.3)."""

    resolution: int = field(default=10, metadata={"help": "cells along each axis"})  # 6.3.3: "10 * 10 * 10"
    padding: float = field(default=0.25, metadata={"help": "margin around the capture volume, share of its size"})
    # the tips sway out of their rest hull; a quarter of the crown keeps every sample inside the grid
    n_average: int = field(default=5, metadata={"help": "frames averaged per cell for temporal continuity"})
    # 6.3.3: "velocity values over the neighboring 5 frames are averaged"

    def __post_init__(self) -> None:
        require(2 <= self.resolution <= 128, ParameterError, f"resolution must be in [2, 128], got {self.resolution}")
        require(self.padding >= 0, ParameterError, f"padding must be >= 0, got {self.padding}")
        require(self.n_average >= 1 and self.n_average % 2 == 1, ParameterError,
                f"n_average must be odd and >= 1, got {self.n_average}")


@dataclass(frozen=True)
class WindField:
    """A time-sampled wind field on a regular grid (the ``NrWindField`` prim).

    Parameters
    ----------
    origin : (3,) float64
        Centre of cell (0, 0, 0), metres.
    spacing : (3,) float64
        Cell size along x, y, z, metres.
    velocity : (F, nx, ny, nz, 3) float64
        Mean wind velocity per cell and frame, m/s.
    tke : (F, nx, ny, nz) float64
        Turbulent kinetic energy ``k`` per cell and frame, m^2/s^2 (zeros before the k-epsilon pass).
    rate : float
        Frames per second.
    """

    origin: np.ndarray
    spacing: np.ndarray
    velocity: np.ndarray
    tke: np.ndarray
    rate: float

    def __post_init__(self) -> None:
        velocity = np.asarray(self.velocity, dtype=np.float64)
        require(velocity.ndim == 5 and velocity.shape[-1] == 3 and velocity.shape[0] >= 1, CaptureContentError,
                f"wind velocity must have shape (F, nx, ny, nz, 3), got {velocity.shape}")
        tke = np.asarray(self.tke, dtype=np.float64)
        require(tke.shape == velocity.shape[:-1], CaptureContentError,
                f"tke must have shape {velocity.shape[:-1]}, got {tke.shape}")
        require(bool(np.isfinite(velocity).all() and np.isfinite(tke).all()), CaptureContentError,
                "wind field holds NaN or inf")
        require(bool((tke >= 0).all()), CaptureContentError, "tke must be >= 0")
        spacing = np.asarray(self.spacing, dtype=np.float64)
        require(spacing.shape == (3,) and bool(np.all(spacing > 0)), CaptureContentError, "spacing must be 3 positive sizes")
        require(self.rate > 0, ParameterError, f"rate must be positive, got {self.rate}")
        object.__setattr__(self, "velocity", velocity)
        object.__setattr__(self, "tke", tke)
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "origin", np.asarray(self.origin, dtype=np.float64).reshape(3))

    @property
    def n_frames(self) -> int:
        return self.velocity.shape[0]

    @property
    def dimensions(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.velocity.shape[1:4])

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell-centre coordinates along x, y and z, metres."""
        return tuple(self.origin[a] + self.spacing[a] * np.arange(n) for a, n in enumerate(self.dimensions))

    def cell_centres(self) -> np.ndarray:
        """(nx * ny * nz, 3) cell centres in C order over (x, y, z)."""
        return np.stack(np.meshgrid(*self.axes(), indexing="ij"), axis=-1).reshape(-1, 3)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) corners of the cell centres' box, metres."""
        return self.origin, self.origin + self.spacing * (np.asarray(self.dimensions) - 1)

    def centre(self) -> np.ndarray:
        lower, upper = self.bounds()
        return (lower + upper) / 2

    def mean_direction(self) -> np.ndarray:
        """(3,) unit direction of the field's mean velocity; +x for a still field."""
        mean = self.velocity.reshape(-1, 3).mean(axis=0)
        norm = np.linalg.norm(mean)
        return mean / norm if norm > 0 else np.array([1.0, 0.0, 0.0])


def grid_box(points: np.ndarray, params: GridParams) -> tuple[np.ndarray, np.ndarray]:
    """(origin, spacing) of a ``resolution``-cube grid over the finite ``points`` (..., 3), padded."""
    flat = points.reshape(-1, 3)
    flat = flat[np.isfinite(flat).all(axis=1)]
    require(len(flat) > 0, CaptureContentError, "no finite tip position to lay the wind grid over")
    lower, upper = flat.min(axis=0), flat.max(axis=0)
    size = upper - lower
    # a flat capture (all tips in one plane) still gets a box: pad by the largest extent
    margin = params.padding * np.maximum(size, max(float(size.max()), 0.1) * 0.25)
    lower, upper = lower - margin, upper + margin
    return lower, (upper - lower) / (params.resolution - 1)


def _interpolate_frame(points: np.ndarray, values: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Linear inside the Delaunay hull of ``points``, nearest ``points`` outside it (6.3.3, Fig. 6.3)."""
    nearest = values[scipy.spatial.cKDTree(points).query(cells)[1]]
    if len(points) < 4:
        return nearest
    try:
        linear = scipy.interpolate.LinearNDInterpolator(points, values)(cells)
    except scipy.spatial.QhullError:  # coplanar tips: no 3-D hull to interpolate in
        return nearest
    return np.where(np.isfinite(linear), linear, nearest)


def grid_tip_wind(positions: np.ndarray, tip_wind: np.ndarray, rate: float, params: GridParams | None = None,
                  progress: Callable[[int], None] | None = None) -> WindField:
    """Interpolate per-tip wind estimates onto the grid, frame by frame, and average over frames.

    Parameters
    ----------
    positions : (F, M, 3) float
        Tip positions per frame, metres, NaN where missing.
    tip_wind : (F, M, 3) float
        Wind at the tips, m/s, NaN where unknown (:func:`~nrusd.wind.estimate.estimate_tip_wind`).
    rate : float
        Frames per second.
    progress : callable(int), optional
        Called with the number of frames done since the last call.

    Returns
    -------
    WindField with zero ``tke``. A frame with no estimate takes the nearest
    frame's field (in time) before the averaging.
    """
    params = params or GridParams()
    positions = np.asarray(positions, dtype=np.float64)
    tip_wind = np.asarray(tip_wind, dtype=np.float64)
    require(positions.shape == tip_wind.shape and positions.ndim == 3, CaptureContentError,
            f"positions {positions.shape} and tip wind {tip_wind.shape} must both be (F, M, 3)")
    usable = np.isfinite(positions).all(axis=-1) & np.isfinite(tip_wind).all(axis=-1)
    require(bool(usable.any()), CaptureContentError, "no frame has a finite wind estimate")
    origin, spacing = grid_box(positions, params)
    n = params.resolution
    axes = [origin[a] + spacing[a] * np.arange(n) for a in range(3)]
    cells = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    n_frames = len(positions)
    velocity = np.zeros((n_frames, n**3, 3))
    for frame in range(n_frames):
        keep = usable[frame]
        if keep.any():
            velocity[frame] = _interpolate_frame(positions[frame, keep], tip_wind[frame, keep], cells)
        if progress is not None:
            progress(1)
    has_estimate = usable.any(axis=1)
    if not has_estimate.all():
        known = np.flatnonzero(has_estimate)
        source = known[np.abs(np.arange(n_frames)[:, None] - known[None, :]).argmin(axis=1)]
        velocity = velocity[source]
    velocity = scipy.ndimage.uniform_filter1d(velocity, params.n_average, axis=0, mode="nearest")
    velocity = velocity.reshape(n_frames, n, n, n, 3)
    return WindField(origin=origin, spacing=spacing, velocity=velocity, tke=np.zeros(velocity.shape[:-1]), rate=rate)


def sample_field(grid_values: np.ndarray, field_: WindField, points: np.ndarray) -> np.ndarray:
    """Trilinear samples of per-cell values at ``points`` (N, 3), clamped to the grid (nearest outside).

    Parameters
    ----------
    grid_values : (nx, ny, nz, ...) float
        Values on the cells of ``field_`` (one frame).
    """
    lower, upper = field_.bounds()
    inside = np.clip(points, lower, upper)
    interpolator = scipy.interpolate.RegularGridInterpolator(field_.axes(), grid_values, method="linear")
    return interpolator(inside)


__all__ = ["GridParams", "WindField", "grid_box", "grid_tip_wind", "sample_field"]
