"""Wind fields estimated from captured tree motion and replayed on any tree (dissertation ch. 6, 6.3.3).

Pure numpy/scipy, no pxr (the USD side is :mod:`nrusd.usd.wind`):

* :mod:`~nrusd.wind.estimate` -- per-tip wind from the drag inversion of eq. 6.1-6.5;
* :mod:`~nrusd.wind.grid` -- the 10 x 10 x 10 grid, linear/nearest interpolation, 5-frame averaging;
* :mod:`~nrusd.wind.turbulence` -- k-epsilon tke (eq. 6.7, 6.8) and eq. 6.6's von Karman noise;
* :mod:`~nrusd.wind.replay` -- any tree swayed by the field, sheltered by its crown;
* :mod:`~nrusd.wind.metrics` -- recovery, sway and spectrum figures.
"""
from nrusd.wind.estimate import (
    EstimateParams,
    MarkerDynamics,
    estimate_capture_wind,
    estimate_tip_wind,
    marker_dynamics_default,
    marker_dynamics_from_modes,
    rest_positions,
)
from nrusd.wind.grid import GridParams, WindField, grid_tip_wind, sample_field
from nrusd.wind.replay import FieldWind, ReplayParams, animate_tree, tree_from_chains
from nrusd.wind.turbulence import (
    TurbulenceParams,
    decay_k_epsilon,
    evolve_tke,
    spectral_noise,
    turbulent_velocity,
)

__all__ = [
    "EstimateParams",
    "FieldWind",
    "GridParams",
    "MarkerDynamics",
    "ReplayParams",
    "TurbulenceParams",
    "WindField",
    "animate_tree",
    "decay_k_epsilon",
    "estimate_capture_wind",
    "estimate_tip_wind",
    "evolve_tke",
    "grid_tip_wind",
    "marker_dynamics_default",
    "marker_dynamics_from_modes",
    "rest_positions",
    "sample_field",
    "spectral_noise",
    "tree_from_chains",
    "turbulent_velocity",
]
