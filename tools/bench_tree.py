"""Benchmark and evaluate the tree stages (issue 4, section 5): speed, growth of time, crown similarity.

Runs on one core (thread pools pinned to 1) and reports every time also as a
ratio to a baseline measured in the same run -- one cKDTree build and query
of 100,000 points -- so figures compare across machines.

* Particle flow (ch. 4) for 500 / 2,000 / 8,000 tips: seconds, and the
  log-log slope of time against tips (1 = linear).
* An L-system tree of 16,807 segments (Fig. 5.1 rules, 5 rewrites).
* Figs. 5.11-5.12: the combined method vs a pure L-system vs DLA -- particles,
  segments, Brownian steps and seconds.
* Crown similarity of the five shape presets to the true tree of a synthetic
  tip capture, and of a crown grown from 40 hull tips of a real laser-scanned
  tree (../shared/data/adtree) to its full point cloud.

    python tools/bench_tree.py [--quick] [--render DIR]
"""
from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import time  # noqa: E402
from functools import partial  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial import ConvexHull, cKDTree  # noqa: E402

from nrusd.eval.crown import compare_crowns, hull_iou, mean_turning_angle, tip_nodes  # noqa: E402
from nrusd.tree.crown import SHAPE_PRESETS, FlowParams, grow_crown, preset_params  # noqa: E402
from nrusd.tree.lsystem import (  # noqa: E402
    LSystemParams,
    grow_combined,
    grow_comparison,
    grow_dla,
    grow_pure_lsystem,
)
from nrusd.tree.pipe import with_pipe_radii  # noqa: E402
from nrusd.tree.procedural import grow_procedural_tree  # noqa: E402

ADTREE = Path(__file__).resolve().parents[2] / "shared" / "data" / "adtree"


