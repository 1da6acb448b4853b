"""Tiny deterministic training run used by the trainer tests (also under torchrun).

Usage: python _tiny_run.py OUT_DIR STEPS [STOP_AFTER]
"""

import sys

import torch
from tensordict import TensorDict
from torch import nn

from pijepa_trl.training import Trainer, TrainerConfig
from pijepa_trl.training.distributed import shutdown_distributed


def build():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 16), nn.Tanh(), nn.Linear(16, 2))
    w_true = torch.tensor([[1.0, -2.0], [0.5, 0.3], [-1.0, 1.0]])

    def sample(g):
        x = torch.randn(8, 3, generator=g)
        return TensorDict({"x": x, "y": torch.sin(x @ w_true)}, [8])

    return model, sample, TinyLoss(model)


class TinyLoss(nn.Module):
    """The loss owns the model: under torchrun the trainer wraps it in DDP."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, td):
        err = (self.model(td["x"]) - td["y"]) ** 2
        return TensorDict({"loss_mse": err.mean(), "max_err": err.max()}, [])


def trainer(out_dir, steps, stop_after=None, wrap_sample=None) -> Trainer:
    """The run's trainer; ``wrap_sample(sample)`` replaces its batch sampler (a test's)."""
    model, sample, loss = build()
    if wrap_sample is not None:
        sample = wrap_sample(sample)
    cfg = TrainerConfig(
        steps=steps,
        batch_size=8,
        lr=1e-2,
        warmup_steps=2,
        grad_clip=0.5,
        out_dir=out_dir,
        progress=False,
        logger="csv",
        log_every=1,
        stop_after=stop_after,
    )
    return Trainer(
        model=model,
        loss_module=loss,
        sample_batch=sample,
        config=cfg,
        evaluate=lambda m: {"w_norm": sum(p.norm() for p in m.parameters())},
        model_config={"hidden": 16},
        checkpoint_extras={"stats": [1.0, 2.0]},
        kind="tiny",
    )


def main(out_dir, steps, stop_after=None):
    return trainer(out_dir, steps, stop_after).fit()


if __name__ == "__main__":
    try:
        main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else None)
    finally:
        # leave the process group as the CLIs do (a rank once ended in std::terminate, SIGABRT,
        # in CI without it; gloo left running at exit is the likely cause)
        shutdown_distributed()
