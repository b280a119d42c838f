"""nrusd assemble: stage layers composed into one asset (references, payloads, variants), usdz, flatten."""
from __future__ import annotations

import dataclasses
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdShade
from test_repair_stretch import make_swinging_ropes

from nrusd.capture.model import frames_from_traces
from nrusd.rope.curves import ribbon_normals, ribbon_strip, rope_curves
from nrusd.tree.model import TreeStructure
from nrusd.usd import LayerProvenance, check_file, write_markers_layer, write_wind_layer
from nrusd.usd.rope import write_rope_layer
from nrusd.usd.tree import TreeGeometry, write_tree_layer
from nrusd.wind.grid import WindField

N_FRAMES = 30


def _write_png(path: Path) -> None:
    import OpenImageIO as oiio

    output = oiio.ImageOutput.create(str(path))
    output.open(str(path), oiio.ImageSpec(4, 4, 4, "uint8"))
    output.write_image(np.ones((4, 4, 4), np.float32))
    output.close()


def _write_layers(folder: Path, n_frames: int = N_FRAMES, rate: float = 100.0, stem: str = "",
                  captures: Path | None = None) -> dict[str, Path]:
    """Small stage layers written by nrusd's own writers: markers, ribbon (with texture), tree, wind.

    The capture file they name as their source (by absolute path, as ``nrusd ingest`` does) is in ``captures``.
    """
    folder.mkdir(parents=True, exist_ok=True)
    capture = (captures or folder) / "capture.c3d"
    capture.write_bytes(b"not a usdz member")
    truth, structure = make_swinging_ropes(n_frames=n_frames, n_ropes=2, n_markers=4, rate=rate)
    truth = dataclasses.replace(truth, meta=dataclasses.replace(truth.meta, source_file=str(capture)))
    provenance = LayerProvenance(tool="test")
    markers = write_markers_layer(folder / f"{stem}markers.usda", frames_from_traces(truth), provenance)
    points, counts = rope_curves(truth, structure)
    normals = ribbon_normals(points, counts)
    _write_png(folder / "lace.png")
    ribbon = write_rope_layer(folder / f"{stem}ribbon.usdc", points, counts, np.array([0.03, 0.03]), provenance,
                              meta=truth.meta, normals=normals, strip=ribbon_strip(points, counts, normals, 0.03),
                              texture="lace.png", sublayers=(str(markers),), traces=truth)
    nodes = np.array([[0, 0, 0], [0, 1, 0], [0.3, 1.5, 0], [-0.3, 1.6, 0.1]], float)
    shapes = {"upright": TreeGeometry(TreeStructure(nodes, np.array([-1, 0, 1, 1]), np.full(4, 0.02))),
              "leaning": TreeGeometry(TreeStructure(nodes + [[0, 0, 0], [0.2, 0, 0], [0.5, 0, 0], [0.1, 0, 0]],
                                                    np.array([-1, 0, 1, 1]), np.full(4, 0.02)))}
    tree = write_tree_layer(folder / f"{stem}tree.usda", shapes, provenance, rate=rate)
    rng = np.random.default_rng(0)
    wind_field = WindField(origin=np.zeros(3), spacing=np.full(3, 0.5), velocity=rng.normal(size=(n_frames, 2, 2, 2, 3)),
                           tke=rng.uniform(size=(n_frames, 2, 2, 2)), rate=rate)
    wind = write_wind_layer(folder / f"{stem}wind.usdc", wind_field, provenance)
    return {"markers": Path(markers), "ribbon": Path(ribbon), "tree": Path(tree), "wind": Path(wind)}


@pytest.fixture(scope="module")
def layers(tmp_path_factory) -> dict[str, Path]:
    return _write_layers(tmp_path_factory.mktemp("layers"))


def _errors(path) -> list[str]:
    return [str(p) for p in check_file(path) if p.severity == "error"]


def _comparable(value):
    """Arrays as lists; an asset path as its file name (where it resolves is asserted apart)."""
    if isinstance(value, Sdf.AssetPath):
        return os.path.basename(value.path)
    return np.asarray(value).tolist() if hasattr(value, "__len__") and not isinstance(value, str) else value


def _attribute_values(stage: Usd.Stage, root: str) -> dict:
    """{(relative prim path, attribute): (time samples, values at each sample or the default)} below ``root``."""
    content = {}
    for prim in Usd.PrimRange(stage.GetPrimAtPath(root)):
        relative = str(prim.GetPath().MakeRelativePath(Sdf.Path(root)))
        content[(relative, "typeName")] = str(prim.GetTypeName())
        for attr in prim.GetAuthoredAttributes():
            times = tuple(attr.GetTimeSamples())
            values = [attr.Get(t) for t in times] if times else [attr.Get()]
            content[(relative, attr.GetName())] = (times, [_comparable(v) for v in values])
    return content


