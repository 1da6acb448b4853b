"""A resumed data-parallel run keeps every rank's own torch RNG stream (dropout, noise)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
from tensordict import TensorDict
from torch import nn

from pijepa_trl.training import CHECKPOINT_NAME, Trainer, TrainerConfig, load_checkpoint
from pijepa_trl.training.interrupt import TrainingInterrupted

if not (dist.is_available() and dist.is_gloo_available()):
    pytest.skip("torch.distributed with the gloo backend is not available", allow_module_level=True)


def _fit(out_dir: Path, stop_after: int | None, signal_on_call: int | None = None) -> None:
    """6 steps of a dropout MLP: its masks come from each rank's global torch RNG.

    ``signal_on_call``: this process sends itself SIGINT while drawing that batch (1-based).
    """
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 16), nn.Dropout(0.5), nn.Tanh(), nn.Linear(16, 2))
    calls = [0]

    def sample(g):
        calls[0] += 1
        if calls[0] == signal_on_call:
            os.kill(os.getpid(), signal.SIGINT)
        x = torch.randn(8, 3, generator=g)
        return TensorDict({"x": x, "y": torch.sin(x @ torch.ones(3, 2))}, [8])

    class Loss(nn.Module):  # owns the model: DDP wraps it under a process group
        def __init__(self):
            super().__init__()
            self.model = model

        def forward(self, td):
            return TensorDict({"loss_mse": ((self.model(td["x"]) - td["y"]) ** 2).mean()}, [])

    loss = Loss()

    config = TrainerConfig(
        steps=6,
        batch_size=8,
        lr=1e-2,
        warmup_steps=1,
        out_dir=str(out_dir),
        progress=False,
        logger="none",
        stop_after=stop_after,
    )
    Trainer(model=model, loss_module=loss, sample_batch=sample, config=config).fit()


def _worker(rank: int, world: int, init_file: str, out: str) -> None:
    os.environ.update(WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank))
    signal.signal(signal.SIGINT, signal.default_int_handler)  # not inherited ignored
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        _fit(Path(out) / "straight", None)
        _fit(Path(out) / "resumed", 4)
        _fit(Path(out) / "resumed", None)
        # Ctrl-C seen by rank 1 alone, in its third step: both ranks stop after that step
        try:
            _fit(Path(out) / "signalled", None, signal_on_call=3 if rank == 1 else None)
        except TrainingInterrupted:
            stopped = load_checkpoint(Path(out) / "signalled" / CHECKPOINT_NAME)["step"]
            Path(out, f"stopped_{rank}").write_text(str(stopped))
        _fit(Path(out) / "signalled", None)
    finally:
        dist.destroy_process_group()


def test_two_rank_resume_matches_uninterrupted_run_with_dropout(tmp_path):
    torch.multiprocessing.spawn(
        _worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True
    )
    straight = load_checkpoint(tmp_path / "straight" / CHECKPOINT_NAME)
    resumed = load_checkpoint(tmp_path / "resumed" / CHECKPOINT_NAME)
    assert straight["step"] == resumed["step"] == 6
    # a signal to one rank stopped both at the step it reached, with its checkpoint
    assert [(tmp_path / f"stopped_{r}").read_text() for r in (0, 1)] == ["3", "3"]
    signalled = load_checkpoint(tmp_path / "signalled" / CHECKPOINT_NAME)
    for k, v in straight["model"].items():
        torch.testing.assert_close(signalled["model"][k], v, atol=0, rtol=0)
    assert len(resumed["rng"]["torch_per_rank"]) == 2
    a, b = resumed["rng"]["torch_per_rank"]
    assert not torch.equal(a, b)  # the ranks' streams differ
    for k, v in straight["model"].items():
        torch.testing.assert_close(resumed["model"][k], v, atol=0, rtol=0)
