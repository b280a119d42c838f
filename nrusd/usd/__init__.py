"""The USD adapter: the only package in nrusd that imports ``pxr``.

Importing it registers the nrusd codeless schemas before any stage is opened.
"""
from nrusd.usd._plugin import register_schemas

register_schemas()

from nrusd.usd.capture_api import apply_capture_meta, read_capture_meta  # noqa: E402
from nrusd.usd.check import Problem, check_file, check_stage  # noqa: E402
from nrusd.usd.curves import define_curves, read_curves  # noqa: E402
from nrusd.usd.layer import (  # noqa: E402
    LayerProvenance,
    check_output_path,
    create_stage,
    file_sha256,
    get_prim,
    open_stage,
    save_stage,
)
from nrusd.usd.layers import (  # noqa: E402
    CAPTURE_PATH,
    DISPUTED_PATH,
    MARKERS_PATH,
    TRACES_PATH,
    UNUSED_PATH,
    write_markers_layer,
    write_traces_layer,
)
from nrusd.usd.points import (  # noqa: E402
    define_markers,
    define_traces,
    read_markers,
    read_per_trace,
    read_traces,
)
from nrusd.usd.wind import (  # noqa: E402
    ANIMATION_PATH,
    WIND_PATH,
    read_tree_structure,
    read_wind_layer,
    write_animation_layer,
    write_wind_layer,
)

__all__ = [
    "CAPTURE_PATH",
    "DISPUTED_PATH",
    "MARKERS_PATH",
    "TRACES_PATH",
    "UNUSED_PATH",
    "write_markers_layer",
    "write_traces_layer",
    "LayerProvenance",
    "Problem",
    "apply_capture_meta",
    "check_file",
    "check_output_path",
    "check_stage",
    "create_stage",
    "define_curves",
    "define_markers",
    "define_traces",
    "file_sha256",
    "get_prim",
    "open_stage",
    "read_capture_meta",
    "read_curves",
    "read_markers",
    "read_per_trace",
    "read_traces",
    "save_stage",
    "ANIMATION_PATH",
    "WIND_PATH",
    "read_tree_structure",
    "read_wind_layer",
    "write_animation_layer",
    "write_wind_layer",
]
