"""Wind-field and animated-tree layers (dissertation ch. 6; ``nrusd wind``, ``nrusd animate``).

``wind.usd``::

    /Wind      NrWindField (default prim): int3 dimensions, point3f origin (centre
               of cell 0), float3 spacing, and per frame (time code = frame)
               vector3f[] vel (m/s) and float[] tke (m^2/s^2), cells x-fastest

``anim.usd``::

    /Tree            Xform (default prim)
      Branches       BasisCurves (linear), one curve per chain base -> tip,
                     time-sampled points, widths = branch diameter

Trees are read from either a ``nrusd grow`` layer (``/Tree/Branches``, the
selected shape variant) or a rig's ``tree.usd`` (``/Capture/Tree``, its rest
pose at the first time sample).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from nrusd.errors import LayerContentError
from nrusd.tree.model import TreeStructure
from nrusd.usd.curves import define_curves, read_curves
from nrusd.usd.layer import LayerProvenance, create_stage, get_prim, save_stage

if TYPE_CHECKING:
    from nrusd.wind.grid import WindField

WIND_PATH = "/Wind"
ANIMATION_PATH = "/Tree"
TREE_CURVE_PATHS = ("/Tree/Branches", "/Capture/Tree")  # nrusd grow, nrusd synth tree-*'s tree.usd
MIN_WIDTH = 1e-4  # m: a curve width must be positive to render


def _flat_cells(values: np.ndarray) -> np.ndarray:
    """(nx, ny, nz, ...) -> (nx * ny * nz, ...) in the schema's x-fastest order."""
    return np.swapaxes(values, 0, 2).reshape(-1, *values.shape[3:])


def _grid_cells(flat: np.ndarray, dimensions: tuple[int, int, int]) -> np.ndarray:
    """Inverse of :func:`_flat_cells`."""
    nx, ny, nz = dimensions
    return np.swapaxes(flat.reshape(nz, ny, nx, *flat.shape[1:]), 0, 2)


def write_wind_layer(output_path: str | os.PathLike, field_: WindField, provenance: LayerProvenance,
                     *, sublayers: tuple[str, ...] = ()) -> Path:
    """Write ``field_`` as the ``/Wind`` NrWindField of a new layer (atomic)."""
    stage = create_stage(output_path, rate=field_.rate, start=0, end=field_.n_frames - 1, provenance=provenance,
                         default_prim=WIND_PATH.strip("/"), root_type="NrWindField", sublayers=sublayers)
    prim = stage.GetPrimAtPath(WIND_PATH)
    prim.GetAttribute("dimensions").Set(Gf.Vec3i(*field_.dimensions))
    prim.GetAttribute("origin").Set(Gf.Vec3f(*map(float, field_.origin)))
    prim.GetAttribute("spacing").Set(Gf.Vec3f(*map(float, field_.spacing)))
    lower, upper = field_.bounds()
    half = field_.spacing / 2
    UsdGeom.Boundable(prim).CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([lower - half, upper + half])))
    layer = stage.GetRootLayer()
    vel, tke = prim.GetAttribute("vel"), prim.GetAttribute("tke")

    def cell_values(frame: int) -> tuple[Vt.Vec3fArray, Vt.FloatArray]:
        return (Vt.Vec3fArray.FromNumpy(_flat_cells(field_.velocity[frame])),
                Vt.FloatArray.FromNumpy(_flat_cells(field_.tke[frame]).astype(np.float32)))

    # the first Set authors the attribute specs; the bulk of the samples goes straight to the layer
    first_vel, first_tke = cell_values(0)
    vel.Set(first_vel, 0)
    tke.Set(first_tke, 0)
    with Sdf.ChangeBlock():
        for frame in range(1, field_.n_frames):
            frame_vel, frame_tke = cell_values(frame)
            layer.SetTimeSample(vel.GetPath(), frame, frame_vel)
            layer.SetTimeSample(tke.GetPath(), frame, frame_tke)
    return save_stage(stage, output_path)


