"""The README's main job: `nrusd demo` runs the whole pipeline on the embedded assets and checks every layer."""
from nrusd.cli.demo import demo_steps


def test_demo_runs_every_step_and_every_layer_passes_check(run_cli, tmp_path):
    out = tmp_path / "demo"
    code, stdout, stderr = run_cli("demo", "-o", out)
    assert code == 0, stderr[-2000:]
    steps = demo_steps(out)
    for index, (title, _) in enumerate(steps, start=1):
        assert f"[{index}/{len(steps) + 1}] {title}" in stdout
    assert "pass nrusd check" in stdout
    for name in ("ropes.usd", "drop_rope.usd", "skeleton.usd", "tree.usd", "tree_lsystem.usd", "wind.usd",
                 "tree_animated.usd", "demo_asset.usdz", "ropes_game.usdc", "ropes.png", "tree.png", "wind.png", "tree_animated.png"):
        assert (out / name).is_file(), name
    assert "labeling accuracy" in stdout  # the eval step scored the reconstruction against the truth


def test_demo_lists_its_commands(run_cli, tmp_path):
    code, stdout, _ = run_cli("demo", "-o", tmp_path / "x", "--list")
    assert code == 0 and stdout.count("nrusd ") == len(demo_steps(tmp_path / "x"))
    assert not (tmp_path / "x").exists()
