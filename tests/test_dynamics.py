"""Branch dynamics: beam theory, free release, drag, sheltering, and the field sway frequencies."""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest

from nrusd.errors import ParameterError
from nrusd.tree.dynamics import (
    BranchMaterial,
    FanWind,
    build_branch_modes,
    crown_shelter,
    simulate_sway,
)
from nrusd.tree.model import TreeStructure
from nrusd.tree.procedural import grow_procedural_tree, scale_tree

LEAFLESS = BranchMaterial(leaf_area_per_length=0.0, damping_ratio=0.05)


def straight_rod(n_nodes: int = 41, length: float = 1.0, radius: float = 0.01) -> TreeStructure:
    nodes = np.zeros((n_nodes, 3))
    nodes[:, 1] = np.linspace(0, length, n_nodes)
    return TreeStructure(nodes=nodes, parent=np.arange(-1, n_nodes - 1), radius=np.full(n_nodes, radius))


def test_first_mode_of_a_rod_matches_the_cantilever_beam():
    length, radius = 1.0, 0.01
    modes = build_branch_modes(straight_rod(81, length, radius), LEAFLESS, rate=400)
    material = LEAFLESS
    second_moment, area = np.pi * radius**4 / 4, np.pi * radius**2
    # Euler-Bernoulli cantilever: f1 = 1.875^2 / (2 pi) sqrt(E I / (rho A L^4))
    expected = 1.8751**2 / (2 * np.pi) * np.sqrt(material.youngs_modulus * second_moment / (material.wood_density * area * length**4))
    assert modes.first_frequency == pytest.approx(expected, rel=0.05)
    # two bending planes of a round rod: the first frequency comes twice
    assert modes.frequencies[1] == pytest.approx(modes.frequencies[0], rel=1e-6)
    # second cantilever mode is 6.27 times the first
    second = modes.frequencies[2]
    assert second / modes.first_frequency == pytest.approx(6.267, rel=0.06)


def test_released_rod_rings_at_its_first_mode_and_decays_with_its_damping():
    rate = 200.0
    modes = build_branch_modes(straight_rod(31), LEAFLESS, rate=rate)
    pull = modes.shapes[:, 0] * 0.05 / np.abs(modes.shapes[:, 0]).max()
    calm = lambda t, points: np.zeros_like(points)  # noqa: E731
    sway = simulate_sway(modes, calm, 2000, rate, wind_direction=np.array([1.0, 0, 0]), initial_angles=pull)
    tip = sway.positions[:, -1] - modes.tree.nodes[-1]
    signal = tip[:, np.argmax(np.ptp(tip, axis=0))]
    spectrum = np.abs(np.fft.rfft(signal - signal.mean()))
    peak = np.fft.rfftfreq(len(signal), 1 / rate)[np.argmax(spectrum)]
    assert peak == pytest.approx(modes.first_frequency, abs=rate / len(signal))
    period = int(round(rate / modes.first_frequency))
    peaks = [np.abs(signal[k * period : (k + 1) * period]).max() for k in range(8)]
    decrement = np.log(peaks[0] / peaks[5]) / 5
    assert decrement / (2 * np.pi) == pytest.approx(LEAFLESS.damping_ratio, rel=0.25)


def test_sway_keeps_segment_lengths_and_leans_downwind():
    tree = grow_procedural_tree(seed=2)
    modes = build_branch_modes(tree)
    wind = FanWind(direction=(0.0, 0.0, 1.0), phase_durations=(1.0, 3.0, 3.0), phase_speeds=(0.0, 1.5, 4.0), seed=1)
    n_frames = int(wind.duration * 100)
    sway = simulate_sway(modes, wind, n_frames, 100.0, wind_direction=np.array(wind.direction))
    rest_lengths = np.linalg.norm(tree.nodes[1:] - tree.nodes[tree.parent[1:]], axis=1)
    lengths = np.linalg.norm(sway.positions[:, 1:] - sway.positions[:, tree.parent[1:]], axis=-1)
    assert np.abs(lengths - rest_lengths).max() < 1e-9
    displacement = sway.positions - tree.nodes
    assert np.abs(displacement[:100]).max() == 0.0  # the still phase is still
    phase = wind.phase_of(np.arange(n_frames) / 100)
    amplitude = [np.linalg.norm(displacement[phase == p], axis=-1).max() for p in (1, 2)]
    assert 0.002 < amplitude[0] < amplitude[1] < 0.5
    # the crown leans with the wind on average in high wind
    mean_z = displacement[phase == 2][:, tree.nodes[:, 1] > 1.5, 2].mean()
    assert mean_z > 0.005


