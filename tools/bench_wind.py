"""Figures of the wind path (dissertation 6.3.3) against the tree rig's known fan wind, and a real sonic.

    python tools/bench_wind.py [--seed 1] [--duration 18] [--sonic PATH]

Prints, for the ``tree-tips`` rig (truth traces, and the observed traces with the
rig's jitter and gaps as a perfect labeler would give them):

* recovery of the free wind at the tips per phase (mean speed ratio over the
  markers, direction error of the time-mean vector), with the tree model and
  with the default constants, before and after gridding;
* the k-epsilon budget: eq. 6.7 stepped without production against eq. 6.8's
  closed form, and the range of k;
* the spectrum slope of eq. 6.6's noise in its inertial range, and of the real
  20 Hz sonic anemometer record in ../shared/data/dyco-sonic next to the
  von Karman model fitted to it;
* the replay: sway amplitude of the same tree and of another tree in the
  estimated field against the recorded sway, windward against leeward tips.
"""
from __future__ import annotations

import argparse
import io
import time
import zipfile
from pathlib import Path

import numpy as np

from nrusd.capture.model import traces_from_labeled_frames
from nrusd.capture.rigs import make_scene
from nrusd.tree.dynamics import build_branch_modes
from nrusd.tree.procedural import ProceduralTreeParams, grow_procedural_tree
from nrusd.wind import (
    ReplayParams,
    TurbulenceParams,
    animate_tree,
    decay_k_epsilon,
    estimate_capture_wind,
    evolve_tke,
    grid_tip_wind,
    sample_field,
    spectral_noise,
)
from nrusd.wind.metrics import (
    gust_correlation,
    mean_wind_errors,
    spectrum_slope,
    sway_amplitude,
)
from nrusd.wind.turbulence import step_k_epsilon, von_karman_spectrum

SONIC = Path(__file__).resolve().parents[2] / "shared" / "data" / "dyco-sonic" / "example_input_file.zip"


def free_wind_at(scene, positions: np.ndarray) -> np.ndarray:
    """(F, M, 3) the fan's free wind at the moving tips."""
    return np.stack([scene.wind(frame / scene.rate, positions[frame]) for frame in range(len(positions))])


def phase_frames(scene, phase: int) -> np.ndarray:
    """Frames of ``phase`` after the fan's one-second ramp."""
    ramp = int(scene.wind.ramp * scene.rate)
    frames = np.flatnonzero(scene.phase == phase)
    return frames[ramp:]


def report_recovery(label: str, scene, positions: np.ndarray, **model) -> tuple:
    started = time.perf_counter()
    tip_wind, rest = estimate_capture_wind(positions, scene.rate, **model)
    field = evolve_tke(grid_tip_wind(positions, tip_wind, scene.rate))
    seconds = time.perf_counter() - started
    truth = free_wind_at(scene, scene.truth.positions)
    for phase, name in ((1, "low"), (2, "high")):
        frames = phase_frames(scene, phase)
        ratio, angle = mean_wind_errors(tip_wind[frames], truth[frames])
        gridded = np.stack([sample_field(field.velocity[f], field, scene.truth.positions[f]) for f in frames])
        grid_ratio, grid_angle = mean_wind_errors(gridded, truth[frames])
        correlation = np.nanmean(gust_correlation(tip_wind[frames], truth[frames], scene.wind_direction))
        print(f"  {label:26s} {name:4s}: tips speed ratio {np.nanmean(ratio):.3f} [{np.nanmin(ratio):.2f}, "
              f"{np.nanmax(ratio):.2f}] angle median {np.nanmedian(angle):4.1f} max {np.nanmax(angle):4.1f} deg, "
              f"gust correlation {correlation:.2f} | grid ratio {grid_ratio.mean():.3f} "
              f"angle median {np.median(grid_angle):4.1f} max {grid_angle.max():4.1f} deg")
    print(f"  {label:26s} {seconds:.2f} s for {len(positions)} frames; tke in [{field.tke.min():.2e}, "
          f"{field.tke.max():.2f}] m^2/s^2")
    return field, rest


def report_k_epsilon() -> None:
    params = TurbulenceParams()
    k0, eps0, dt, seconds = np.array([0.5]), np.array([0.2]), 1e-3, 5.0
    k, eps = k0.copy(), eps0.copy()
    # eq. 6.7 with P = 0 stepped by the production branch's implicit scheme (P = +0 selects it)
    for _ in range(int(seconds / dt)):
        k, eps = step_k_epsilon(k, eps, np.full(1, 1e-300), dt, params)
    closed_k, closed_eps = decay_k_epsilon(k0, eps0, seconds, params.c_eps2)
    print(f"  eq. 6.7 stepped (dt 1 ms, 5 s) vs eq. 6.8: k {k[0]:.5f} vs {closed_k[0]:.5f} "
          f"({abs(k[0] / closed_k[0] - 1) * 100:.2f} %), eps {eps[0]:.5f} vs {closed_eps[0]:.5f} "
          f"({abs(eps[0] / closed_eps[0] - 1) * 100:.2f} %)")