def best_of(function, repeats: int) -> float:
    """Smallest wall time of ``repeats`` calls (the least disturbed by the shared machine)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def baseline_seconds(repeats: int) -> float:
    points = np.random.default_rng(0).uniform(size=(100_000, 3))
    return best_of(lambda: cKDTree(points).query(points, k=2), repeats)


def bench_particle_flow(tips: np.ndarray, sizes, repeats: int, baseline: float) -> None:
    print("\nparticle flow (ch. 4): grow_crown + pipe radii, 70 recorded tips, hull bounding")
    print(f"{'tips':>6} {'seconds':>8} {'x baseline':>10} {'nodes':>7} {'steps':>5}")
    seconds = []
    for n in sizes:
        params = FlowParams(n_tips=n)
        crown = grow_crown(tips, params, seed=0)
        elapsed = best_of(lambda: with_pipe_radii(grow_crown(tips, params, seed=0).tree), repeats)
        seconds.append(elapsed)
        print(f"{n:>6} {elapsed:>8.3f} {elapsed / baseline:>10.2f} {crown.tree.n_nodes:>7} {crown.n_steps:>5}")
    slopes = np.diff(np.log(seconds)) / np.diff(np.log(sizes))
    print("time grows as tips^" + " then tips^".join(f"{s:.2f}" for s in slopes))


def bench_lsystem(repeats: int, baseline: float) -> None:
    params = LSystemParams(pure_iterations=5)
    tree = grow_pure_lsystem(params).tree
    elapsed = best_of(lambda: grow_pure_lsystem(params), repeats)
    print(f"\nL-system tree (Fig. 5.1 rules, 5 rewrites): {tree.n_nodes - 1} segments, with radii and leaves "
          f"{elapsed:.3f} s ({elapsed / baseline:.2f} x baseline)")


def bench_comparison(baseline: float, quick: bool) -> None:
    print("\nFigs. 5.11-5.12: the same hemisphere and levels by three methods")
    print(f"{'method':>9} {'particles':>9} {'segments':>8} {'walk steps':>10} {'seconds':>8} {'x baseline':>10} "
          f"{'turn deg':>8}")
    params = LSystemParams(branch_particles=12 if quick else 24, pure_iterations=4)
    start = time.perf_counter()
    results = grow_comparison(params, seed=0)
    total = time.perf_counter() - start
    # time each method alone: grow_comparison runs them in sequence; DLA gets as many particles as it used there
    methods = {"combined": partial(grow_combined, params, seed=0), "lsystem": partial(grow_pure_lsystem, params, seed=0),
               "dla": partial(grow_dla, params, n_particles=results["dla"].n_particles, seed=0)}
    for name, result in results.items():
        elapsed = best_of(methods[name], 1)
        print(f"{name:>9} {result.n_particles:>9} {result.n_segments:>8} {result.n_walk_steps:>10} "
              f"{elapsed:>8.3f} {elapsed / baseline:>10.2f} {mean_turning_angle(result.tree):>8.1f}")
    print(f"(all three: {total:.2f} s; turn = mean angle between consecutive segments, how curved branches run)")


def crown_similarity(seed: int) -> None:
    truth = grow_procedural_tree(seed=seed)
    true_tips = truth.nodes[tip_nodes(truth)]
    print(f"\ncrown similarity to the true tree (procedural sapling seed {seed}, {len(true_tips)} tips recorded, "
          "120 grown tips)")
    print("  tip hull IoU / Chamfer: recorded + extra tips vs true tips; node IoU / Chamfer: all branch nodes")
    print(f"{'preset':>15} {'tip IoU':>7} {'tip Ch m':>8} {'node IoU':>8} {'node Ch m':>9} {'tips':>5} "
          f"{'branch pts':>10} {'depth max/mean':>14}")
    for preset in SHAPE_PRESETS:
        crown = grow_crown(true_tips, preset_params(FlowParams(n_tips=120), preset),
                           wind_direction=np.array([1.0, 0.0, 0.0]), seed=0)
        s = compare_crowns(crown.tree, true_tips, truth)
        print(f"{preset:>15} {s.hull_iou:>7.3f} {s.chamfer:>8.3f} {s.node_hull_iou:>8.3f} {s.node_chamfer:>9.3f} "
              f"{s.grown.n_tips:>5} {s.grown.n_branch_points:>10} "
              f"{s.grown.max_branch_depth:>7}/{s.grown.mean_branch_depth:.1f}")
    r = s.reference
    print(f"{'true tree':>15} {'':>7} {'':>8} {'':>8} {'':>9} {r.n_tips:>5} {r.n_branch_points:>10} "
          f"{r.max_branch_depth:>7}/{r.mean_branch_depth:.1f}")


def rig_similarity(seeds, structures: dict | None = None) -> None:
    """The whole chain on tree-tips rigs: raw capture -> stationary tips -> PCA wind -> particle flow.

    ``structures`` maps a label to a true TreeStructure for the rig (real QSM trees); default procedural saplings.
    """
    from nrusd.capture.rigs import make_scene
    from nrusd.tree.crown import estimate_wind_direction, find_stationary_tips

    cases = [(f"seed {seed}", seed, None) for seed in seeds] + [(label, 0, tree) for label, tree in (structures or {}).items()]
    print(f"{'rig':>14} {'tips found/true':>15} {'rest err mm':>11} {'wind err deg':>12} {'tip IoU':>7} "
          f"{'node IoU':>8} {'node Ch m':>9} {'grown tips':>10} {'true tips':>9} {'depth grown/true':>16}")
    for label, seed, structure in cases:
        scene = make_scene("tree-tips", seed, **({} if structure is None else {"tree": structure}))
        tips = find_stationary_tips(scene.frames)
        rest = np.nanmean(scene.truth.positions[: scene.stationary_frames], axis=0)
        rest_error = 1000 * cKDTree(tips.positions).query(rest)[0].max()
        wind = estimate_wind_direction(scene.frames, tips)
        wind_error = np.degrees(np.arccos(np.clip(wind @ np.asarray(scene.wind.direction), -1, 1)))
        truth_tips = scene.tree.nodes[tip_nodes(scene.tree)]
        crown = grow_crown(tips.positions, FlowParams(n_tips=len(truth_tips)), wind_direction=wind, seed=0)
        s = compare_crowns(crown.tree, truth_tips, scene.tree)
        print(f"{label:>14} {tips.n_tips:>7}/{scene.truth.n_markers:<7} {rest_error:>11.2f} {wind_error:>12.1f} "
              f"{s.hull_iou:>7.3f} {s.node_hull_iou:>8.3f} {s.node_chamfer:>9.3f} {s.grown.n_tips:>10} "
              f"{s.reference.n_tips:>9} {s.grown.max_branch_depth:>8}/{s.reference.max_branch_depth}")


def real_structures() -> dict:
    """QSM trees of ../shared/data (TreeQSM, rTwig) scaled to capture size, where present."""
    from nrusd.tree.qsm import capture_size_tree, read_qsm

    data = ADTREE.parent
    found = {}
    for label, path in (("treeqsm", data / "treeqsm" / "qsm.mat"), ("rtwig", data / "rtwig" / "QSM.csv")):
        if path.is_file():
            found[label] = capture_size_tree(read_qsm(path))
    return found


def adtree_similarity() -> None:
    files = sorted(ADTREE.glob("*.xyz"))
    if not files:
        print("\n(real crowns skipped: ../shared/data/adtree is absent)")
        return
    print("\nreal crowns (AdTree laser scans, Z up -> Y up, scaled to 2.2 m): 40 hull tips recorded, 160 grown")
    print(f"{'tree':>8} {'points':>7} {'hull IoU grown tips vs scan':>27}")
    for path in files:
        cloud = np.loadtxt(path)[:, [0, 2, 1]]
        cloud[:, 2] *= -1  # Z up to Y up, right-handed
        cloud -= [cloud[:, 0].mean(), cloud[:, 1].min(), cloud[:, 2].mean()]
        cloud *= 2.2 / cloud[:, 1].max()
        hull = ConvexHull(cloud[cloud[:, 1] > 0.3 * cloud[:, 1].max()])  # the crown, not the bare stem
        vertices = hull.points[hull.vertices]
        tips = vertices[np.random.default_rng(0).choice(len(vertices), size=min(40, len(vertices)), replace=False)]
        crown = grow_crown(tips, FlowParams(n_tips=160), seed=0)
        grown_tips = crown.tree.nodes[tip_nodes(crown.tree)]
        print(f"{path.stem:>8} {len(cloud):>7} {hull_iou(grown_tips, hull.points[hull.vertices]):>27.3f}")


def render_presets(directory: Path) -> None:
    from nrusd.deliver.preview import render_tree
    from nrusd.tree.leaves import place_leaves

    directory.mkdir(parents=True, exist_ok=True)
    truth = grow_procedural_tree(seed=1)
    tips = truth.nodes[tip_nodes(truth)]
    for preset in SHAPE_PRESETS:
        tree = with_pipe_radii(grow_crown(tips, preset_params(FlowParams(n_tips=150), preset),
                                          wind_direction=np.array([1.0, 0.0, 0.0]), seed=0).tree)
        path = render_tree(tree, directory / f"{preset}.png", instances=(place_leaves(tree, seed=0),), tips=tips,
                           title=preset)
        print(f"rendered {path}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one repeat, smaller comparison")
    parser.add_argument("--render", type=Path, metavar="DIR", help="also render one PNG per shape preset into DIR")
    args = parser.parse_args()
    repeats = 1 if args.quick else 3
    baseline = baseline_seconds(repeats)
    print(f"baseline: cKDTree build + 2-NN query of 100,000 points = {baseline:.3f} s")
    truth = grow_procedural_tree(seed=2)
    tips = truth.nodes[tip_nodes(truth)]
    tips = tips[np.random.default_rng(0).choice(len(tips), size=min(70, len(tips)), replace=False)]
    bench_particle_flow(tips, (500, 2000, 8000), repeats, baseline)
    bench_lsystem(repeats, baseline)
    bench_comparison(baseline, args.quick)
    crown_similarity(seed=1)
    print("\ntree-tips rigs, whole chain from the raw capture (reconstruction preset, as many tips as the true tree)")
    rig_similarity((0,) if args.quick else (0, 1, 2), None if args.quick else real_structures())
    adtree_similarity()
    if args.render:
        render_presets(args.render)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
