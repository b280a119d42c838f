"""Synthetic scenes with ground truth, and the registry that ``make_scene`` and ``nrusd synth`` use.

A scene factory is ``factory(seed, *, duration, artifacts, **params) ->
SyntheticScene``. Rope scenes register from :mod:`rope_scenes`, tree scenes
from :mod:`tree_scenes`; any other module can :func:`register_scene`.

Randomness: a scene's seed is split with ``numpy.random.SeedSequence`` into
one stream for the motion and one for the artifacts, so the same seed
gives the same true motion whatever the artifact parameters.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Callable

import numpy as np

from nrusd.capture.model import CaptureMeta, LabeledTraces, UnlabeledFrames
from nrusd.capture.rigs.artifacts import ArtifactParams, observe_markers
from nrusd.errors import ParameterError, require
from nrusd.rope.structure import RopeStructure

CAPTURE_RATE = 100.0  # Hz: 3.3 and 2.3 record at 100 frames per second
MIN_STATIONARY_SECONDS = 1.0  # 3.4.1: the markers stay still "for approximately one second"


@dataclass(frozen=True)
class SyntheticScene:
    """A synthetic capture and the truth behind it.

    Parameters
    ----------
    name : str
        Registry name of the scene.
    seed : int
    frames : UnlabeledFrames
        The raw capture with artifacts, shuffled within each frame;
        ``frames.labels`` is the true marker column of each point, -1 for a
        ghost reflection, the original's column for a split duplicate.
    truth : LabeledTraces
        ``(F, M, 3)`` true, jitter-free position of every marker in every
        frame, no gaps, all ``MEASURED``.
    stationary_frames : int
        Length of the stationary prefix (3.4.1), at least one second.
    """

    name: str
    seed: int
    frames: UnlabeledFrames
    truth: LabeledTraces
    stationary_frames: int

    def __post_init__(self) -> None:
        require(self.frames.n_frames == self.truth.n_frames, ParameterError,
                f"scene {self.name}: frames and truth differ in frame count")
        require(self.stationary_frames >= MIN_STATIONARY_SECONDS * self.truth.rate - 1e-9, ParameterError,
                f"scene {self.name}: the stationary prefix must last at least {MIN_STATIONARY_SECONDS:g} s")

    @property
    def n_frames(self) -> int:
        return self.truth.n_frames

    @property
    def n_markers(self) -> int:
        return self.truth.n_markers

    @property
    def rate(self) -> float:
        return self.truth.rate

    def visible_samples(self) -> np.ndarray:
        """(F, M) bool: the cameras saw marker ``j`` in frame ``i`` (a point with its label is there).

        False marks an occlusion or a dropped frame: the gaps a tracker should leave or fill.
        """
        visible = np.zeros((self.n_frames, self.n_markers), dtype=bool)
        labels = self.frames.labels
        seen = labels >= 0
        visible[self.frames.frame_of_point()[seen], labels[seen]] = True
        return visible


@dataclass(frozen=True)
class RopeScene(SyntheticScene):
    """A rope or ribbon scene (3.5) and its truth.

    Parameters
    ----------
    rope_of_trace : (M,) int64
        Rope index of each marker column; -1 for actor and wand markers.
    order_along_rope : (M,) int64
        0 at the anchored (or first) end of its rope, -1 off the ropes.
    structure : RopeStructure
        The true ropes as ordered marker columns, rest lengths = arc length
        between consecutive markers in metres.
    curves : (F, C, K, 3) float64
        True rope centrelines, K samples per rope from the first end, metres.
    normals : (F, C, K, 3) float64 or None
        Unit ribbon normals at the centreline samples; None for round ropes.
    widths : (C,) float64
        Rope diameter or ribbon width in metres.
    """

    rope_of_trace: np.ndarray
    order_along_rope: np.ndarray
    structure: RopeStructure
    curves: np.ndarray
    normals: np.ndarray | None = None
    widths: np.ndarray | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        n_frames, n_markers = self.truth.n_frames, self.truth.n_markers
        require(self.rope_of_trace.shape == (n_markers,) and self.order_along_rope.shape == (n_markers,),
                ParameterError, f"scene {self.name}: rope_of_trace and order_along_rope must be ({n_markers},)")
        require(self.curves.ndim == 4 and self.curves.shape[0] == n_frames and self.curves.shape[3] == 3,
                ParameterError, f"scene {self.name}: curves must be (F, C, K, 3), got {self.curves.shape}")
        require(self.normals is None or self.normals.shape == self.curves.shape, ParameterError,
                f"scene {self.name}: normals must have the shape of curves")
        if self.widths is not None:
            require(np.shape(self.widths) == (self.curves.shape[1],), ParameterError,
                    f"scene {self.name}: widths must be (C,)")

    @property
    def n_ropes(self) -> int:
        return self.structure.n_ropes


SceneFactory = Callable[..., SyntheticScene]
SCENES: dict[str, SceneFactory] = {}


def register_scene(name: str, factory: SceneFactory) -> SceneFactory:
    """Add ``factory(seed, *, duration, artifacts, **params) -> SyntheticScene`` under ``name``.

    Returns the factory, so it can be used as ``register_scene("x", make_x)``
    right after a definition. Registering a taken name is an error.
    """
    require(name not in SCENES or SCENES[name] is factory, ParameterError, f"scene {name!r} is already registered")
    SCENES[name] = factory
    return factory


def make_scene(
    name: str,
    seed: int = 0,
    *,
    duration: float | None = None,
    artifacts: ArtifactParams | None = None,
    **params,
) -> SyntheticScene:
    """Build the registered scene ``name``, deterministically from ``seed``.

    ``duration`` in seconds includes the stationary prefix (None: the scene's
    default); ``artifacts`` defaults to ``ArtifactParams()``; ``params`` go to
    the scene factory (e.g. ``n_ropes`` for "dangling-ropes").
    """
    require(name in SCENES, ParameterError,
            f"unknown scene {name!r}; known scenes: {', '.join(sorted(SCENES)) or 'none'}")
    require(isinstance(seed, (int, np.integer)) and seed >= 0, ParameterError,
            f"seed must be an integer >= 0, got {seed!r}")
    require(duration is None or (np.isfinite(duration) and duration > 0), ParameterError,
            f"duration must be a positive number of seconds, got {duration!r}")
    artifacts = ArtifactParams() if artifacts is None else artifacts
    require(isinstance(artifacts, ArtifactParams), ParameterError, "artifacts must be an ArtifactParams")
    factory = SCENES[name]
    try:  # check the parameters against the factory's signature, so a TypeError inside stays a bug
        inspect.signature(factory).bind(int(seed), duration=duration, artifacts=artifacts, **params)
    except TypeError as error:
        raise ParameterError(f"scene {name!r}: {error}") from None
    return factory(int(seed), duration=duration, artifacts=artifacts, **params)


def scene_streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(motion rng, artifact rng) drawn independently from one seed."""
    motion, artifacts = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(motion), np.random.default_rng(artifacts)


