"""The Fig. 3.8 protocol: held-back gaps, every filler on the same gaps, CSV and PNG."""
from __future__ import annotations

import csv

import numpy as np
import pytest

from nrusd.deliver.preview import plot_lines
from nrusd.eval.gapfill import RopeData, error_by_length, gap_errors, random_gaps, standard_fillers, write_csv
from nrusd.rope.structure import RopeStructure
from test_repair_stretch import make_swinging_ropes


@pytest.fixture(scope="module")
def rope_data():
    truth, structure = make_swinging_ropes(n_frames=300, seed=7)
    return [RopeData("swinging", truth.positions, structure)]


def band_means(gaps, errors, lo, hi):
    lengths = gaps[:, 3] - gaps[:, 2]
    band = (lengths >= lo) & (lengths < hi)
    return {name: values[band].mean() for name, values in errors.items()}


def test_random_gaps_are_reproducible_interior_and_in_range(rope_data):
    gaps = random_gaps(rope_data, 500, seed=3)
    np.testing.assert_array_equal(gaps, random_gaps(rope_data, 500, seed=3))
    assert not np.array_equal(gaps, random_gaps(rope_data, 500, seed=4))
    lengths = gaps[:, 3] - gaps[:, 2]
    assert lengths.min() >= 5 and lengths.max() <= 100 and len(np.unique(lengths)) > 80
    assert (gaps[:, 2] >= 1).all() and (gaps[:, 3] <= 299).all()
    assert set(np.unique(gaps[:, 1])) == set(range(10))


def test_every_filler_fills_the_same_gaps_and_ours_wins_on_long_gaps(rope_data):
    gaps = random_gaps(rope_data, 40, min_length=20, max_length=100, seed=1)
    errors = gap_errors(rope_data, gaps, standard_fillers(include_optional=False))
    assert set(errors) == {"ours", "midpoint", "linear", "spline", "pchip", "pattern", "pca"}
    assert all(np.isfinite(e).all() and e.shape == (40,) for e in errors.values())
    means = band_means(gaps, errors, 20, 101)
    assert means["ours"] < 0.5 * means["linear"]  # the 2x target for gaps of 20+ frames
    assert means["ours"] == min(means.values())


def test_ours_beats_every_peer_on_short_gaps_where_the_spline_is_strongest(rope_data):
    # 5-13 frames of smooth swinging: the marker's own cubic spline is all but exact, and the structural
    # estimates are not -- the blend must still come out below every peer, the spline included
    gaps = random_gaps(rope_data, 30, min_length=5, max_length=13, seed=4)
    errors = gap_errors(rope_data, gaps, standard_fillers(include_optional=False))
    means = band_means(gaps, errors, 5, 14)
    assert means["ours"] < min(value for name, value in means.items() if name != "ours")


def test_csv_and_png_of_error_against_gap_length(rope_data, tmp_path):
    gaps = random_gaps(rope_data, 30, seed=2)
    errors = gap_errors(rope_data, gaps, {"ours": standard_fillers(False)["ours"], "linear": standard_fillers(False)["linear"]})
    lengths, counts, means = error_by_length(gaps, errors)
    assert counts.sum() == 30 and np.all(np.diff(lengths) > 0)
    write_csv(tmp_path / "fig38.csv", lengths, counts, means)
    rows = list(csv.reader(open(tmp_path / "fig38.csv")))
    assert rows[0] == ["gap_length", "n_gaps", "ours_mm", "linear_mm"] and len(rows) == len(lengths) + 1
    assert float(rows[1][3]) == pytest.approx(means["linear"][0] * 1000, abs=1e-4)
    plot_lines(tmp_path / "fig38.png", lengths, {name: m * 1000 for name, m in means.items()},
               x_label="gap length (frames)", y_label="mean error (mm)", title="test")
    import OpenImageIO as oiio

    image = oiio.ImageInput.open(str(tmp_path / "fig38.png"))
    assert image is not None and image.spec().width == 1000
    pixels = image.read_image()
    image.close()
    assert pixels.std() > 0.01  # something was drawn


def test_real_ropes_gap_filling_beats_linear_twofold(shared_data):
    path = shared_data / "deform-rope" / "DLO1" / "eval" / "61.npz"
    with np.load(path, allow_pickle=False) as archive:
        positions = np.asarray(archive["positions"], float)
    structure = RopeStructure((np.arange(positions.shape[1]),),
                              (np.linalg.norm(np.diff(positions, axis=1), axis=2).mean(axis=0),))
    data = [RopeData("DLO1/61", positions, structure)]
    gaps = random_gaps(data, 30, min_length=20, max_length=100, seed=0)
    fillers = standard_fillers(False)
    errors = gap_errors(data, gaps, {name: fillers[name] for name in ("ours", "linear", "spline", "pattern")})
    means = band_means(gaps, errors, 20, 101)
    assert means["ours"] < 0.5 * means["linear"]
    assert means["ours"] < min(means["spline"], means["pattern"])
    # short gaps, where the spline is the peer to beat; measurement noise here makes its quintic cousin a poor
    # guess, which the probes must notice
    gaps = random_gaps(data, 30, min_length=5, max_length=13, seed=1)
    errors = gap_errors(data, gaps, {name: fillers[name] for name in ("ours", "spline")})
    means = band_means(gaps, errors, 5, 14)
    assert means["ours"] < 0.9 * means["spline"]
