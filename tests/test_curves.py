"""Rope curves (3.4) and ribbons (3.5): Catmull-Rom sampling, normals, Mesh strip, and their USD layer."""
from __future__ import annotations

import numpy as np
import pytest

from nrusd.capture.model import LabeledTraces
from nrusd.errors import CaptureContentError, LayerContentError, ParameterError
from nrusd.rope.curves import ribbon_normals, ribbon_strip, rope_curves, sample_catmull_rom
from nrusd.usd import LayerProvenance, check_file, open_stage
from nrusd.usd.rope import RIBBON_STRIP_PATH, ROPES_PATH, read_rope_curves, write_rope_layer
from test_repair_stretch import make_swinging_ropes


def test_catmull_rom_passes_through_its_vertices_and_is_straight_on_a_line():
    vertices = np.array([[0, 0, 0], [1, 2, 0], [3, 1, 1], [4, 4, 2]], float)
    curve = sample_catmull_rom(vertices, 5)
    assert curve.shape == (16, 3)
    np.testing.assert_allclose(curve[::5], vertices)
    line = sample_catmull_rom(np.outer(np.arange(4.0), [1.0, 2.0, 0.5]), 4)
    np.testing.assert_allclose(line, np.outer(np.arange(13) / 4.0, [1.0, 2.0, 0.5]), atol=1e-12)
    # a uniform Catmull-Rom span has tangent (p2 - p0) / 2 at p1
    fine = sample_catmull_rom(vertices, 1000)
    np.testing.assert_allclose((fine[1001] - fine[999]) / 2 * 1000, (vertices[2] - vertices[0]) / 2, atol=1e-3)
    with pytest.raises(ParameterError, match="samples_per_segment"):
        sample_catmull_rom(vertices, 0)


def test_rope_curves_follow_each_rope_in_order():
    truth, structure = make_swinging_ropes(n_frames=30, n_ropes=3, n_markers=4)
    points, counts = rope_curves(truth, structure)
    assert counts.tolist() == [4, 4, 4] and points.shape == (30, 12, 3)
    np.testing.assert_array_equal(points[:, 4:8], truth.positions[:, structure.ropes[1]])
    dense, dense_counts = rope_curves(truth, structure, samples_per_segment=8)
    assert dense_counts.tolist() == [25, 25, 25]
    # the densely sampled curve is hardly longer than the chain of markers: a smooth fit, no loops
    chain = np.linalg.norm(np.diff(points[:, :4], axis=1), axis=-1).sum(axis=1)
    arc = np.linalg.norm(np.diff(dense[:, :25], axis=1), axis=-1).sum(axis=1)
    assert np.all(arc >= chain - 1e-12) and np.all(arc < 1.05 * chain)


def test_rope_curves_need_filled_traces():
    truth, structure = make_swinging_ropes(n_frames=20)
    positions = truth.positions.copy()
    positions[7, 3] = np.nan
    with pytest.raises(CaptureContentError, match="frame 7"):
        rope_curves(LabeledTraces.from_positions(positions, truth.meta), structure)


def bent_ribbon(n_frames: int = 6, n: int = 9):
    """A ribbon centreline bent into an arc in the x-y plane, rotating about y over time; true normal in-plane."""
    s = np.linspace(0, 1.2, n)
    frames, normals = [], []
    for f in range(n_frames):
        angle = 0.2 * f
        arc = np.stack([np.sin(s), np.cos(s) - 1, np.zeros(n)], axis=1)  # radius 1 m, curvature 1/m
        normal = -np.stack([np.sin(s), np.cos(s), np.zeros(n)], axis=1)  # towards the centre of the arc
        turn = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
        frames.append(arc @ turn.T)
        normals.append(normal @ turn.T)
    return np.array(frames), np.array([n]), np.array(normals)


def test_ribbon_normals_follow_the_bend_and_keep_their_side():
    points, counts, truth = bent_ribbon()
    normals = ribbon_normals(points, counts)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0)
    agreement = np.abs(np.einsum("fki,fki->fk", normals, truth))
    assert agreement.min() > 0.99
    signs = np.sign(np.einsum("fki,fki->fk", normals, truth))
    assert np.all(signs == signs[0, 0])  # one side of the ribbon, every frame