def read_wind_layer(stage: Usd.Stage, prim_path: str = WIND_PATH) -> WindField:
    """The NrWindField at ``prim_path`` as a :class:`WindField` (tke zero if not authored)."""
    # imported here: every command imports nrusd.usd, only the wind ones need the wind package
    from nrusd.wind.grid import WindField

    prim = get_prim(stage, prim_path, "NrWindField")
    where = f"{stage.GetRootLayer().identifier}: {prim_path}"
    dimensions = tuple(int(n) for n in prim.GetAttribute("dimensions").Get())
    if min(dimensions) < 1:
        raise LayerContentError(f"{where}: dimensions {dimensions} must all be >= 1")
    n_cells = int(np.prod(dimensions))
    vel = prim.GetAttribute("vel")
    times = vel.GetTimeSamples() or ([Usd.TimeCode.Default()] if vel.HasAuthoredValue() else [])
    if not times:
        raise LayerContentError(f"{where}: no vel samples")
    tke_attr = prim.GetAttribute("tke")
    velocity, tke = [], []
    for time in times:
        value = np.asarray(vel.Get(time), dtype=np.float64).reshape(-1, 3)
        energy = tke_attr.Get(time) if tke_attr.HasAuthoredValue() else None
        energy = np.zeros(n_cells) if energy is None else np.asarray(energy, dtype=np.float64)
        if len(value) != n_cells or len(energy) != n_cells:
            raise LayerContentError(f"{where}: vel/tke have {len(value)}/{len(energy)} values for {n_cells} cells")
        velocity.append(_grid_cells(value, dimensions))
        tke.append(_grid_cells(energy, dimensions))
    return WindField(origin=np.asarray(prim.GetAttribute("origin").Get(), dtype=np.float64),
                     spacing=np.asarray(prim.GetAttribute("spacing").Get(), dtype=np.float64),
                     velocity=np.stack(velocity), tke=np.stack(tke), rate=stage.GetTimeCodesPerSecond())


def read_tree_structure(stage: Usd.Stage) -> TreeStructure:
    """The tree at rest from a grow layer or a rig's tree.usd (see the module docstring)."""
    from nrusd.wind.replay import tree_from_chains

    for prim_path in TREE_CURVE_PATHS:
        prim = stage.GetPrimAtPath(prim_path)
        if prim and prim.IsA(UsdGeom.BasisCurves):
            points, counts = read_curves(stage, prim_path)
            if points.ndim == 3:
                points = points[0]  # a rig's tree.usd: frame 0 is in the still phase, at rest
            widths_attr = UsdGeom.BasisCurves(prim).GetWidthsAttr()
            times = widths_attr.GetTimeSamples()
            widths = widths_attr.Get(times[0]) if times else widths_attr.Get()
            widths = None if widths is None or len(widths) != len(points) else np.asarray(widths, dtype=np.float64)
            try:
                return tree_from_chains(points, counts, widths)
            except LayerContentError as error:
                raise LayerContentError(f"{stage.GetRootLayer().identifier}: {prim_path}: {error}") from None
    raise LayerContentError(f"{stage.GetRootLayer().identifier}: no branch curves at {' or '.join(TREE_CURVE_PATHS)}")


def write_animation_layer(output_path: str | os.PathLike, tree: TreeStructure, positions: np.ndarray, rate: float,
                          provenance: LayerProvenance, *, sublayers: tuple[str, ...] = ()) -> Path:
    """``/Tree/Branches``: the animated tree's chains as time-sampled linear BasisCurves (atomic).

    Parameters
    ----------
    positions : (F, N, 3) float
        Node positions per frame, metres (frame i at time code i).
    """
    # imported here: nrusd.tree.leaves pulls scipy.spatial into every command that imports nrusd.usd
    from nrusd.tree.leaves import BARK_BROWN

    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 3 or positions.shape[1:] != (tree.n_nodes, 3):
        raise LayerContentError(f"animation positions must be (F, {tree.n_nodes}, 3), got {positions.shape}")
    chains = [chain for chain in tree.branches() if len(chain) >= 2]
    if not chains:
        raise LayerContentError("the tree has no branch with two nodes")
    order = np.concatenate(chains)
    stage = create_stage(output_path, rate=rate, start=0, end=len(positions) - 1, provenance=provenance,
                         default_prim=ANIMATION_PATH.strip("/"), sublayers=sublayers)
    curves = define_curves(stage, f"{ANIMATION_PATH}/Branches", positions[:, order],
                           np.array([len(chain) for chain in chains]),
                           widths=np.maximum(2 * tree.radius[order], MIN_WIDTH), curve_type=UsdGeom.Tokens.linear,
                           time_sampled=True)
    curves.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray.FromNumpy(
        np.asarray(BARK_BROWN, dtype=np.float32).reshape(1, 3)))
    return save_stage(stage, output_path)


__all__ = [
    "ANIMATION_PATH",
    "WIND_PATH",
    "read_tree_structure",
    "read_wind_layer",
    "write_animation_layer",
    "write_wind_layer",
]
