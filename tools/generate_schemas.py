"""Regenerate the nrusd codeless schema plugin from ``schemas/schema.usda``.

Runs ``python -m pxr.Usd.usdGenSchema`` (needs jinja2, a development-only
dependency) and replaces the ``@PLUG_INFO_*@`` placeholders it writes, so the
plugin registers with full definitions (see shared FACTS.md, codeless schemas).

Usage: python tools/generate_schemas.py
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

SCHEMAS = Path(__file__).resolve().parent.parent / "schemas"


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(
            [sys.executable, "-m", "pxr.Usd.usdGenSchema", str(SCHEMAS / "schema.usda"), tmp],
            check=True,
        )
        plug_info = json.loads(
            "\n".join(
                line for line in Path(tmp, "plugInfo.json").read_text().splitlines()
                if not line.lstrip().startswith("#")
            )
        )
        for plugin in plug_info["Plugins"]:
            plugin["Root"] = "."
            plugin["ResourcePath"] = "."
            plugin.pop("LibraryPath", None)
        (SCHEMAS / "plugInfo.json").write_text(json.dumps(plug_info, indent=4) + "\n")
        (SCHEMAS / "generatedSchema.usda").write_text(Path(tmp, "generatedSchema.usda").read_text())
    print(f"wrote {SCHEMAS / 'plugInfo.json'} and {SCHEMAS / 'generatedSchema.usda'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