def _same_content(composed: Usd.Stage, composed_root: str, source: Usd.Stage, source_root: str,
                  ignore: tuple[str, ...] = ()) -> None:
    """Every attribute below ``source_root`` is composed below ``composed_root`` with the same samples."""
    got, want = _attribute_values(composed, composed_root), _attribute_values(source, source_root)
    missing = set(want) - set(got)
    assert not missing, f"not composed: {sorted(missing)[:5]}"
    for key, value in want.items():
        if key[1] not in ignore:
            assert got[key] == value, key


def test_asset_composes_every_layer_with_its_time_samples(layers, tmp_path, run_cli):
    out = layers["markers"].parent / "Asset.usda"
    code, stdout, err = run_cli("assemble", *(layers[k] for k in ("markers", "ribbon", "tree", "wind")), "-o", out)
    assert code == 0, err
    assert "3 payload(s), 1 reference(s)" in stdout
    assert _errors(out) == []
    stage = Usd.Stage.Open(str(out))
    root = stage.GetDefaultPrim()
    assert root.GetPath() == "/Asset" and Usd.ModelAPI(root).GetKind() == "component"
    assert Usd.ModelAPI(root).GetAssetName() == "Asset"
    assert Usd.ModelAPI(root).GetAssetIdentifier().path == "./Asset.usda"
    assert Usd.ModelAPI(root).GetAssetVersion() == stage.GetRootLayer().customLayerData["nrusd"]["version"]
    assert (stage.GetTimeCodesPerSecond(), stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (100, 0, N_FRAMES - 1)
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1
    for child, name, source_root in (("Markers", "markers", "/Capture"), ("Ropes", "ribbon", "/Capture"),
                                     ("Tree", "tree", "/Tree"), ("Wind", "wind", "/Wind")):
        prim = stage.GetPrimAtPath(f"/Asset/{child}")
        assert Usd.ModelAPI(prim).GetKind() == "subcomponent"  # a component holds no models
        _same_content(stage, f"/Asset/{child}", Usd.Stage.Open(str(layers[name])), source_root)
    spec = stage.GetRootLayer().GetPrimAtPath("/Asset/Wind")
    assert [p.assetPath for p in spec.payloadList.prependedItems] == ["./wind.usdc"]  # animated: a payload
    assert [r.assetPath for r in stage.GetRootLayer().GetPrimAtPath("/Asset/Tree").referenceList.prependedItems] \
        == ["./tree.usda"]  # static: a reference
    assert len(stage.GetPrimAtPath("/Asset/Ropes/Traces").GetAttribute("points").GetTimeSamples()) == N_FRAMES
    # the payloads unload and load again
    stage.Unload("/Asset/Wind")
    assert not stage.GetPrimAtPath("/Asset/Wind").IsLoaded() and not stage.GetPrimAtPath("/Asset/Wind").GetTypeName()
    # the extents hint bounds every marker in every frame
    hint = np.asarray(UsdGeom.ModelAPI(root).GetExtentsHintAttr().Get())[:2]
    points = np.concatenate([np.asarray(stage.GetPrimAtPath("/Asset/Markers/Markers").GetAttribute("points").Get(t))
                             for t in range(N_FRAMES)])
    assert (points >= hint[0] - 1e-6).all() and (points <= hint[1] + 1e-6).all()
    out.unlink()


def test_variant_selection_switches_what_is_composed(layers, tmp_path, run_cli):
    out = tmp_path / "Take.usdc"
    code, _, err = run_cli("assemble", layers["wind"], "--variant", f"take=raw:{layers['markers']}",
                           "--variant", f"take=repaired:{layers['ribbon']}", "-o", out, "--name", "Take")
    assert code == 0, err
    assert _errors(out) == []
    stage = Usd.Stage.Open(str(out))
    take = stage.GetPrimAtPath("/Take").GetVariantSet("take")
    assert take.GetVariantNames() == ["raw", "repaired"] and take.GetVariantSelection() == "raw"
    assert stage.GetPrimAtPath("/Take/Markers") and not stage.GetPrimAtPath("/Take/Ropes")
    assert stage.GetPrimAtPath("/Take/Wind")
    take.SetVariantSelection("repaired")
    assert stage.GetPrimAtPath("/Take/Ropes/Ropes").GetTypeName() == "BasisCurves"
    assert not stage.GetPrimAtPath("/Take/Markers") and stage.GetPrimAtPath("/Take/Wind")
    _same_content(stage, "/Take/Ropes", Usd.Stage.Open(str(layers["ribbon"])), "/Capture")


def test_usdz_package_holds_every_dependency_and_opens_anywhere(layers, tmp_path, run_cli):
    out = tmp_path / "Ribbon.usdz"
    code, _, err = run_cli("assemble", layers["ribbon"], "--variant", f"shape=a:{layers['tree']}", "-o", out)
    assert code == 0, err
    assert "capture.c3d left out of the package" in err
    names = zipfile.ZipFile(out).namelist()
    assert names[0] == "Ribbon.usdc"  # the root layer comes first
    assert sorted(names[1:]) == ["lace.png", "markers.usda", "ribbon.usdc", "tree.usda"]
    assert all(info.compress_type == zipfile.ZIP_STORED for info in zipfile.ZipFile(out).infolist())
    moved = tmp_path / "elsewhere" / "Ribbon.usdz"
    moved.parent.mkdir()
    shutil.copyfile(out, moved)
    assert _errors(moved) == []
    stage = Usd.Stage.Open(str(moved))
    stage.GetPrimAtPath("/Ribbon").GetVariantSet("shape").SetVariantSelection("a")
    used = [layer.identifier for layer in stage.GetUsedLayers() if not layer.anonymous]
    assert len(used) == 4 and all(identifier.startswith(f"{moved}[") or identifier == str(moved) for identifier in used)
    # a usdz may not hold the capture file: its path is cleared in the package and listed in the provenance
    _same_content(stage, "/Ribbon/Ropes", Usd.Stage.Open(str(layers["ribbon"])), "/Capture",
                  ignore=("nrusd:capture:sourceFile",))
    assert stage.GetPrimAtPath("/Ribbon/Ropes").GetAttribute("nrusd:capture:sourceFile").Get() is None
    texture = UsdShade.Shader(stage.GetPrimAtPath("/Ribbon/Ropes/Looks/RibbonMaterial/Texture"))
    resolved = texture.GetInput("file").Get().resolvedPath
    assert resolved.startswith(str(moved)) and resolved.endswith("[lace.png]")
    assert stage.GetRootLayer().customLayerData["nrusd"]["leftOutOfPackage"] == [str(layers["markers"].parent / "capture.c3d")]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no scratch left behind


def test_flattened_asset_equals_the_composed_one(layers, tmp_path, run_cli):
    args = [layers["ribbon"], layers["wind"], "--variant", f"look=plain:{layers['tree']}",
            "--variant", f"look=bare:{layers['markers']}", "--name", "Shot"]
    composed_path, flat_path = tmp_path / "composed.usda", tmp_path / "flat.usdc"
    assert run_cli("assemble", *args, "-o", composed_path)[0] == 0
    code, stdout, err = run_cli("assemble", *args, "-o", flat_path, "--flatten")
    assert code == 0, err
    assert "4 layer(s) flattened" in stdout
    assert _errors(flat_path) == []
    flat_layer = Sdf.Layer.FindOrOpen(str(flat_path))
    assert not flat_layer.GetCompositionAssetDependencies()  # one layer, no arcs to others
    composed, flat = Usd.Stage.Open(str(composed_path)), Usd.Stage.Open(str(flat_path))
    for look in ("plain", "bare"):
        for stage in (composed, flat):
            stage.GetPrimAtPath("/Shot").GetVariantSet("look").SetVariantSelection(look)
        _same_content(flat, "/Shot", composed, "/Shot")
        _same_content(composed, "/Shot", flat, "/Shot")
    # the tree's own shape variants survive the flattening
    flat.GetPrimAtPath("/Shot").GetVariantSet("look").SetVariantSelection("plain")
    assert flat.GetPrimAtPath("/Shot/Tree").GetVariantSet("shape").GetVariantNames() == ["leaning", "upright"]
    texture = UsdShade.Shader(flat.GetPrimAtPath("/Shot/Ropes/Looks/RibbonMaterial/Texture")).GetInput("file").Get()
    assert texture.path == os.path.relpath(layers["ribbon"].parent / "lace.png", tmp_path)  # relative to the output
    assert texture.resolvedPath == str(layers["ribbon"].parent / "lace.png")


def test_relative_paths_survive_moving_the_folder(tmp_path, run_cli):
    folder = tmp_path / "delivery"
    paths = _write_layers(folder, captures=tmp_path)
    for output, extra in (("Asset.usda", []), ("AssetFlat.usda", ["--flatten"])):
        assert run_cli("assemble", paths["ribbon"], paths["tree"], "-o", folder / output, *extra)[0] == 0
    moved = tmp_path / "moved"
    shutil.move(folder, moved)
    for output in ("Asset.usda", "AssetFlat.usda"):
        text = (moved / output).read_text()
        assert f"@{folder}" not in text  # no asset path into the delivery folder is absolute (provenance may be)
        assert _errors(moved / output) == []
        stage = Usd.Stage.Open(str(moved / output))
        _same_content(stage, f"/{Path(output).stem}/Ropes", Usd.Stage.Open(str(moved / "ribbon.usdc")), "/Capture")
        texture = UsdShade.Shader(stage.GetPrimAtPath(f"/{Path(output).stem}/Ropes/Looks/RibbonMaterial/Texture"))
        assert texture.GetInput("file").Get().resolvedPath == str(moved / "lace.png")


def test_kind_assembly_keeps_the_children_components(layers, tmp_path, run_cli):
    out = tmp_path / "Set.usda"
    assert run_cli("assemble", layers["tree"], f"Other={layers['tree']}", "-o", out, "--kind", "assembly",
                   "--payload", "all")[0] == 0
    stage = Usd.Stage.Open(str(out))
    assert Usd.ModelAPI(stage.GetPrimAtPath("/Set")).GetKind() == "assembly"
    for child in ("Tree", "Other"):
        assert Usd.ModelAPI(stage.GetPrimAtPath(f"/Set/{child}")).GetKind() == "component"
        assert stage.GetRootLayer().GetPrimAtPath(f"/Set/{child}").payloadList.prependedItems
    assert _errors(out) == []


@pytest.fixture(scope="module")
def odd_layers(tmp_path_factory) -> dict[str, Path]:
    """Layers that disagree with the fixture's: another rate, another take length, another unit; a non-USD file."""
    folder = tmp_path_factory.mktemp("odd")
    odd = {"rate": _write_layers(folder, rate=50.0, stem="slow_")["wind"],
           "range": _write_layers(folder, n_frames=N_FRAMES + 5, stem="long_")["wind"]}
    units = folder / "cm_tree.usda"
    Sdf.Layer.FindOrOpen(str(folder / "long_tree.usda")).Export(str(units))
    layer = Sdf.Layer.FindOrOpen(str(units))
    layer.pseudoRoot.SetInfo("metersPerUnit", 0.01)
    layer.Save()
    odd["units"] = units
    (folder / "notes.usda").write_text("this is not USD\n")
    odd["garbage"] = folder / "notes.usda"
    return odd


@pytest.mark.parametrize("case, message", [
    ("missing", "no such file"),
    ("garbage", "not a readable USD layer"),
    ("rate", "runs at 50 time codes per second but"),
    ("range", "spans time codes 0-34 but"),
    ("units", "has metersPerUnit 0.01 but"),
    ("spec", "expected SET=NAME:LAYER"),
    ("spec_name", "is not a valid USD name"),
    ("extension", "output must end in one of .usda, .usdc, .usd, .usdz"),
    ("duplicate", "would both compose as Wind"),
    ("duplicate_variant", "would both compose as Markers"),
])
def test_bad_input_is_one_line_exit_2_and_no_output(layers, odd_layers, tmp_path, run_cli, case, message):
    out = tmp_path / "Asset.usdz"
    args = {
        "missing": [layers["wind"], tmp_path / "absent.usd"],
        "garbage": [layers["wind"], odd_layers["garbage"]],
        "rate": [layers["ribbon"], odd_layers["rate"]],
        "range": [layers["wind"], f"Long={odd_layers['range']}"],
        "units": [layers["tree"], f"Other={odd_layers['units']}"],
        "spec": [layers["wind"], "--variant", f"take{layers['markers']}"],
        "spec_name": [layers["wind"], "--variant", f"my take=raw:{layers['markers']}"],
        "extension": [layers["wind"]],
        "duplicate": [layers["wind"], odd_layers["range"].with_name("long_wind.usdc")],
        "duplicate_variant": ["--variant", f"a=x:{layers['markers']}", "--variant", f"b=y:{layers['markers']}"],
    }[case]
    if case == "extension":
        out = tmp_path / "Asset.abc"
    code, _, err = run_cli("assemble", *args, "-o", out)
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []
    if case.startswith("duplicate"):
        named = [str(a).split(":")[-1] for a in args if str(a).endswith((".usdc", ".usda"))]
        assert all(str(path) in err for path in named)


def test_one_name_may_recur_only_across_variants_of_one_set(layers, tmp_path, run_cli):
    out = tmp_path / "A.usda"
    code, _, err = run_cli("assemble", layers["markers"], "--variant", f"t=a:{layers['markers']}", "-o", out)
    assert code == 2 and "would both compose as Markers" in err
    code, _, err = run_cli("assemble", "--variant", f"t=a:{layers['markers']}", "--variant",
                           f"t=b:Markers={layers['ribbon']}", "-o", out)
    assert code == 0, err
    stage = Usd.Stage.Open(str(out))
    assert not stage.GetPrimAtPath("/A/Markers/Ropes")
    stage.GetPrimAtPath("/A").GetVariantSet("t").SetVariantSelection("b")
    assert stage.GetPrimAtPath("/A/Markers/Ropes")
