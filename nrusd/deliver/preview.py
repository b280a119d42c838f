"""Off-screen preview images of grown trees and of whole stages with pyvista (loaded lazily).

Set ``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow`` to render without an
X server (FACTS.md: 0.45 s for the first frame instead of 1.1 s).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nrusd.errors import ParameterError
from nrusd.tree.leaves import BARK_BROWN, Instances, bake_instances
from nrusd.tree.model import TreeStructure


def _pyvista():
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    try:
        import pyvista
    except ImportError:
        raise ParameterError("previews need pyvista: pip install 'pyvista>=0.44'") from None
    return pyvista


def _faces(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """VTK's flat face list: n, i0, ..., i(n-1) per face."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)
    flat = np.empty(len(indices) + len(counts), dtype=np.int64)
    count_at = starts + np.arange(len(counts))
    is_index = np.ones(len(flat), dtype=bool)
    is_index[count_at] = False
    flat[count_at] = counts
    flat[is_index] = indices
    return flat


def _polyline_cells(counts: np.ndarray) -> np.ndarray:
    """VTK's flat line list for consecutive polylines of ``counts`` vertices."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return np.concatenate([np.concatenate([[n], np.arange(s, s + n)]) for s, n in zip(starts, counts, strict=True)])


def _new_plotter(pv, size: tuple[int, int]):
    """An off-screen plotter with the sky-gradient background all previews share."""
    plotter = pv.Plotter(off_screen=True, window_size=list(size))
    plotter.set_background("lightsteelblue", top="white")
    return plotter


def _capture(plotter, *, title: str, font_size: int, azimuth: float, elevation: float) -> np.ndarray:
    """Title, frame the scene from the front (+Z) turned by ``azimuth`` / ``elevation`` degrees; (H, W, 3) uint8."""
    if title:
        plotter.add_text(title, font_size=font_size)
    plotter.view_xy()
    plotter.camera.azimuth = azimuth
    plotter.camera.elevation = elevation
    plotter.reset_camera()
    image = plotter.screenshot(return_img=True)
    plotter.close()
    return np.asarray(image[..., :3], dtype=np.uint8)


def render_tree(
    tree: TreeStructure,
    output_path: str | os.PathLike,
    *,
    instances: tuple[Instances, ...] = (),
    tips: np.ndarray | None = None,
    size: tuple[int, int] = (800, 800),
    azimuth: float = 30.0,
    title: str = "",
) -> Path:
    """Render branches (tubes sized by radius), instanced leaves and optional tips to an image file.

    Works on the arrays of a grown tree before any layer is written (the
    stage-level preview is :func:`render_geometry`); written atomically by
    :func:`write_image`, format from the suffix.

    Parameters
    ----------
    tree : TreeStructure
        Radii in metres set the tube thickness (at least 1 mm).
    output_path : path
        Image to write, e.g. ``tree.png``.
    instances : tuple of Instances
        Leaves, flowers, fruits; baked into meshes coloured by prototype.
    tips : (K, 3) float, optional
        Recorded tips in metres, drawn as white spheres.
    size : (width, height) int
        Image size in pixels.
    azimuth : float
        Camera turn about the up axis from the front view, degrees.
    title : str
        Text drawn in the top-left corner.

    Returns
    -------
    Path
        ``output_path``.
    """
    pv = _pyvista()
    plotter = _new_plotter(pv, size)
    edges = tree.edges()
    radius = np.maximum(tree.radius, 1e-3)
    # one tube per thickness class: pyvista tubes take a single radius per polydata
    classes = np.digitize(radius[edges[:, 1]], np.geomspace(radius.min(), radius.max() + 1e-9, 8))
    for value in np.unique(classes):
        chosen = edges[classes == value]
        poly = pv.PolyData(tree.nodes[chosen.ravel()], lines=_polyline_cells(np.full(len(chosen), 2)))
        tube_radius = float(np.median(radius[chosen[:, 1]]))
        plotter.add_mesh(poly.tube(radius=tube_radius, n_sides=6), color=BARK_BROWN)
    for group in instances:
        for proto, points, counts, indices in bake_instances(group):
            plotter.add_mesh(pv.PolyData(points, _faces(counts, indices)), color=proto.colour)
    if tips is not None and len(tips):
        plotter.add_points(np.asarray(tips), color="white", point_size=8, render_points_as_spheres=True)
    image = _capture(plotter, title=title, font_size=12, azimuth=azimuth, elevation=10.0)
    return write_image(image, output_path)


def render_geometry(geometry, *, size: tuple[int, int] = (800, 600), title: str = "",
                    azimuth: float = 30.0, elevation: float = 15.0) -> np.ndarray:
    """Render a :class:`nrusd.usd.geometry.StageGeometry` off screen; (H, W, 3) uint8 image.

    Points are fixed-size spheres, curves tubes of their mean width (at least
    1/1000 of the scene), meshes shaded with their display colour; the camera
    frames the whole geometry.
    """
    pv = _pyvista()
    lo, hi = geometry.bounds()
    plotter = _new_plotter(pv, size)
    for points, _widths in geometry.points:
        plotter.add_points(points, color="orangered", point_size=6.0, render_points_as_spheres=True)
    for vertices, counts, width in geometry.polylines:
        poly = pv.PolyData(vertices, lines=_polyline_cells(counts))
        plotter.add_mesh(poly.tube(radius=max(width / 2, 1e-3 * float(np.max(hi - lo))), n_sides=8), color=BARK_BROWN)
    for points, counts, indices, colour in geometry.meshes:
        plotter.add_mesh(pv.PolyData(points, _faces(counts, indices)), color=tuple(colour), smooth_shading=True)
    return _capture(plotter, title=title, font_size=10, azimuth=azimuth, elevation=elevation)


def write_image(image: np.ndarray, output_path: str | os.PathLike) -> Path:
    """Write an (H, W, 3) uint8 image with OpenImageIO (format from the suffix: .png, .exr, .jpg, ...), atomically."""
    from nrusd.fileio import atomic_output

    try:
        import OpenImageIO as oiio
    except ImportError:
        raise ParameterError("writing images needs OpenImageIO: pip install openimageio") from None
    output_path = Path(output_path)
    with atomic_output(output_path) as temp_path:
        out = oiio.ImageOutput.create(str(output_path))
        if out is None:
            raise ParameterError(f"{output_path}: OpenImageIO cannot write this image format")
        spec = oiio.ImageSpec(image.shape[1], image.shape[0], image.shape[2], oiio.UINT8)
        out.open(str(temp_path), spec)
        out.write_image(np.ascontiguousarray(image))
        out.close()
    return output_path


def contact_sheet(images: list[np.ndarray], columns: int) -> np.ndarray:
    """Tile equally sized (H, W, 3) images row by row into one image, white where none."""
    height, width = images[0].shape[:2]
    rows = -(-len(images) // columns)
    sheet = np.full((rows * height, columns * width, 3), 255, dtype=np.uint8)
    for index, image in enumerate(images):
        r, c = divmod(index, columns)
        sheet[r * height:(r + 1) * height, c * width:(c + 1) * width] = image
    return sheet


LINE_COLOURS = ["black", "tab:red", "tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink",
                "tab:gray", "tab:olive", "tab:cyan"]


def plot_lines(output_path: str | os.PathLike, x: np.ndarray, series: dict[str, np.ndarray], *, x_label: str,
               y_label: str, title: str = "", size: tuple[int, int] = (1000, 650)) -> Path:
    """A line chart PNG (pyvista Chart2D), one line per named series; the first is drawn bold.

    Used for Fig. 3.8 (mean gap-filling error against gap length per filler).
    """
    pv = _pyvista()
    chart = pv.Chart2D(x_label=x_label, y_label=y_label)
    chart.title = title
    for index, (name, values) in enumerate(series.items()):
        chart.line(np.asarray(x, dtype=float), np.asarray(values, dtype=float),
                   color=LINE_COLOURS[index % len(LINE_COLOURS)], width=3.0 if index == 0 else 1.5, label=name)
    plotter = pv.Plotter(off_screen=True, window_size=list(size))
    plotter.add_chart(chart)
    image = plotter.screenshot(return_img=True)
    plotter.close()
    return write_image(np.asarray(image[..., :3], dtype=np.uint8), output_path)
