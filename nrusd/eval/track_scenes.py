"""Synthetic unlabeled rope captures with known truth, for tracking tests and benchmarks (3.4.1, 3.4.5).

:func:`swinging_ropes` is a small deterministic scene whose truth is known
exactly: ropes hanging side by side as close as their own marker spacing (a
grid at rest, like Fig. 3.4), swinging smoothly after a stationary prefix,
optionally with occlusion gaps, ghosts, jitter and a rigid "actor" moving
through the scene. :func:`real_rope_capture` makes a real recording (a
deform-rope ``.npz``) unlabeled the same way. Both are used by
``tests/test_track*.py`` and ``tools/bench_track.py``; the physically
simulated scenes of ``nrusd.capture.rigs`` serve the CLI and demos.
"""
from __future__ import annotations

import os

import numpy as np

from nrusd.capture.model import CaptureMeta, LabeledTraces, UnlabeledFrames
from nrusd.track.actor import RopeSelection

RATE = 100.0  # frames per second of every scene here


def swinging_ropes(
    seed: int = 0,
    seconds: float = 4.0,
    *,
    n_ropes: int = 3,
    n_markers: int = 4,
    spacing: float = 0.15,
    rope_gap: float = 0.3,
    amplitude: float = 0.5,
    tempo: float = 1.0,
    gap_rate: float = 0.0,
    ghost_rate: float = 0.0,
    jitter: float = 0.0,
    n_actor: int = 0,
    stationary_at_end: bool = False,
):
    """A capture of swinging ropes (``spacing`` apart along a rope, ``rope_gap`` apart side by side).

    Returns
    -------
    frames : UnlabeledFrames
        Shuffled per frame; ``labels`` = true marker column, -1 for ghosts.
    truth : LabeledTraces
        (F, M, 3): rope markers rope after rope from the anchor, then the actor's.
    ropes : list of (K,) int
        True rope columns in order from the anchor.
    """
    rng = np.random.default_rng(seed)
    n_frames = int(seconds * RATE)
    t = np.arange(n_frames) / RATE
    still = 1.0 if not stationary_at_end else seconds - 1.0
    # smooth start (or stop) of the motion, so the prefix (or suffix) is truly still
    ramp = np.clip((t - still) / 0.5, 0, 1) if not stationary_at_end else np.clip((still - t) / 0.5, 0, 1)
    ramp = ramp * ramp * (3 - 2 * ramp)
    columns = []
    for r in range(n_ropes):
        w1, w2 = tempo * rng.uniform(2.0, 4.0, 2)  # rad/s; accelerations grow with tempo squared
        p1, p2 = rng.uniform(0, 2 * np.pi, 2)
        a, b = amplitude * rng.uniform(0.5, 1.0, 2)
        pieces = []
        for k in range(n_markers):
            s = (k + 1) / n_markers
            theta = ramp * a * s * np.sin(w1 * t + p1 + s)
            phi = ramp * b * s * np.sin(w2 * t + p2 - s)
            pieces.append(np.stack([np.sin(theta), -np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], -1))
        chain = np.cumsum(np.stack(pieces, axis=1) * spacing, axis=1) + np.array([r * rope_gap, 2.0, 0.0])
        columns.append(chain)
    positions = np.concatenate(columns, axis=1)
    ropes = [np.arange(r * n_markers, (r + 1) * n_markers) for r in range(n_ropes)]
    if n_actor:
        # a rigid body carried past the ropes at 1 m/s, 0.6 m in front of them
        body = rng.uniform(-0.15, 0.15, (n_actor, 3))
        centre = np.stack([0.5 * np.sin(0.8 * t * ramp), 1.6 + 0 * t, 0.6 + 0 * t], -1)
        positions = np.concatenate([positions, centre[:, None, :] + body[None]], axis=1)
    meta = CaptureMeta(rate=RATE)
    truth = LabeledTraces.from_positions(positions, meta)
    observed = positions + rng.normal(0, jitter, positions.shape) if jitter else positions
    n_total = positions.shape[1]
    present = np.ones((n_frames, n_total), dtype=bool)
    moving = slice(int(RATE), n_frames) if not stationary_at_end else slice(0, n_frames - int(RATE))
    first, last = moving.start, moving.stop
    for _ in range(rng.poisson(gap_rate * n_total * (last - first) / RATE)):
        column, start, length = rng.integers(n_total), rng.integers(first, last), rng.integers(1, 25)
        present[start:min(start + length, last), column] = False
    lo, hi = positions.reshape(-1, 3).min(0) - 0.2, positions.reshape(-1, 3).max(0) + 0.2
    chunks, labels = [], []
    for i in range(n_frames):
        n_ghosts = rng.poisson(ghost_rate / RATE) if first <= i < last else 0
        points = np.concatenate([observed[i][present[i]], rng.uniform(lo, hi, (n_ghosts, 3))])
        label = np.concatenate([np.nonzero(present[i])[0], -np.ones(n_ghosts, dtype=np.int64)])
        order = rng.permutation(len(points))
        chunks.append(points[order])
        labels.append(label[order])
    built = UnlabeledFrames.from_frames(chunks, meta)
    frames = UnlabeledFrames(built.positions, built.frame_offsets, meta, labels=np.concatenate(labels))
    return frames, truth, ropes


def real_rope_capture(path: str | os.PathLike, seed: int = 0) -> UnlabeledFrames:
    """A real recording made unlabeled: 1 s stationary prefix, shuffled, gaps, ghosts, 0.5 mm jitter.

    ``path`` is an ``.npz`` holding ``positions (F, M, 3)`` metres (the
    deform-rope DLO recordings); ``labels`` of the result = true column, -1 for ghosts.
    """
    rng = np.random.default_rng(seed)
    positions = np.load(path, allow_pickle=False)["positions"]
    positions = np.concatenate([np.repeat(positions[:1], int(RATE), axis=0), positions])
    observed = positions + rng.normal(0, 0.0005, positions.shape)
    n_frames, n_markers = positions.shape[:2]
    present = np.ones((n_frames, n_markers), dtype=bool)
    for _ in range(20):
        column, start = rng.integers(n_markers), rng.integers(int(RATE), n_frames)
        present[start:start + rng.integers(1, 15), column] = False
    lo, hi = positions.reshape(-1, 3).min(0), positions.reshape(-1, 3).max(0)
    chunks, labels = [], []
    for i in range(n_frames):
        n_ghosts = rng.poisson(0.05) if i >= RATE else 0
        points = np.concatenate([observed[i][present[i]], rng.uniform(lo, hi, (n_ghosts, 3))])
        label = np.concatenate([np.nonzero(present[i])[0], -np.ones(n_ghosts, dtype=np.int64)])
        order = rng.permutation(len(points))
        chunks.append(points[order])
        labels.append(label[order])
    meta = CaptureMeta(rate=RATE)
    built = UnlabeledFrames.from_frames(chunks, meta)
    return UnlabeledFrames(built.positions, built.frame_offsets, meta, labels=np.concatenate(labels))


def rig_rope_selection(scene) -> RopeSelection | None:
    """The box around a rig scene's rope markers at rest (:meth:`RopeSelection.around`); None without an actor."""
    rope_markers = np.nonzero(scene.rope_of_trace >= 0)[0]
    if len(rope_markers) == scene.truth.n_markers:
        return None
    return RopeSelection.around(scene.truth.positions[0][rope_markers])
