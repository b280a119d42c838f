"""Replaying an estimated wind field on any tree (dissertation 6.3.3, "Wind effects on a tree", "Tree effects on wind").

The gridded mean flow plus the k-epsilon turbulence of eq. 6.6 drives the
damped mass-spring branch hierarchy of :mod:`nrusd.tree.dynamics` ("Tree
Animation": "when the density, stiffness, and damping coefficients match the
estimates used to calculate wind velocity, the resulting motion is similar to
the original motion"). The field is the free wind (the estimate was
calibrated with the capture tree's sheltering), so the animated tree shelters
itself: :func:`~nrusd.tree.dynamics.crown_shelter` attenuates the wind on its
leeward side through the crown depth upstream, the global "tree effects on
wind", with the same profile the estimate's calibration used. The Lagrangian
particles with the per-particle damping of eq. 6.9 are not modelled. Tried
as ``(1 - beta)`` per proxy sphere crossed on a straight streamline, they
shelter the default sapling (4 cm segments) too little: a streamline crosses
at most five spheres, ``beta`` = 0.02-0.05 takes at most 23 % of the wind,
and the leeward tips swayed 1.22x the windward ones, where the recording
shows 0.84 and the crown profile gives 0.82 (tree-tips seed 1).

The field is sampled trilinearly in space and linearly in time
(``scipy.interpolate.RegularGridInterpolator`` over x, y, z and the frame
index); points outside the grid take the nearest boundary value.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.interpolate

from nrusd.errors import LayerContentError, ParameterError, require
from nrusd.tree.dynamics import (
    BranchMaterial,
    SwayResult,
    build_branch_modes,
    simulate_sway,
)
from nrusd.tree.model import TreeStructure
from nrusd.wind.grid import WindField
from nrusd.wind.turbulence import TurbulenceParams, turbulent_velocity

CHAIN_JOIN_TOLERANCE = 1e-4  # m: a branch curve's first vertex is its parent's node (float32 in USD)


@dataclass(frozen=True)
class ReplayParams:
    """How a wind field is applied to a tree (6.3.3)."""

    align: bool = field(default=True, metadata={"help": "centre the tree's crown on the wind field"})
    # 6.4: the animated tree stands where the captured one stood ("aligned so that the wind direction is the same")
    turbulence: bool = field(default=True, metadata={"help": "add the k-epsilon turbulence of eq. 6.6"})
    # Fig. 6.7: without tke the sway arcs overlap; with it each sway differs a little
    seed: int = field(default=0, metadata={"help": "seed of the turbulence noise"})

    def __post_init__(self) -> None:
        require(isinstance(self.seed, (int, np.integer)) and self.seed >= 0, ParameterError,
                f"seed must be a non-negative integer, got {self.seed!r}")


class FieldWind:
    """A :data:`~nrusd.tree.dynamics.WindFunction` over a gridded, time-sampled velocity.

    Parameters
    ----------
    field_ : WindField
        Grid geometry and rate.
    velocity : (F, nx, ny, nz, 3) float
        Velocity per cell and frame, m/s (the mean flow, or eq. 6.6's ``V``).
    offset : (3,) float
        Added to the query points before sampling, metres (tree -> field placement).
    """

    def __init__(self, field_: WindField, velocity: np.ndarray, offset: np.ndarray | None = None) -> None:
        require(velocity.shape == field_.velocity.shape, ParameterError,
                f"velocity must have the field's shape {field_.velocity.shape}, got {velocity.shape}")
        self._lower, self._upper = field_.bounds()
        self._rate = field_.rate
        self._last = field_.n_frames - 1
        self._offset = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64)
        frames = np.arange(field_.n_frames, dtype=np.float64)
        if field_.n_frames == 1:  # one frame: a steady field, held over time
            frames, velocity = np.array([0.0, 1.0]), np.concatenate([velocity, velocity])
        self._interpolator = scipy.interpolate.RegularGridInterpolator(
            (*field_.axes(), frames), np.moveaxis(velocity, 0, 3), method="linear")

    def __call__(self, t: float, points: np.ndarray) -> np.ndarray:
        """(N, 3) velocity in m/s at ``points`` (N, 3) metres and ``t`` seconds (held after the last frame)."""
        inside = np.clip(np.asarray(points, dtype=np.float64) + self._offset, self._lower, self._upper)
        frame = np.full((len(inside), 1), min(max(t * self._rate, 0.0), max(self._last, 1e-9)))
        return self._interpolator(np.hstack([inside, frame]))


def tree_from_chains(points: np.ndarray, curve_vertex_counts: np.ndarray, widths: np.ndarray | None = None) -> TreeStructure:
    """Rebuild a :class:`TreeStructure` from branch curves (``TreeStructure.branches()`` order).

    The first curve starts at the root; every later curve starts at a vertex
    of an earlier one (its junction), as :func:`nrusd.usd.tree.branch_curves` writes them.

    Parameters
    ----------
    points : (P, 3) float
        Curve vertices, metres.
    curve_vertex_counts : (C,) int
    widths : (P,) float, optional
        Branch diameters, metres (radius = width / 2).
    """
    points = np.asarray(points, dtype=np.float64)
    counts = np.asarray(curve_vertex_counts, dtype=np.int64)
    require(len(counts) >= 1 and int(counts.sum()) == len(points) and bool(np.all(counts >= 2)), LayerContentError,
            "branch curves need at least one curve of >= 2 vertices")
    require(bool(np.isfinite(points).all()), LayerContentError, "branch curve points contain NaN or inf")
    widths = np.zeros(len(points)) if widths is None else np.asarray(widths, dtype=np.float64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    nodes, parent, radius = [], [], []
    for curve, (start, count) in enumerate(zip(starts, counts)):
        if curve == 0:
            base, first = -1, start
        else:
            distance = np.linalg.norm(np.asarray(nodes) - points[start], axis=1)
            base = int(np.argmin(distance))
            require(distance[base] <= CHAIN_JOIN_TOLERANCE, LayerContentError,
                    f"branch curve {curve} does not start on an earlier branch ({distance[base]:.3g} m away)")
            first = start + 1
        for vertex in range(first, start + count):
            parent.append(base if vertex == first else len(nodes) - 1)
            nodes.append(points[vertex])
            radius.append(widths[vertex] / 2)
    return TreeStructure(np.asarray(nodes), np.asarray(parent), np.asarray(radius))


def crown_box_centre(tree: TreeStructure) -> np.ndarray:
    """(3,) centre of the bounding box of the tree's tips (the nodes a tip capture would mark), metres."""
    tips = tree.nodes[tree.n_children() == 0]
    return (tips.min(axis=0) + tips.max(axis=0)) / 2


def animate_tree(tree: TreeStructure, field_: WindField, params: ReplayParams | None = None, *,
                 turbulence: TurbulenceParams | None = None, material: BranchMaterial | None = None,
                 n_frames: int | None = None, progress: Callable[[int], None] | None = None) -> SwayResult:
    """Sway ``tree`` in the wind field (6.3.3 "Tree Animation"), sheltered by its own crown.

    Parameters
    ----------
    tree : TreeStructure
        Any tree at rest, metres, Y up.
    field_ : WindField
        Mean flow and tke (:func:`~nrusd.wind.turbulence.evolve_tke`).
    params : ReplayParams
    turbulence : TurbulenceParams
        Eq. 6.6's constants (used when ``params.turbulence``).
    material : BranchMaterial
        The tree's biomechanics; the estimate's constants for a faithful replay.
    n_frames : int, optional
        Frames to simulate at the field's rate (default the field's length; the last frame is held after it).
    progress : callable(int), optional
        Called with 1 after every simulated frame.

    Returns
    -------
    SwayResult with (F, N, 3) node positions in the tree's own frame.
    """
    params = params or ReplayParams()
    n_frames = field_.n_frames if n_frames is None else int(n_frames)
    require(n_frames >= 1, ParameterError, f"n_frames must be >= 1, got {n_frames}")
    velocity = turbulent_velocity(field_, turbulence, params.seed) if params.turbulence and field_.n_frames >= 2 \
        else field_.velocity
    offset = field_.centre() - crown_box_centre(tree) if params.align else None
    direction = field_.mean_direction()
    wind = FieldWind(field_, velocity, offset)
    modes = build_branch_modes(tree, material, field_.rate)
    if progress is not None:
        sample = wind

        def wind(t: float, points: np.ndarray) -> np.ndarray:  # simulate_sway samples the wind once per frame
            progress(1)
            return sample(t, points)
    return simulate_sway(modes, wind, n_frames, field_.rate, wind_direction=direction)


__all__ = ["FieldWind", "ReplayParams", "animate_tree", "crown_box_centre", "tree_from_chains"]
