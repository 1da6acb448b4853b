"""End to end: NavWorld data -> feature cache -> ``train-wm`` under torchrun (2 CPU ranks, gloo).

Checks that the run finishes, that rank 0 alone writes one checkpoint and one
summary, that the checkpoint loads, and that a resumed 2-rank run (resumed with
``--compile``: the compiled loss under DDP) lands where an uninterrupted eager
single-process run does.
"""

from __future__ import annotations

import json
import subprocess

import pytest
import torch

from pijepa_trl.cli import main as cli_main
from pijepa_trl.training import CHECKPOINT_NAME, load_checkpoint
from pijepa_trl.world_model import PredictorConfig, load_world_model
from tests.torchrun import run_torchrun

pytest.importorskip(
    "torch.distributed.run", reason="torchrun (torch.distributed.run) is not importable"
)
if not (torch.distributed.is_available() and torch.distributed.is_gloo_available()):
    pytest.skip("torch.distributed with the gloo backend is not available", allow_module_level=True)

STEPS, STOP = 6, 4
# fmt: off
TRAIN_ARGS = [
    "--width", "16", "--depth", "1", "--heads", "2", "--window", "2", "--action-hidden", "16",
    "--rollout-steps", "2", "--bptt", "1", "--steps", str(STEPS), "--batch-size", "8",
    "--lr", "3e-3", "--warmup-steps", "2", "--log-every", "1", "--ckpt-every", "2",
    "--eval.count", "8", "--eval.horizon", "3", "--threads", "1", "--no-progress",
]
# fmt: on


@pytest.fixture(scope="module")
def navworld_cache(tmp_path_factory):
    """12 NavWorld episodes at 32 px, encoded by the embedded encoder (2x2 tokens of 8)."""
    root = tmp_path_factory.mktemp("wm_torchrun")
    data, cache = root / "data", root / "cache"
    generate = ["navworld", "generate", "--out", str(data), "--episodes", "12"]
    generate += ["--resolution", "32", "--val-fraction", "0.25", "--workers", "1", "--no-progress"]
    assert cli_main(generate) == 0
    encode = ["encode", "--data", str(data), "--out", str(cache), "--no-progress"]
    encode += ["--encoder", "navworld"]
    encode += ["--options", '{"grid": [2, 2], "dim": 8}', "--device", "cpu"]
    assert cli_main(encode) == 0
    return data, cache


def _train_args(data, cache, out, *extra) -> list[str]:
    head = ["train-wm", "--data", str(data), "--features", str(cache), "--out", str(out)]
    return head + TRAIN_ARGS + list(extra)


def _torchrun(args: list[str]) -> subprocess.CompletedProcess:
    return run_torchrun(["-m", "pijepa_trl", *args])


def _summaries(stdout: str) -> list[dict]:
    return [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]


def _files(out):
    return sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())


def test_train_wm_under_torchrun_checkpoints_once_and_resumes(navworld_cache, tmp_path):
    data, cache = navworld_cache
    out = tmp_path / "wm"

    # 1. Two ranks, interrupted (resumably) at step STOP.
    first = _torchrun(_train_args(data, cache, out, "--stop-after", str(STOP)))
    (summary,) = _summaries(first.stdout)  # rank 0 alone prints
    assert summary["step"] == summary["trained_steps"] == STOP
    assert summary["eval"]["rollout_mse_final"] is not None
    files = _files(out)
    assert [f for f in files if f.endswith(".pt")] == [CHECKPOINT_NAME]
    assert not [f for f in files if ".tmp" in f]
    assert "normalizer.json" in files and "config.json" in files
    loss_csv = out / "logs" / "world_model" / "scalars" / "train" / "loss.csv"
    assert len(loss_csv.read_text().splitlines()) == STOP  # one logger, not one per rank
    state = load_checkpoint(out / CHECKPOINT_NAME, expected_kind="world_model")
    assert state["step"] == STOP and len(state["rng"]["torch_per_rank"]) == 2
    assert state["trainer_config"]["stop_after"] == STOP
    predictor = load_world_model(out)
    normalizer, extras = predictor.normalizer, predictor.extras
    n, d = extras["tokens_shape"]
    expected = PredictorConfig(
        num_tokens=n, token_dim=d, width=16, depth=1, heads=2, window=2, action_hidden=16
    )
    load_world_model(out, expected_config=expected)  # the config round-trips
    assert normalizer.action_space == "local" and not predictor.training
    z = torch.zeros(1, 2, n, d)  # (B, w, n, d)
    assert predictor.predict(z, torch.zeros(1, 2, 4)).shape == (1, n, d)
    at_stop = {k: v.clone() for k, v in predictor.state_dict().items()}

    # 2. Resume on two ranks to the end, with the loss compiled (a run setting: the eager
    #    run's checkpoint resumes; DDP wraps the loss module whose arithmetic is compiled).
    second = _torchrun(_train_args(data, cache, out, "--compile"))
    assert "torch.compile failed" not in second.stderr  # the graphs ran, not the fallback
    (summary,) = _summaries(second.stdout)
    assert summary["step"] == STEPS
    assert [f for f in _files(out) if f.endswith(".pt")] == [CHECKPOINT_NAME]
    assert len(loss_csv.read_text().splitlines()) == STEPS
    resumed = load_world_model(out)
    moved = max((resumed.state_dict()[k] - at_stop[k]).abs().max() for k in at_stop)
    assert moved > 0  # the resumed run trained on

    # 3. An uninterrupted single-process eager run over the same global batches ends in the
    #    same place.
    assert cli_main(_train_args(data, cache, tmp_path / "single")) == 0
    single = load_world_model(tmp_path / "single")
    for k, v in single.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[k], v, atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize(
    ("bad", "line"),
    [
        (["--steps", "0"], "pijepa train-wm: error: steps: expected"),  # the config's check
        (["--nope"], "error: unrecognized arguments: --nope"),  # argparse's own
    ],
)
def test_a_refused_argument_is_said_once_not_once_per_rank(navworld_cache, tmp_path, bad, line):
    data, cache = navworld_cache
    res = run_torchrun(
        ["-m", "pijepa_trl", *_train_args(data, cache, tmp_path / "wm"), *bad], check=False
    )
    assert res.returncode != 0
    said = [row for row in res.stderr.splitlines() if "error:" in row and "pijepa" in row]
    assert len(said) == 1 and line in said[0], res.stderr[-3000:]
    assert not (tmp_path / "wm").exists()
