"""Registration of the nrusd codeless schema plugin.

Must run before the first stage is opened or the schema registry is touched,
else the types are known but their definitions are empty (shared FACTS.md).
``nrusd/usd/__init__.py`` calls :func:`register_schemas` before anything else.
"""
from __future__ import annotations

from pxr import Plug

import nrusd_schemas

_registered = False


def register_schemas() -> None:
    """Register ``schemas/plugInfo.json`` with USD's plugin registry (idempotent)."""
    global _registered
    if not _registered:
        Plug.Registry().RegisterPlugins(str(nrusd_schemas.PLUGIN_DIR))
        _registered = True