def test_crown_shelters_its_leeward_side():
    rng = np.random.default_rng(0)
    crown = rng.uniform(-0.5, 0.5, (400, 3))
    shelter = crown_shelter(crown, np.array([1.0, 0, 0]), coefficient=1.5, lateral_radius=0.25)
    windward, leeward = crown[:, 0] < -0.4, crown[:, 0] > 0.4
    assert shelter.max() == pytest.approx(1.0)
    assert shelter[windward].mean() > 0.85 > 0.5 > shelter[leeward].mean() > np.exp(-1.5) - 1e-9
    assert np.all(crown_shelter(crown, np.zeros(3), 1.5, 0.25) == 1.0)


def test_fan_wind_phases_and_determinism():
    wind = FanWind(direction=(2.0, 0.0, 0.0), phase_durations=(1.0, 4.0, 60.0), phase_speeds=(0.0, 1.0, 3.0), seed=4)
    assert np.allclose(wind.direction, (1, 0, 0))
    points = np.zeros((5, 3))
    assert np.all(wind(0.5, points) == 0)
    times = np.arange(0, 65, 0.02)
    speeds = np.array([wind(t, points[:1])[0, 0] for t in times])
    assert speeds[(times > 2.5) & (times < 5)].mean() == pytest.approx(1.0, rel=0.15)
    assert speeds[times > 6.5].mean() == pytest.approx(3.0, rel=0.15)
    assert 0.2 < speeds[times > 6.5].std() / 3.0 < 0.4  # turbulence intensity 0.3
    again = FanWind(direction=(2.0, 0.0, 0.0), phase_durations=(1.0, 4.0, 60.0), phase_speeds=(0.0, 1.0, 3.0), seed=4)
    assert np.array_equal(again(7.0, points), wind(7.0, points))


@pytest.mark.parametrize("field_name, value", [("damping_ratio", 1.5), ("youngs_modulus", -1.0), ("max_frequency_share", 0.9)])
def test_bad_material_parameters_name_the_field(field_name, value):
    with pytest.raises(ParameterError, match=field_name):
        BranchMaterial(**{field_name: value})


def read_field_frequencies(path) -> np.ndarray:
    """(n, 3) fo (Hz), DBH (cm), height (m) from NaturalFrequencies_FieldData.xlsx (an xlsx is zipped XML)."""
    main = "{http://schemas.openxmlformats.org/spreadsheetml/2006/main}"
    with zipfile.ZipFile(path) as book:
        sheet = ET.fromstring(book.read("xl/worksheets/sheet1.xml"))
    rows = []
    for row in list(sheet.iter(main + "row"))[1:]:
        cells = {re.match("[A-Z]+", c.get("r")).group(): c.findtext(main + "v") for c in row.iter(main + "c")}
        if all(cells.get(column) for column in "DEF"):
            rows.append([float(cells[column]) for column in "DEF"])
    return np.array(rows)


def test_sway_frequencies_against_wytham_field_data(shared_data):
    field = read_field_frequencies(shared_data / "wytham-pull-release" / "NaturalFrequencies_FieldData.xlsx")
    assert len(field) >= 50 and 0.05 < field[:, 0].min() and field[:, 0].max() < 0.5
    sapling = grow_procedural_tree(seed=0)
    # the same architecture at each field tree's height and diameter (DBH in cm -> base radius in m)
    # a 2 Hz "capture" keeps only the modes under 0.5 Hz: the first mode is all this check needs
    predicted = np.array([build_branch_modes(scale_tree(sapling, h, dbh / 200), rate=2.0).first_frequency
                          for _, dbh, h in field[:17:3]])
    ratio = predicted / field[:17:3, 0]
    assert 0.5 < np.median(ratio) < 3.0
    # the pull-and-release strain records ring at the field frequencies
    record = np.loadtxt(shared_data / "wytham-pull-release" / "PullAndRelease" / "T14_P1_winter.txt")
    spectrum = np.abs(np.fft.rfft(record - record.mean()))
    freqs = np.fft.rfftfreq(len(record), 1 / 4.0)
    band = freqs > 0.08
    assert 0.15 < freqs[band][np.argmax(spectrum[band])] < 0.35
    # a 2.2 m sapling sways an order of magnitude faster than a forest tree (f ~ D / H^2)
    assert 1.0 < build_branch_modes(sapling).first_frequency < 5.0
