"""Small embedded default inputs, so ``nrusd demo`` needs no download.

Made by ``tools/make_assets.py`` from the synthetic capture rigs and written in
real capture formats, so the demo exercises the readers too.
"""
from pathlib import Path

ASSET_DIR = Path(__file__).resolve().parent
