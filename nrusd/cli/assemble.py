"""nrusd assemble: stage layers composed into one deliverable asset (.usda/.usdc/.usd or a .usdz package)."""
from __future__ import annotations

import argparse
from pathlib import Path

HELP = "compose stage layers into one asset (references, payloads, variant sets; usdz package)"
DESCRIPTION = """Write a root asset layer whose defaultPrim /NAME (Xform, kind component or
assembly, assetInfo, extentsHint) composes each stage layer under a child prim
named after its content: Markers, Traces, Ropes, Skeleton, Tree, AnimatedTree,
Wind, ... Animated layers come in as payloads (load/unload them in usdview),
static ones as references (--payload all|none to choose otherwise). Name a
child yourself with CHILD=LAYER. --variant SET=NAME:LAYER puts a layer in
variant NAME of the variant set SET on /NAME; the first variant given is the
default selection. The layers must share metersPerUnit and upAxis, and the
animated ones timeCodesPerSecond and start/end time codes; these become the
asset's. Paths to the layers are written relative to the output.

A .usdz output packages the asset with every layer and texture it depends on
(capture source files such as .c3d are left out: a usdz may not hold them).
--flatten copies every layer's content into the one output layer instead of
composing it (variant sets are kept).

examples:
  nrusd assemble ropes.usd skeleton.usd tree.usd wind.usd tree_animated.usd -o Orchard.usda
  nrusd assemble --variant take=raw:markers.usd --variant take=repaired:ropes.usd -o Take.usdz
  nrusd assemble wind.usd --variant tree=particle:tree.usd --variant tree=lsystem:tree_lsystem.usd -o Tree.usdz
  nrusd assemble Drop=drop_rope.usd ropes.usd -o Ropes.usdc --kind assembly --flatten
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("layers", nargs="*", metavar="LAYER", help="stage layers to compose; CHILD=LAYER names the child prim")
    parser.add_argument("-o", "--output", required=True, type=Path, help="asset (.usda, .usdc, .usd or .usdz)")
    parser.add_argument("--name", help="root prim and asset name (default: the output's file stem)")
    parser.add_argument("--kind", choices=("component", "assembly"), default="component",
                        help="model kind of the root (default: component; its children become subcomponents)")
    parser.add_argument("--variant", action="append", default=[], metavar="SET=NAME:LAYER",
                        help="a layer in variant NAME of variant set SET (repeatable; LAYER may be CHILD=LAYER)")
    parser.add_argument("--payload", choices=("auto", "all", "none"), default="auto",
                        help="which layers compose as payloads: auto = the animated ones (default), all, none")
    parser.add_argument("--flatten", action="store_true", help="write one layer holding every layer's content")


def run(args: argparse.Namespace) -> int:
    import sys

    from nrusd.usd import LayerProvenance
    from nrusd.usd.assemble import assemble_asset, parse_layer_spec, parse_variant_spec

    parts = [parse_layer_spec(spec) for spec in args.layers] + [parse_variant_spec(spec) for spec in args.variant]
    provenance = LayerProvenance(
        tool="nrusd assemble",
        parameters={"name": args.name or "", "kind": args.kind, "payload": args.payload, "flatten": args.flatten,
                    "variants": list(args.variant)},
        inputs=tuple(str(part.layer) for part in parts),
    )
    asset = assemble_asset(args.output, parts, provenance, name=args.name, kind=args.kind, payload=args.payload,
                           flatten=args.flatten)
    how = (f"{asset.n_flattened} layer(s) flattened" if args.flatten
           else f"{asset.n_payloads} payload(s), {asset.n_references} reference(s)")
    sets = "".join(f", variant set {name} ({', '.join(variants)})" for name, variants in asset.variant_sets.items())
    for path in asset.left_out:
        sys.stderr.write(f"nrusd assemble: {path} left out of the package (a usdz may not hold it)\n")
    size = asset.path.stat().st_size
    shown = f"{size / 1e6:.1f} MB" if size >= 1e6 else f"{size / 1e3:.1f} kB"
    print(f"nrusd assemble: /{asset.name}: {how}{sets} -> {asset.path} ({shown})")
    return 0
