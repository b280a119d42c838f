"""nrusd preview: a picture of any layer at one or several time codes."""
from __future__ import annotations

import argparse
from pathlib import Path

HELP = "render a layer to an image (one frame, or a contact sheet of several)"
DESCRIPTION = """Render the composed geometry of a USD layer off screen (pyvista) and write an
image (OpenImageIO: .png, .jpg, .exr, ...): points as spheres, curves as tubes,
meshes and instanced leaves shaded. With --frames, a contact sheet of several
time codes, left to right, top to bottom.

examples:
  nrusd preview rope.usd -o rope.png
  nrusd preview rope.usd -o rope_sheet.png --frames 100 200 300 400
  nrusd preview tree.usd -o tree.png --size 1024 768
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("layer", type=Path, help="USD layer to render")
    parser.add_argument("-o", "--output", type=Path, required=True, help="image file (.png, .jpg, .exr, ...)")
    parser.add_argument("--frames", type=float, nargs="+", metavar="T", help="time codes (default: the start)")
    parser.add_argument("--columns", type=int, default=4, help="contact sheet columns (default: 4)")
    parser.add_argument("--size", type=int, nargs=2, default=(800, 600), metavar=("W", "H"),
                        help="pixels per frame (default: 800 600)")


def run(args: argparse.Namespace) -> int:
    from nrusd.deliver.preview import contact_sheet, render_geometry, write_image
    from nrusd.errors import ParameterError
    from nrusd.usd import open_stage
    from nrusd.usd.geometry import stage_geometry

    if args.columns < 1 or min(args.size) < 16:
        raise ParameterError("--columns must be >= 1 and --size at least 16 x 16 pixels")
    stage = open_stage(args.layer)
    frames = args.frames or [stage.GetStartTimeCode()]
    images = [
        render_geometry(stage_geometry(stage, frame), size=tuple(args.size),
                        title=f"{args.layer.name}  t={frame:g}" if len(frames) > 1 else args.layer.name)
        for frame in frames
    ]
    image = images[0] if len(images) == 1 else contact_sheet(images, min(args.columns, len(images)))
    write_image(image, args.output)
    print(f"nrusd preview: {len(frames)} frame(s) of {args.layer} -> {args.output}")
    return 0
