"""Validation of a world model: latent rollout error per horizon step vs the copy baseline."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.world_model.predictor import FrameCausalPredictor


@torch.no_grad()
def rollout_errors(
    predictor: FrameCausalPredictor,
    batch: TensorDict,
    *,
    context: int,
    chunk: int = 256,
) -> dict[str, torch.Tensor]:
    """Open-loop rollout error of ``predictor`` on windows ``batch`` (B, context + H frames).

    The predictor rolls out H steps from the first ``context`` ground-truth
    frames with the true actions (KV cached, no teacher forcing). Errors are
    mean squared errors per element, averaged over windows, for each step.

    Returns:
        ``{"model": (H,), "copy": (H,)}``: the model's error and the error of
        copying the last context frame, per horizon step.
    """
    z, a = batch[keys.LATENT], batch[keys.ACTION]
    B, T = z.shape[:2]
    H = T - context
    if H < 1:
        raise ValueError(f"batch: expected windows longer than context={context}, found {T} frames")
    model_err = torch.zeros(H, dtype=torch.float64)
    copy_err = torch.zeros(H, dtype=torch.float64)
    for s in range(0, B, chunk):
        zc, ac = z[s : s + chunk], a[s : s + chunk]
        preds = predictor.rollout(
            zc[:, :context], ac[:, context - 1 :], past_actions=ac[:, : context - 1]
        )
        target = zc[:, context:]  # (b, H, n, d)
        model_err += (preds - target).double().pow(2).mean(dim=(2, 3)).sum(0)
        copy_err += (zc[:, context - 1 : context] - target).double().pow(2).mean(dim=(2, 3)).sum(0)
    return {"model": (model_err / B).float(), "copy": (copy_err / B).float()}


def rollout_metrics(errors: dict[str, torch.Tensor]) -> dict[str, float]:
    """Flat scalars for logging: ``rollout_mse_h{k}``, ``copy_mse_h{k}``, finals and their ratio."""
    out = {}
    for k, (m, c) in enumerate(zip(errors["model"].tolist(), errors["copy"].tolist()), start=1):
        out[f"rollout_mse_h{k}"] = m
        out[f"copy_mse_h{k}"] = c
    out["rollout_mse_final"] = float(errors["model"][-1])
    out["copy_mse_final"] = float(errors["copy"][-1])
    out["final_ratio_to_copy"] = out["rollout_mse_final"] / max(out["copy_mse_final"], 1e-12)
    return out
