"""The nrusd codeless USD schema plugin (``plugInfo.json`` + ``generatedSchema.usda``).

``schema.usda`` is the source; ``tools/generate_schemas.py`` regenerates the plugin.
Point any USD application at this folder with ``PXR_PLUGINPATH_NAME`` to see the types.
"""
from pathlib import Path

PLUGIN_DIR = Path(__file__).resolve().parent