def test_ribbon_strip_is_a_textured_quad_strip_facing_the_normals():
    points, counts, truth = bent_ribbon()
    vertices, face_counts, indices, uvs = ribbon_strip(points, counts, truth, width=0.04)
    assert vertices.shape == (6, 18, 3) and face_counts.tolist() == [4] * 8 and len(indices) == 32
    np.testing.assert_allclose(np.linalg.norm(vertices[:, 1::2] - vertices[:, ::2], axis=-1), 0.04)
    assert uvs[:, 0].tolist() == [0.0, 1.0] * 9 and uvs[0, 1] == 0.0 and uvs[-1, 1] == 1.0
    quads = indices.reshape(-1, 4)
    v = vertices[0]
    face_normal = np.cross(v[quads[:, 1]] - v[quads[:, 0]], v[quads[:, 3]] - v[quads[:, 0]])
    assert np.all(np.einsum("qi,qi->q", face_normal, truth[0, :-1]) > 0)


def test_rope_layer_round_trips_and_passes_check(tmp_path):
    truth, structure = make_swinging_ropes(n_frames=25)
    points, counts = rope_curves(truth, structure)
    path = write_rope_layer(tmp_path / "rope.usda", points, counts, np.array([0.012, 0.02]),
                            LayerProvenance(tool="test"), meta=truth.meta)
    assert [p for p in check_file(path) if p.severity == "error"] == []
    stage = open_stage(path)
    read_points, read_counts = read_rope_curves(stage)
    np.testing.assert_allclose(read_points, points, atol=1e-6)
    assert read_counts.tolist() == counts.tolist()
    from pxr import UsdGeom

    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath(ROPES_PATH))
    assert curves.GetBasisAttr().Get() == "catmullRom" and curves.GetWrapAttr().Get() == "pinned"
    assert len(curves.GetWidthsAttr().GetTimeSamples()) == 25
    assert np.asarray(curves.GetWidthsAttr().Get(3))[[0, 9]].tolist() == pytest.approx([0.012, 0.02])


def test_ribbon_layer_with_normals_and_textured_strip_passes_check(tmp_path):
    points, counts, _ = bent_ribbon()
    normals = ribbon_normals(points, counts)
    strip = ribbon_strip(points, counts, normals, 0.04)
    from nrusd.capture.model import CaptureMeta

    import OpenImageIO as oiio

    lace = np.zeros((8, 8, 4), np.float32)
    lace[::2, ::2] = 1.0  # a holey pattern: opaque dots on clear
    output = oiio.ImageOutput.create(str(tmp_path / "lace.png"))
    output.open(str(tmp_path / "lace.png"), oiio.ImageSpec(8, 8, 4, "uint8"))
    output.write_image(lace)
    output.close()
    with pytest.raises(LayerContentError, match="texture"):
        write_rope_layer(tmp_path / "x.usda", points, counts, np.array([0.04]), LayerProvenance(tool="test"),
                         meta=CaptureMeta(rate=100.0), strip=strip, texture="missing.png")
    path = write_rope_layer(tmp_path / "ribbon.usdc", points, counts, np.array([0.04]), LayerProvenance(tool="test"),
                            meta=CaptureMeta(rate=100.0), normals=normals, strip=strip, texture="lace.png")
    assert [p for p in check_file(path) if p.severity == "error"] == []
    from pxr import UsdGeom, UsdShade

    stage = open_stage(path)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(RIBBON_STRIP_PATH))
    assert len(mesh.GetPointsAttr().GetTimeSamples()) == 6
    assert UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st").GetInterpolation() == "vertex"
    assert UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()[0]
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath(ROPES_PATH))
    assert len(curves.GetNormalsAttr().GetTimeSamples()) == 6


def test_rope_layer_refuses_bad_widths_and_leaves_no_file(tmp_path):
    truth, structure = make_swinging_ropes(n_frames=5)
    points, counts = rope_curves(truth, structure)
    with pytest.raises(LayerContentError, match="width"):
        write_rope_layer(tmp_path / "bad.usda", points, counts, np.array([0.01]), LayerProvenance(tool="test"),
                         meta=truth.meta)
    assert list(tmp_path.iterdir()) == []
