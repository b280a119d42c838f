"""Sub-grid turbulence: a k-epsilon budget per grid cell and frequency-tuned noise (6.3.3, eq. 6.6-6.8).

* Production ``P = 2 nu_t S:S`` with the eddy viscosity ``nu_t = C_mu k^2 / eps``
  and ``S`` the strain rate of the gridded mean flow (Pope 2000, Turbulent
  Flows, 10.4; Pfaff et al. 2010; Selino & Jones [51]).
* Eq. 6.7, ``dk/dt = P - eps``, ``deps/dt = C_eps1 P eps / k - C_eps2 eps^2 / k``,
  is stepped with the destruction terms implicit (Patankar's positive
  scheme), so ``k`` and ``eps`` stay positive at any time step.
* Without production, eq. 6.8's free decay is exact:
  ``k = k0 (t / t0)^-n``, ``eps = eps0 (t / t0)^-(n+1)`` with
  ``n = 1 / (C_eps2 - 1)`` and ``t0 = n k0 / eps0`` (DESIGN.md: the printed
  ``t0 = n^(k0/eps0)`` is a typo; ``t0 = n k0 / eps0`` is what makes 6.8 solve 6.7).
* Eq. 6.6, ``V = v + alpha sqrt(k) N(t)``, with ``N`` Gaussian noise
  filtered in the frequency domain to the von Karman spectrum of the
  longitudinal wind (Simiu & Scanlan 1996, Wind Effects on Structures, 2.3;
  the "frequency distribution of turbulent flow" of Simiu [55]), whose
  inertial range falls as ``f^(-5/3)``.

The standard k-epsilon model over-produces in strained flow (homogeneous shear
grows without bound, Pope 2000 11.7; the stagnation-point anomaly, Durbin
1996), and a 10-cell grid over a swaying crown is all strain; ``k`` is
therefore limited to a turbulence intensity of ``max_intensity``. Nor can a
local budget make the turbulence the wind brings with it (from the fan, or
from upstream outdoors): started from still air, ``k`` would stay near zero
for the whole capture. ``k`` is therefore kept at or above the background
intensity ``min_intensity`` of the local mean speed (with ``eps`` raised to
match, ``eps = C_mu^(3/4) k^(3/2) / l``), and the budget of eq. 6.7/6.8 works
between the two limits.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from nrusd.errors import ParameterError, require
from nrusd.wind.grid import WindField

K_FLOOR = 1e-8  # m^2/s^2: k and eps stay above these so eps / k is defined in still air
EPS_FLOOR = 1e-10  # m^2/s^3


@dataclass(frozen=True)
class TurbulenceParams:
    """Parameters of the k-epsilon model and the noise (6.3.3, eq. 6.6-6.8)."""

    c_mu: float = field(default=0.09, metadata={"help": "eddy-viscosity constant C_mu"})  # Launder & Spalding 1974
    c_eps1: float = field(default=1.44, metadata={"help": "C_eps1 of eq. 6.7"})  # eq. 6.7
    c_eps2: float = field(default=1.92, metadata={"help": "C_eps2 of eq. 6.7 and 6.8"})  # eq. 6.7
    alpha: float = field(default=0.8165, metadata={"help": "weight of the turbulent velocity in eq. 6.6"})
    # sqrt(2/3): isotropic turbulence has k = 3/2 sigma^2, so sqrt(2 k / 3) N has the right variance
    min_intensity: float = field(default=0.1, metadata={"help": "background turbulence intensity sqrt(2k/3)/|v|"})
    # turbulence carried in with the wind (a fan jet: 0.1-0.4); the cell budget cannot make it, see module docstring
    max_intensity: float = field(default=0.6, metadata={"help": "largest turbulence intensity sqrt(2k/3)/|v|"})
    # FACTS.md: 0.64 measured sub-canopy (dyco-sonic); the limiter of the module docstring
    length_scale: float = field(default=1.0, metadata={"help": "von Karman integral length scale L, m"})
    # in-canopy eddies scale with the canopy height (Raupach et al. 1996): about half of a 2 m sapling
    min_spectrum_speed: float = field(default=0.5, metadata={"help": "lowest mean speed for the spectrum, m/s"})

    def __post_init__(self) -> None:
        for name in ("c_mu", "c_eps1", "length_scale", "min_spectrum_speed"):
            require(getattr(self, name) > 0, ParameterError, f"{name} must be positive, got {getattr(self, name)!r}")
        require(self.c_eps2 > 1, ParameterError, f"c_eps2 must be > 1 (eq. 6.8 n = 1/(c_eps2 - 1)), got {self.c_eps2}")
        require(self.alpha >= 0, ParameterError, f"alpha must be >= 0, got {self.alpha}")
        require(0 <= self.min_intensity <= self.max_intensity, ParameterError,
                f"need 0 <= min_intensity <= max_intensity, got {self.min_intensity}, {self.max_intensity}")
        require(self.max_intensity > 0, ParameterError, f"max_intensity must be positive, got {self.max_intensity}")

    @property
    def decay_exponent(self) -> float:
        """``n = 1 / (C_eps2 - 1)`` of eq. 6.8."""
        return 1.0 / (self.c_eps2 - 1.0)


def decay_k_epsilon(k0: np.ndarray, eps0: np.ndarray, elapsed: float | np.ndarray, c_eps2: float = 1.92):
    """Free decay of eq. 6.8 ``elapsed`` seconds after production stopped at ``(k0, eps0)``.

    ``t`` of eq. 6.8 runs from the virtual origin, so ``t = t0 + elapsed`` with
    ``t0 = n k0 / eps0`` and ``n = 1 / (C_eps2 - 1)``.

    Returns
    -------
    (k, eps) : arrays shaped like ``k0``, m^2/s^2 and m^2/s^3.
    """
    n = 1.0 / (c_eps2 - 1.0)
    t0 = n * k0 / eps0
    ratio = (t0 + elapsed) / t0
    return k0 * ratio**-n, eps0 * ratio ** -(n + 1)


def step_k_epsilon(k: np.ndarray, eps: np.ndarray, production: np.ndarray, dt: float, params: TurbulenceParams):
    """One step of eq. 6.7 where ``production > 0``, the exact decay of eq. 6.8 elsewhere.

    Destruction terms are implicit (``k' = (k + dt P) / (1 + dt eps / k)``), so
    the step keeps ``k, eps > 0`` for any ``dt``.

    Parameters
    ----------
    k, eps, production : arrays of one shape; m^2/s^2, m^2/s^3, m^2/s^3.
    dt : float
        Seconds.
    """
    rate = eps / k
    k_new = (k + dt * production) / (1 + dt * rate)
    eps_new = (eps + dt * params.c_eps1 * production * rate) / (1 + dt * params.c_eps2 * rate)
    k_free, eps_free = decay_k_epsilon(k, eps, dt, params.c_eps2)
    is_producing = production > 0
    return np.where(is_producing, k_new, k_free), np.where(is_producing, eps_new, eps_free)


def strain_rate_squared(velocity: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """``S:S`` (1/s^2) of one frame's (nx, ny, nz, 3) mean flow, ``S = (grad v + grad v^T) / 2``."""
    gradient = np.stack([np.stack(np.gradient(velocity[..., i], *spacing), axis=-1) for i in range(3)], axis=-2)
    strain = 0.5 * (gradient + np.swapaxes(gradient, -1, -2))
    return np.sum(strain**2, axis=(-1, -2))


def evolve_tke(field_: WindField, params: TurbulenceParams | None = None,
               progress: Callable[[int], None] | None = None) -> WindField:
    """Run the k-epsilon budget (eq. 6.7, 6.8) over every cell and frame; returns the field with ``tke``.

    ``k`` is held between the background and the largest intensity of the
    local mean speed (module docstring); where it is raised to the background,
    ``eps = C_mu^(3/4) k^(3/2) / l`` with the mixing length ``l`` the mean cell
    size (the sub-grid scale; Versteeg & Malalasekera 2007, 3.7).
    """
    params = params or TurbulenceParams()
    dt = 1.0 / field_.rate
    length = float(np.mean(field_.spacing))
    speed = np.linalg.norm(field_.velocity, axis=-1)
    k = np.full(speed.shape[1:], K_FLOOR)
    eps = np.full(speed.shape[1:], EPS_FLOOR)
    tke = np.empty(speed.shape)
    for frame in range(field_.n_frames):
        if frame:
            production = 2 * params.c_mu * k**2 / eps * strain_rate_squared(field_.velocity[frame], field_.spacing)
            k, eps = step_k_epsilon(k, eps, production, dt, params)
        background = np.maximum(1.5 * (params.min_intensity * speed[frame]) ** 2, K_FLOOR)
        is_raised = k < background
        k = np.clip(k, background, np.maximum(1.5 * (params.max_intensity * speed[frame]) ** 2, background))
        eps = np.where(is_raised, np.maximum(eps, params.c_mu**0.75 * k**1.5 / length), np.maximum(eps, EPS_FLOOR))
        tke[frame] = k
        if progress is not None:
            progress(1)
    return replace(field_, tke=tke)


def von_karman_spectrum(frequency: np.ndarray, sigma: float, length_scale: float, mean_speed: float) -> np.ndarray:
    """One-sided longitudinal von Karman spectrum ``S(f)`` in (m/s)^2/Hz (Simiu & Scanlan 1996).

    ``S(f) = 4 sigma^2 (L / U) / (1 + 70.8 (f L / U)^2)^(5/6)``: flat below
    ``U / (8.4 L)``, ``f^(-5/3)`` above it (the inertial range).
    """
    reduced = np.asarray(frequency, dtype=np.float64) * length_scale / mean_speed
    return 4 * sigma**2 * (length_scale / mean_speed) / (1 + 70.8 * reduced**2) ** (5 / 6)


def spectral_noise(n_samples: int, shape: tuple[int, ...], rate: float, mean_speed: float, length_scale: float,
                   rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise filtered in the frequency domain to the von Karman spectrum, unit variance.

    Parameters
    ----------
    n_samples : int
        Samples in time at ``rate`` Hz.
    shape : tuple of int
        Independent series per sample (e.g. ``(n_cells, 3)``).

    Returns
    -------
    (n_samples, *shape) float64, zero mean and unit standard deviation per series.
    """
    require(n_samples >= 2, ParameterError, f"noise needs at least 2 samples, got {n_samples}")
    white = rng.standard_normal((n_samples, *shape))
    frequency = np.fft.rfftfreq(n_samples, d=1.0 / rate)
    gain = np.sqrt(von_karman_spectrum(frequency, 1.0, length_scale, mean_speed))
    gain[0] = 0.0  # the mean flow is v, the noise has none
    coloured = np.fft.irfft(np.fft.rfft(white, axis=0) * gain.reshape(-1, *([1] * len(shape))), n=n_samples, axis=0)
    return coloured / np.maximum(coloured.std(axis=0, keepdims=True), 1e-12)


def turbulent_velocity(field_: WindField, params: TurbulenceParams | None = None, seed: int = 0) -> np.ndarray:
    """Eq. 6.6 on every cell: ``V = v + alpha sqrt(k) N(t)``.

    The noise is independent per cell and component (the sub-grid eddies are
    smaller than a cell) and continuous in space through the trilinear
    sampling of :func:`~nrusd.wind.grid.sample_field`.

    Returns
    -------
    (F, nx, ny, nz, 3) float64 wind velocity, m/s.
    """
    params = params or TurbulenceParams()
    speed = np.linalg.norm(field_.velocity, axis=-1)
    mean_speed = max(float(speed.mean()), params.min_spectrum_speed)
    noise = spectral_noise(field_.n_frames, field_.velocity.shape[1:], field_.rate, mean_speed, params.length_scale,
                           np.random.default_rng(seed))
    return field_.velocity + params.alpha * np.sqrt(field_.tke)[..., None] * noise


__all__ = [
    "TurbulenceParams",
    "decay_k_epsilon",
    "evolve_tke",
    "spectral_noise",
    "step_k_epsilon",
    "strain_rate_squared",
    "turbulent_velocity",
    "von_karman_spectrum",
]
