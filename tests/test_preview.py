"""nrusd preview: off-screen pictures of composed layers, single frames and contact sheets."""
import numpy as np
import pytest

from nrusd.capture import CaptureMeta, LabeledTraces, frames_from_traces
from nrusd.usd import LayerProvenance, create_stage, define_curves, save_stage, write_markers_layer


def read_png(path):
    import OpenImageIO as oiio

    return np.asarray(oiio.ImageBuf(str(path)).get_pixels(oiio.UINT8))


@pytest.fixture
def markers_layer(tmp_path):
    t = np.linspace(0, 1, 20)[:, None]
    positions = np.stack([np.concatenate([np.cos(3 * t + k), 1 + 0 * t, np.sin(3 * t + k)], axis=1) for k in range(5)], axis=1)
    frames = frames_from_traces(LabeledTraces.from_positions(positions, CaptureMeta(rate=100.0)))
    return write_markers_layer(tmp_path / "markers.usda", frames, LayerProvenance("test"))


def test_single_frame_preview_shows_the_markers(run_cli, markers_layer, tmp_path):
    code, out, err = run_cli("preview", markers_layer, "-o", tmp_path / "m.png", "--size", "320", "240")
    assert code == 0, err
    image = read_png(tmp_path / "m.png")
    assert image.shape == (240, 320, 3)
    red = (image[..., 0] > 200) & (image[..., 1] < 120) & (image[..., 2] < 100)
    assert red.sum() > 20  # the orange-red marker spheres are drawn


def test_contact_sheet_tiles_frames(run_cli, markers_layer, tmp_path):
    code, _, err = run_cli("preview", markers_layer, "-o", tmp_path / "s.png", "--frames", "0", "5", "10",
                           "--columns", "2", "--size", "200", "150")
    assert code == 0, err
    assert read_png(tmp_path / "s.png").shape == (300, 400, 3)


def test_curves_render_and_empty_stage_is_an_error(run_cli, tmp_path):
    stage = create_stage(tmp_path / "c.usda", rate=100.0, start=0, end=0, provenance=LayerProvenance("t"))
    define_curves(stage, "/Capture/Rope", np.array([[0, 0, 0], [0, 1, 0], [0.2, 2, 0.0]]), [3],
                  widths=np.full(3, 0.05))
    save_stage(stage, tmp_path / "c.usda")
    code, _, err = run_cli("preview", tmp_path / "c.usda", "-o", tmp_path / "c.png", "--size", "160", "120")
    assert code == 0, err
    empty = create_stage(tmp_path / "e.usda", rate=100.0, start=0, end=0, provenance=LayerProvenance("t"))
    save_stage(empty, tmp_path / "e.usda")
    code, _, err = run_cli("preview", tmp_path / "e.usda", "-o", tmp_path / "e.png")
    assert code == 2 and "no visible" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "e.png").exists()
    code, _, err = run_cli("preview", tmp_path / "missing.usd", "-o", tmp_path / "x.png")
    assert code == 2 and "no such file" in err


def test_wind_field_is_drawn_as_arrows_scaled_over_the_session(tmp_path):
    from nrusd.usd import open_stage, write_wind_layer
    from nrusd.usd.geometry import stage_geometry
    from nrusd.wind.grid import WindField

    velocity = np.zeros((3, 2, 3, 4, 3))
    velocity[1, ..., 0] = 2.0  # a calm frame, a 2 m/s frame and a 4 m/s frame along +x
    velocity[2, ..., 0] = 4.0
    field = WindField(origin=np.array([0.0, 1.0, 0.0]), spacing=np.full(3, 0.5), velocity=velocity,
                      tke=np.zeros(velocity.shape[:-1]), rate=100.0)
    path = write_wind_layer(tmp_path / "wind.usda", field, LayerProvenance("test"))
    stage = open_stage(path)
    for frame, length in ((1, 0.2), (2, 0.4)):  # the session's fastest arrow is 0.8 of the 0.5 m cell
        vertices, counts, _ = stage_geometry(stage, frame).polylines[0]
        assert len(counts) == 2 * 3 * 4 and (counts == 2).all()
        arrows = vertices[1::2] - vertices[0::2]
        np.testing.assert_allclose(arrows, np.tile([length, 0.0, 0.0], (len(counts), 1)), atol=1e-6)
    corners = vertices[0::2]
    np.testing.assert_allclose(corners.min(axis=0), [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(corners.max(axis=0), [0.5, 2.0, 1.5], atol=1e-6)
