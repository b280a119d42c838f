"""Delivery: previews (pyvista, OpenImageIO) and, later, asset assembly, usdz and game bakes."""
