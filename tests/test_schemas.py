"""The codeless schema plugin resolves in a fresh interpreter (types, attributes, fallbacks)."""
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import nrusd_schemas


def run_fresh(code: str, env_plugin_path: bool = False) -> dict:
    import os

    env = dict(os.environ)
    if env_plugin_path:
        env["PXR_PLUGINPATH_NAME"] = str(nrusd_schemas.PLUGIN_DIR)
    output = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                            check=True, env=env).stdout
    return json.loads(output.strip().splitlines()[-1])


PROBE = """
    import json
    {setup}
    from pxr import Usd, UsdGeom
    registry = Usd.SchemaRegistry()
    wind = registry.FindConcretePrimDefinition("NrWindField")
    capture = registry.FindAppliedAPIPrimDefinition("NrCaptureAPI")
    stage = Usd.Stage.CreateInMemory()
    prim = stage.DefinePrim("/Wind", "NrWindField")
    print(json.dumps({{
        "wind_props": sorted(wind.GetPropertyNames()),
        "capture_props": sorted(capture.GetPropertyNames()),
        "is_boundable": prim.IsA(UsdGeom.Boundable),
        "spacing": list(prim.GetAttribute("spacing").Get()),
        "visibility": prim.GetAttribute("visibility").Get(),
        "source_format": capture.GetAttributeFallbackValue("nrusd:capture:sourceFormat"),
    }}))
"""


def check_probe(result: dict) -> None:
    assert {"dimensions", "origin", "spacing", "vel", "tke", "extent", "visibility"} <= set(result["wind_props"])
    assert "nrusd:capture:rate" in result["capture_props"] and "nrusd:capture:markerNames" in result["capture_props"]
    assert result["is_boundable"] is True
    assert result["spacing"] == [1.0, 1.0, 1.0]
    assert result["visibility"] == "inherited"  # inherited fallback from the generated schema
    assert result["source_format"] == "unknown"


def test_schemas_register_through_nrusd_usd():
    check_probe(run_fresh(PROBE.format(setup="import nrusd.usd")))


def test_schemas_register_through_pxr_pluginpath():
    # how a TD makes usdview or any USD app see the types
    check_probe(run_fresh(PROBE.format(setup=""), env_plugin_path=True))


def test_plugin_has_no_placeholders():
    text = (Path(nrusd_schemas.PLUGIN_DIR) / "plugInfo.json").read_text()
    assert "@PLUG_INFO" not in text
