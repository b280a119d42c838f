"""Ground-truth layers of the tree scenes (``nrusd synth tree-branches|tree-tips|tree-leaves``).

Besides ``markers.usd`` and ``truth.usd`` (:func:`nrusd.usd.truth.write_capture_layers`)
a tree scene writes:

* on ``truth.usd``'s traces, per-trace arrays ``nrusd:trace:node`` (tree
  node of each marker), ``branch`` (chain of the true tree), ``kind``
  (0 branch, 1 tip, 2 leaf) and ``parent`` (true parent marker column, -1 none);
* on ``/Capture`` of ``markers.usd``, the capture metadata a session log
  would hold: ``nrusd:capture:fanPosition`` and ``nrusd:capture:windDirection``
  (4.3: "the wind direction is inferred from where the fan sits");
* ``tree.usd`` (sublayering truth.usd): the true tree as time-sampled linear
  ``BasisCurves`` ``/Capture/Tree``, one curve per branch from its base to
  its tip, widths = branch diameter; and ``/Capture/Wind``, the wind used:
  time-sampled ``nrusd:wind:velocity`` at the crown centre (m/s) and
  ``nrusd:wind:phase`` (0 still, 1 low, 2 high), with the fan's parameters.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom

from nrusd.capture.rigs.tree_scenes import TreeScene
from nrusd.fileio import removed_on_failure
from nrusd.usd.capture_api import apply_capture_meta
from nrusd.usd.curves import define_curves
from nrusd.usd.layer import LayerProvenance, create_stage, save_stage
from nrusd.usd.layers import CAPTURE_PATH
from nrusd.usd.truth import check_scene_dir, register_scene_writer, write_capture_layers

TREE_PATH = "/Capture/Tree"
WIND_PATH = "/Capture/Wind"
TREE_FILE = "tree.usd"


def tree_per_trace(scene: TreeScene) -> dict[str, np.ndarray]:
    """The per-trace truth arrays of a tree scene, by attribute name."""
    return {
        "node": scene.marker_node.astype(np.int64),
        "branch": scene.marker_branch.astype(np.int64),
        "kind": scene.marker_kind.astype(np.int64),
        "parent": scene.marker_parent.astype(np.int64),
    }


def author_fan(prim: Usd.Prim, fan_position: np.ndarray, wind_direction: np.ndarray) -> None:
    """Fan position (m) and dominant wind direction (unit) as capture metadata on ``prim``."""
    prim.CreateAttribute("nrusd:capture:fanPosition", Sdf.ValueTypeNames.Point3d, custom=True).Set(
        tuple(map(float, fan_position)))
    prim.CreateAttribute("nrusd:capture:windDirection", Sdf.ValueTypeNames.Vector3d, custom=True).Set(
        tuple(map(float, wind_direction)))


def write_tree_truth_layer(output_path: str | os.PathLike, scene: TreeScene, provenance: LayerProvenance,
                           sublayers: tuple[str, ...] = ()) -> Path:
    """``tree.usd``: the true tree's motion as BasisCurves and the wind that drove it."""
    stage = create_stage(output_path, rate=scene.rate, start=0, end=scene.n_frames - 1, provenance=provenance,
                         sublayers=sublayers)
    capture = stage.GetPrimAtPath(CAPTURE_PATH)
    apply_capture_meta(capture, scene.truth.meta)
    author_fan(capture, scene.fan_position, scene.wind_direction)
    chains = scene.tree.branches()
    vertices = np.concatenate(chains)
    define_curves(stage, TREE_PATH, scene.node_positions[:, vertices], np.array([len(c) for c in chains]),
                  widths=2 * scene.tree.radius[vertices], curve_type=UsdGeom.Tokens.linear, time_sampled=True)
    wind = UsdGeom.Scope.Define(stage, WIND_PATH).GetPrim()
    velocity = wind.CreateAttribute("nrusd:wind:velocity", Sdf.ValueTypeNames.Vector3f, custom=True)
    phase = wind.CreateAttribute("nrusd:wind:phase", Sdf.ValueTypeNames.Int, custom=True)
    velocity.SetDocumentation("free wind at the crown centre before crown sheltering, m/s")
    layer = stage.GetRootLayer()
    with Sdf.ChangeBlock():
        for frame in range(scene.n_frames):
            layer.SetTimeSample(velocity.GetPath(), frame, Gf.Vec3f(*map(float, scene.wind_velocity[frame])))
            layer.SetTimeSample(phase.GetPath(), frame, int(scene.phase[frame]))
    fan = scene.wind
    statics = {
        "phaseDurations": (Sdf.ValueTypeNames.DoubleArray, list(fan.phase_durations)),
        "phaseSpeeds": (Sdf.ValueTypeNames.DoubleArray, list(fan.phase_speeds)),
        "turbulenceIntensity": (Sdf.ValueTypeNames.Double, float(fan.turbulence_intensity)),
        "seed": (Sdf.ValueTypeNames.Int, int(fan.seed)),
        "direction": (Sdf.ValueTypeNames.Vector3d, tuple(map(float, fan.direction))),
    }
    for name, (value_type, value) in statics.items():
        wind.CreateAttribute(f"nrusd:wind:{name}", value_type, custom=True).Set(value)
    return save_stage(stage, output_path)


def write_tree_scene(scene: TreeScene, out_dir: str | os.PathLike, provenance: LayerProvenance) -> list[Path]:
    """markers.usd (with the fan metadata), truth.usd (with the per-trace truth), tree.usd; all or nothing."""
    out_dir = check_scene_dir(out_dir)
    written = write_capture_layers(
        scene, out_dir, provenance, per_trace=tree_per_trace(scene),
        author_capture=lambda prim: author_fan(prim, scene.fan_position, scene.wind_direction))
    with removed_on_failure(written):
        written.append(write_tree_truth_layer(out_dir / TREE_FILE, scene, provenance, sublayers=(str(written[1]),)))
    return written


register_scene_writer(TreeScene, write_tree_scene)
