"""Smoke test: the planner benchmark runs end to end with tiny models and a tiny budget."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _run(out, *extra):
    return subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "bench_planner.py"),
            *extra,
            "--repeats",
            "1",
            "--warmup",
            "0",
            "--threads",
            "1",
            "--episodes",
            "2",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )


def test_bench_planner_tiny(tmp_path):
    out = tmp_path / "bench.json"
    proc = _run(out, "--tiny")
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(out.read_text())
    assert set(result["ratios"]) == {
        "peak_fraction",
        "vs_torchrl",
        "vs_floor",
        "vs_matmul_floor",
        "kv_speedup",
        "fast_rollout_speedup",
        "batch_speedup",
        "prior_over_mppi",
    }
    assert all(v > 0 for v in result["ratios"].values())
    assert result["setup"]["J"] == 4 and result["setup"]["N"] == 32 and result["setup"]["H"] == 8
    assert result["setup"]["kv_vs_uncached_max_abs_diff"] < 1e-4  # both rollouts agree
    assert "vs_torchrl" in proc.stdout and "peak_fraction" in proc.stdout
    flops = result["flops"]
    assert flops["plan_gflop"] > 0 and flops["gemm_gflops"] > 0 and flops["plan_matmuls"] > 0
    # peak_fraction is the plan's FLOP/s over the GEMM rate, from the same run
    achieved = flops["plan_gflop"] * 1e3 / result["times_ms"]["ours_mppi"]
    assert abs(result["ratios"]["peak_fraction"] - achieved / flops["gemm_gflops"]) < 1e-6
    assert result["setup"]["device_name"]


def test_bench_planner_latents(tmp_path):
    """``--latents NxD`` (the 256x384 DINOv2 ViT-S run on a GPU, here at a tiny NxD)."""
    out = tmp_path / "bench.json"
    proc = _run(out, "--tiny", "--latents", "2x8", "--gemm-size", "64")
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["setup"]["tokens"] == [2, 8]
    assert result["flops"]["gemm_size"] == 64
    assert result["ratios"]["peak_fraction"] > 0


def test_paper_sized_predictor():
    """``--predictor paper``: width 384, depth 6, 16 heads at the latents asked."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_planner
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    args = argparse.Namespace(predictor="paper", context=3, tiny=False)
    cfg = bench_planner.predictor_config(args, 256, 384)
    assert (cfg.num_tokens, cfg.token_dim) == (256, 384)
    assert (cfg.width, cfg.depth, cfg.heads, cfg.mlp_ratio) == (384, 6, 16, 4.0)
    assert bench_planner.parse_latents("256x384") == (256, 384)
    with pytest.raises(argparse.ArgumentTypeError, match="expected NxD"):
        bench_planner.parse_latents("256by384")


def test_bench_planner_compile(tmp_path):
    """``--compile`` times the planner on the compiled rollout beside the eager one
    (here through 2-step graphs)."""
    out = tmp_path / "bench.json"
    proc = _run(out, "--tiny", "--compile", "--compile-steps", "2")
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(out.read_text())
    ratios, times = result["ratios"], result["times_ms"]
    assert {"peak_fraction_compiled", "vs_torchrl_compiled", "compiled_speedup"} <= set(ratios)
    assert abs(ratios["compiled_speedup"] - times["ours_mppi"] / times["ours_mppi_compiled"]) < 1e-6
    assert result["setup"]["compile"] and result["setup"]["first_compiled_plan_s"] > 0
    assert result["setup"]["compile_steps"] == 2
    assert "first compiled plan" in proc.stdout


@pytest.mark.parametrize(
    "steps, message",
    [
        ("0", "error: --compile-steps: expected >= 1, found 0"),
        ("8", "error: --compile-steps: only with --compile"),  # without --compile
        ("1 --threads 0", "error: --threads: expected none or 1 to"),
        ("1 --threads 100000", "error: --threads: expected none or 1 to"),
    ],
)
def test_bad_compile_steps_is_a_one_line_error(steps, message):
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "bench_planner.py"),
            "--compile-steps",
            *steps.split(),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert message in proc.stderr


def test_benchmark_goals_keep_torchrls_weights_in_range():
    """The benchmark's goals cost about ``GOAL_COST`` at the untrained default predictor, so
    torchrl's planner (elite weights exp(lambda * reward), no max subtracted) plans finite
    actions; at a goal drawn independently of the context (cost about 2 d) they underflow."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_planner
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    import torch

    from pijepa_trl import keys
    from pijepa_trl.planners import MPPIConfig

    args = argparse.Namespace(
        device="cpu",
        tiny=False,
        latents=None,
        predictor="default",
        context=3,
        candidate_chunk="auto",
    )
    env, _, _, dims = bench_planner.build(args)
    obs = bench_planner.observation(1, dims, env.predictor.config.window, torch.device("cpu"))
    state = env.reset(obs.select(keys.LATENT_CONTEXT, keys.ACTION_CONTEXT, keys.GOAL_LATENT))
    cost = (state[keys.GOAL_LATENT] - obs[keys.LATENT]).square().sum(-1).mean()
    assert 0.5 * bench_planner.GOAL_COST < cost < 2 * bench_planner.GOAL_COST
    cfg = MPPIConfig()
    # the goal drawn independently of the context, as before: torchrl's weights underflow there
    independent = torch.randn(dims[0], dims[1], generator=torch.Generator().manual_seed(0))
    far = (independent - obs[keys.LATENT][0]).square().sum(-1).mean()
    assert torch.exp(-cfg.temperature * far.float()) < torch.finfo(torch.float32).tiny
    torch.manual_seed(0)
    theirs = bench_planner.torchrl_planner(env, cfg)
    with torch.no_grad():
        for _ in range(3):
            assert torch.isfinite(theirs(state.clone()).get(env.action_key)).all()
