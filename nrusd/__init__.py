"""nrusd: optical motion capture of non-rigid bodies into layered USD assets.

Implements J. Long, "Animating Non-rigid Bodies using Motion Capture" (BYU, 2013):
rope motion from unlabeled markers (ch. 3), tree skeletons (ch. 2), particle-flow
crowns (ch. 4), L-system trees (ch. 5) and wind fields from tree motion (ch. 6).

The algorithm packages (``capture``, ``track``, ``repair``, ``rope``, ``tree``,
``wind``, ``eval``) take and return numpy arrays and frozen dataclasses;
``nrusd.usd`` is the only package that imports ``pxr``.
"""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("nrusd")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+source"