def report_spectra(sonic: Path) -> None:
    rng = np.random.default_rng(0)
    params = TurbulenceParams()
    speed, rate = 3.0, 100.0
    knee = speed / (np.sqrt(70.8) * params.length_scale)
    noise = spectral_noise(2**15, (8,), rate, speed, params.length_scale, rng)
    band = (5 * knee, 0.4 * rate / 2)
    print(f"  eq. 6.6 noise (U {speed} m/s, L {params.length_scale} m): slope {spectrum_slope(noise, rate, band):.3f} "
          f"over {band[0]:.2f}-{band[1]:.1f} Hz (target -5/3 = -1.667)")
    if not sonic.is_file():
        print(f"  sonic record not found at {sonic}: skipped")
        return
    with zipfile.ZipFile(sonic) as archive:
        text = archive.read("example_input_file.csv").decode()
    header = text.split("\n", 1)[0].split(",")
    columns = [header.index(name) for name in ("U_[R350-B]", "V_[R350-B]", "W_[R350-B]")]
    data = np.genfromtxt(io.StringIO(text), delimiter=",", skip_header=1, usecols=columns)
    data = data[np.isfinite(data).all(axis=1)]
    sonic_rate = 20.0
    horizontal = data[:, :2]
    mean = horizontal.mean(axis=0)
    along = (horizontal - mean) @ (mean / np.linalg.norm(mean))
    mean_speed = float(np.linalg.norm(mean))
    sigma = float(along.std())
    # the integral time scale from the autocorrelation's first zero crossing gives L = U T
    centred = along - along.mean()
    correlation = np.correlate(centred[:4096], centred[:4096], mode="full")[4095:]
    first_zero = int(np.argmax(correlation <= 0)) or len(correlation)
    length = mean_speed * float(np.sum(correlation[:first_zero]) / correlation[0]) / sonic_rate
    print(f"  dyco-sonic: {len(data) / sonic_rate / 60:.1f} min at 20 Hz, mean horizontal {mean_speed:.2f} m/s, "
          f"intensity {sigma / mean_speed:.2f}, integral length {length:.2f} m")
    frequency = np.geomspace(0.01, 10, 400)
    for low, high in ((0.05, 0.5), (0.5, 5.0)):
        measured = spectrum_slope(along, sonic_rate, (low, high), nperseg=4096)
        keep = (frequency >= low) & (frequency <= high)
        model = np.polyfit(np.log(frequency[keep]), np.log(von_karman_spectrum(frequency[keep], sigma, length, mean_speed)), 1)[0]
        print(f"    {low}-{high} Hz: measured slope {measured:.2f}, von Karman (fitted L) {model:.2f}")


def report_replay(scene, field, rest: np.ndarray, seed: int) -> None:
    frames = phase_frames(scene, 2)
    tips = scene.marker_node
    recorded = sway_amplitude(scene.truth.positions[frames], rest)
    windward = scene.tree.nodes[tips] @ scene.wind_direction
    is_windward = windward < np.median(windward)
    print(f"  recorded high-wind sway: mean {recorded.mean() * 100:.2f} cm, windward {recorded[is_windward].mean() * 100:.2f}"
          f" / leeward {recorded[~is_windward].mean() * 100:.2f} cm")
    for turbulence in (False, True):
        started = time.perf_counter()
        sway = animate_tree(scene.tree, field, ReplayParams(turbulence=turbulence, seed=seed))
        seconds = time.perf_counter() - started
        replayed = sway_amplitude(sway.positions[frames][:, tips], scene.tree.nodes[tips])
        print(f"  same tree, turbulence {'on ' if turbulence else 'off'}: sway ratio {replayed.mean() / recorded.mean():.3f} "
              f"(per tip median {np.median(replayed / recorded):.3f}), windward {replayed[is_windward].mean() * 100:.2f} / "
              f"leeward {replayed[~is_windward].mean() * 100:.2f} cm, {seconds:.2f} s")
    other = grow_procedural_tree(ProceduralTreeParams(n_laterals=9, n_sub_laterals=5), seed=seed + 100)
    sway = animate_tree(other, field, ReplayParams(seed=seed))
    other_tips = np.flatnonzero(other.n_children() == 0)
    replayed = sway_amplitude(sway.positions[frames][:, other_tips], other.nodes[other_tips])
    all_tips = np.flatnonzero(scene.tree.n_children() == 0)
    truth_all = sway_amplitude(scene.node_positions[frames][:, all_tips], scene.tree.nodes[all_tips])
    print(f"  another sapling ({other.n_nodes} nodes, first mode {build_branch_modes(other).first_frequency:.2f} Hz vs "
          f"{build_branch_modes(scene.tree).first_frequency:.2f} Hz): mean tip sway {replayed.mean() * 100:.2f} cm vs "
          f"the captured tree's {truth_all.mean() * 100:.2f} cm")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--duration", type=float, default=18.0)
    parser.add_argument("--sonic", type=Path, default=SONIC)
    args = parser.parse_args()
    scene = make_scene("tree-tips", seed=args.seed, duration=args.duration)
    observed = traces_from_labeled_frames(scene.frames, scene.truth.n_markers).positions
    print(f"tree-tips seed {args.seed}, {scene.n_frames} frames, {scene.truth.n_markers} tips, fan "
          f"{scene.wind.phase_speeds} m/s; observed traces miss {np.isnan(observed[..., 0]).mean() * 100:.1f} % of samples")
    print("wind recovery (free fan wind at the tips, time-mean per tip):")
    modes = build_branch_modes(scene.tree, None, scene.rate)
    field, rest = report_recovery("truth, tree model", scene, scene.truth.positions, modes=modes, marker_node=scene.marker_node)
    report_recovery("observed, tree model", scene, observed, modes=modes, marker_node=scene.marker_node)
    report_recovery("truth, default constants", scene, scene.truth.positions)
    print("k-epsilon:")
    report_k_epsilon()
    print("spectra:")
    report_spectra(args.sonic)
    print("replay (high-wind phase, RMS tip distance from rest):")
    report_replay(scene, field, rest, args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