def frame_count(duration: float, stationary_seconds: float, rate: float = CAPTURE_RATE) -> int:
    """Frames in a scene of ``duration`` seconds; it must outlast the stationary prefix."""
    require(duration > stationary_seconds, ParameterError,
            f"duration {duration:g} s must be longer than the {stationary_seconds:g} s stationary prefix")
    return int(round(duration * rate))


def capture_truth_and_frames(
    name: str,
    seed: int,
    positions: np.ndarray,
    marker_names: tuple[str, ...],
    artifacts: ArtifactParams,
    rng: np.random.Generator,
    *,
    stationary_frames: int,
    rate: float = CAPTURE_RATE,
    occlusion_weight: np.ndarray | None = None,
) -> tuple[LabeledTraces, UnlabeledFrames]:
    """Ground-truth traces and the observed cloud for true marker paths ``positions (F, M, 3)``.

    The capture metadata says where the data came from: no source file (an
    invented asset path would fail USD's missing-reference validator), but a
    sentence naming the scene and seed that travels with the capture prim.
    """
    meta = CaptureMeta(rate=rate, source_format="synthetic", marker_names=tuple(marker_names),
                       conversions=(f"synthesized by the {name!r} rig from seed {seed}",))
    truth = LabeledTraces.from_positions(positions, meta, names=tuple(marker_names))
    frames = observe_markers(truth, artifacts, rng, stationary_frames=stationary_frames,
                             occlusion_weight=occlusion_weight)
    return truth, frames
