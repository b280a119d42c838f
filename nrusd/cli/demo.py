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
    """(title, nrusd arguments) of every demo step, in order; a last step checks all layers."""
    from nrusd_assets import ASSET_DIR

    def o(name: str) -> str:
        return str(out / name)

    return [
        ("ingest the embedded rope capture (unlabeled C3D, mm, Z up)",
         ["ingest", str(ASSET_DIR / "dangling_ropes.c3d"), "-o", o("ropes_markers.usd")]),
        ("reconstruct the five dangling ropes (ch. 3.4)", ["rope", o("ropes_markers.usd"), "-o", o("ropes.usd")]),
        ("synthesize a dropping rope with ground truth (3.5)",
         ["synth", "dropping-rope", "--seed", "2", "--duration", "6", "-o", o("synth_drop")]),
        # the rig's rope lies still on the bar first and is still swinging at the end, so it runs forward
        # (the dissertation's take ended still and ran in reverse: --reverse)
        ("reconstruct it (3.4)", ["rope", o("synth_drop/markers.usd"), "-o", o("drop_rope.usd")]),
        ("score it against the truth", ["eval", "traces", o("drop_rope.usd"), "--truth", o("synth_drop/truth.usd")]),
        ("ingest the embedded dense branch-marker capture, labeled (2.3)",
         ["ingest", str(ASSET_DIR / "tree_branches.c3d"), "-o", o("tree_branches.usd"), "--labeled"]),
        ("build the MST skeleton with skinned branch tubes (2.4)",
         ["skeleton", o("tree_branches_traces.usd"), "-o", o("skeleton.usd")]),
        ("ingest the embedded branch-tip capture (4.3)",
         ["ingest", str(ASSET_DIR / "tree_tips.c3d"), "-o", o("tree_tips.usd")]),
        ("grow the crown by particle flow, with shape variants (ch. 4)",
         ["grow", o("tree_tips.usd"), "-o", o("tree.usd"), "--method", "particle-flow"]),
        ("grow an L-system tree fitted to the same crown (ch. 5)",
         ["grow", o("tree_tips.usd"), "-o", o("tree_lsystem.usd"), "--method", "lsystem"]),
        ("estimate the wind from the branch capture's sway, with k-epsilon turbulence (ch. 6, eq. 6.1-6.8)",
         ["wind", o("tree_branches_traces.usd"), "-o", o("wind.usd")]),
        ("replay that wind on the particle-flow tree, with sheltering (6.3.3)",
         ["animate", o("tree.usd"), "--wind", o("wind.usd"), "-o", o("tree_animated.usd")]),
        ("bake the ropes for game engines: skinned tubes on 32-joint chains (UsdSkel)",
         ["bake", o("ropes.usd"), "-o", o("ropes_game.usdc"), "--joints-per-rope", "32"]),
        ("assemble the deliverable asset: ropes, skeleton, wind and animated tree, tree shape variants (usdz)",
         ["assemble", o("ropes.usd"), o("skeleton.usd"), o("wind.usd"), o("tree_animated.usd"),
          "--variant", f"tree=particle:{o('tree.usd')}", "--variant", f"tree=lsystem:{o('tree_lsystem.usd')}",
          "-o", o("demo_asset.usdz")]),
        ("picture the ropes", ["preview", o("ropes.usd"), "-o", o("ropes.png"), "--frames", "100", "250", "400", "550"]),
        ("picture the skeleton", ["preview", o("skeleton.usd"), "-o", o("skeleton.png")]),
        ("picture the trees", ["preview", o("tree.usd"), "-o", o("tree.png")]),
        ("picture the L-system tree", ["preview", o("tree_lsystem.usd"), "-o", o("tree_lsystem.png")]),
        ("picture the wind field", ["preview", o("wind.usd"), "-o", o("wind.png"), "--frames", "100", "550"]),
        ("picture the animated tree",
         ["preview", o("tree_animated.usd"), "-o", o("tree_animated.png"), "--frames", "0", "200", "400", "599"]),
    ]


QUIET_COMMANDS = ("ingest", "track", "rope", "grow", "wind", "animate")  # their progress bars would clutter the log


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", type=Path, required=True, help="folder for every layer the demo writes")
    parser.add_argument("--list", action="store_true", help="print the steps without running them")


def _written_layers(out: Path) -> list[Path]:
    return sorted(p for p in out.rglob("*") if p.suffix in (".usd", ".usda", ".usdc", ".usdz") and not p.name.startswith("."))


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
        code = main(argv + ["--quiet"] if argv[0] in QUIET_COMMANDS else argv)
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
