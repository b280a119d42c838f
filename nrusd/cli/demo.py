"""nrusd demo: the main job on the embedded default input in assets/."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HELP = "run the whole pipeline on the embedded default input (assets/)"
DESCRIPTION = """Run the whole nrusd pipeline on the small captures embedded in assets/, exactly
as a TD would chain the commands, then check every layer it wrote. Each step
is printed with its command line so it can be rerun by hand.

examples:
  nrusd demo -o demo_out
  nrusd demo -o demo_out --list
"""


def demo_steps(out: Path) -> list[tuple[str, list[str]]]:
    """(title, nrusd arguments) of every demo step, in order; the last checks all layers."""
    from nrusd_assets import ASSET_DIR

    steps = [
        ("ingest the embedded rope capture (C3D, mm, Z up)",
         ["ingest", str(ASSET_DIR / "dangling_ropes.c3d"), "-o", str(out / "ropes_markers.usd"), "--labeled",
          "--traces", str(out / "ropes_truth.usd")]),
        ("synthesize a jump-rope session with an actor, with ground truth",
         ["synth", "jump-rope", "--seed", "7", "--duration", "3", "-o", str(out / "synth_jump_rope")]),
    ]
    return steps


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", type=Path, required=True, help="folder for every layer the demo writes")
    parser.add_argument("--list", action="store_true", help="print the steps without running them")


def _written_layers(out: Path) -> list[Path]:
    return sorted(p for p in out.rglob("*") if p.suffix in (".usd", ".usda", ".usdc") and not p.name.startswith("."))


def run(args: argparse.Namespace) -> int:
    import shlex

    from nrusd.cli.main import main

    out: Path = args.output
    steps = demo_steps(out)
    if args.list:
        for title, argv in steps:
            print(f"# {title}\nnrusd {shlex.join(argv)}")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    for index, (title, argv) in enumerate(steps, start=1):
        print(f"[{index}/{len(steps) + 1}] {title}\n    nrusd {shlex.join(argv)}", flush=True)
        started = time.perf_counter()
        code = main(argv + ["--quiet"] if argv[0] in ("ingest", "track", "rope") else argv)
        if code != 0:
            sys.stderr.write(f"nrusd demo: step {index} ({title}) failed with exit code {code}\n")
            return code
        print(f"    done in {time.perf_counter() - started:.1f} s", flush=True)
    layers = _written_layers(out)
    print(f"[{len(steps) + 1}/{len(steps) + 1}] check every layer written ({len(layers)} files)", flush=True)
    code = main(["check", *map(str, layers)])
    if code == 0:
        print(f"nrusd demo: all layers in {out} pass nrusd check; open them in usdview")
    return code
