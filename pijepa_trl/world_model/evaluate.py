"""Validation of a world model: latent rollout error per horizon step vs the copy baseline."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.world_model.predictor import FrameCausalPredictor, goal_cost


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
        copying the last context frame, per horizon step; and the same per
        token, ``{"model_tokens": (H, n), "copy_tokens": (H, n)}`` (their mean
        over tokens is the per-step error), for :func:`token_errors`.
    """
    z, a = batch[keys.LATENT], batch[keys.ACTION]
    B, T = z.shape[:2]
    H = T - context
    if H < 1:
        raise ValueError(f"batch: expected windows longer than context={context}, found {T} frames")
    n = z.shape[2]
    model_err = torch.zeros(H, dtype=torch.float64)
    copy_err = torch.zeros(H, dtype=torch.float64)
    model_tok = torch.zeros(H, n, dtype=torch.float64)
    copy_tok = torch.zeros(H, n, dtype=torch.float64)
    device = next(predictor.parameters()).device
    for s in range(0, B, chunk):
        zc, ac = z[s : s + chunk].to(device), a[s : s + chunk].to(device)
        preds = predictor.rollout(
            zc[:, :context], ac[:, context - 1 :], past_actions=ac[:, : context - 1]
        )
        target = zc[:, context:]  # (b, H, n, d)
        model_sq = (preds - target).double().pow(2)
        copy_sq = (zc[:, context - 1 : context] - target).double().pow(2)
        model_err += model_sq.mean(dim=(2, 3)).sum(0).cpu()
        copy_err += copy_sq.mean(dim=(2, 3)).sum(0).cpu()
        model_tok += model_sq.mean(dim=3).sum(0).cpu()
        copy_tok += copy_sq.mean(dim=3).sum(0).cpu()
    return {
        "model": (model_err / B).float(),
        "copy": (copy_err / B).float(),
        "model_tokens": (model_tok / B).float(),
        "copy_tokens": (copy_tok / B).float(),
    }


def ratio_to_copy(errors: dict[str, torch.Tensor]) -> list[float]:
    """Per step, the model's error over copying's, from :func:`rollout_errors`."""
    return (errors["model"] / errors["copy"].clamp_min(1e-12)).tolist()


#: The rollouts :func:`action_use` compares, in its table's order.
ACTION_USE_ROLLOUTS = ("true", "swapped", "mean_action")


@torch.no_grad()
def action_use(
    predictor: FrameCausalPredictor,
    batch: TensorDict,
    *,
    context: int,
    generator: torch.Generator,
    chunk: int = 256,
    true_errors: dict[str, torch.Tensor] | None = None,
) -> dict:
    """Does a world model act on its actions? :func:`rollout_errors` three ways.

    The same windows ``batch`` (B >= 2, context + H frames) are rolled out from the same
    true context with, for the H planned steps, the true actions (``"true"``), the
    planned actions of another window (``"swapped"``: every window gets another's, the
    pairing drawn from ``generator``) and the mean planned action of the batch at every
    step (``"mean_action"``). The actions taken at the context frames stay the true
    ones. A model that ignores its actions is as good with another window's, and no
    planner can steer it; one that reads them errs more with another window's actions
    than with the mean action (no information about where this window goes).
    ``true_errors``: :func:`rollout_errors` of ``batch`` as it is, when the caller has
    them already (then that rollout is not run again).

    Returns:
        ``{"windows": B, "steps": [1..H], "ratio_to_copy": {name: [H floats]}}``: each
        rollout's MSE per step over copying the last context frame.
    """
    actions = batch[keys.ACTION]  # (B, T-1, A): actions[:, t] taken at frame t
    B = actions.shape[0]
    if B < 2:
        raise ValueError(f"batch: expected at least 2 windows to swap actions between, found {B}")
    planned = slice(context - 1, None)
    # another window for each: a random cyclic order, so that no window keeps its own
    order = torch.randperm(B, generator=generator)
    other = torch.empty_like(order)
    other[order] = order.roll(1)
    swapped = actions.clone()
    swapped[:, planned] = actions[other, planned]
    mean = actions.clone()
    mean[:, planned] = actions[:, planned].mean(dim=(0, 1))
    ratios = {}
    for name, acts in zip(ACTION_USE_ROLLOUTS, (actions, swapped, mean)):
        if name == "true" and true_errors is not None:
            errors = true_errors
        else:
            windows = batch.clone(False).set(keys.ACTION, acts)
            errors = rollout_errors(predictor, windows, context=context, chunk=chunk)
        ratios[name] = ratio_to_copy(errors)
    H = len(ratios["true"])
    return {"windows": B, "steps": list(range(1, H + 1)), "ratio_to_copy": ratios}


def token_grid(num_tokens: int) -> tuple[int, int] | None:
    """(rows, cols) of a square token grid, or None: every bundled encoder writes its
    patch tokens row-major on a square grid (4 x 4 NavWorld, 16 x 16 DINOv2 at 224 px).

    Example:
        >>> token_grid(16), token_grid(10)
        ((4, 4), None)
    """
    side = math.isqrt(num_tokens)
    return (side, side) if side * side == num_tokens else None


def token_errors(errors: dict[str, torch.Tensor], step: int | None = None) -> dict:
    """Where in the frame a world model errs: per-token errors of :func:`rollout_errors`
    at one rollout ``step`` (1-based; None: the last), as plain lists for ``summary.json``.

    Returns ``{"step", "grid", "rollout_mse", "copy_mse", "ratio_to_copy"}``: the
    grid is :func:`token_grid`'s (None when the tokens do not form a square), the
    three lists hold one value per token in the encoder's order.

    Example:
        >>> e = {"model_tokens": torch.tensor([[1.0, 2.0], [2.0, 2.0]]),
        ...      "copy_tokens": torch.tensor([[2.0, 2.0], [4.0, 8.0]])}
        >>> token_errors(e)["ratio_to_copy"]
        [0.5, 0.25]
    """
    model, copy = errors["model_tokens"], errors["copy_tokens"]  # (H, n)
    H, n = model.shape
    h = H if step is None else int(step)
    if not 1 <= h <= H:
        raise ValueError(f"step: expected 1..{H} (the rollout's steps), found {step}")
    m, c = model[h - 1].double(), copy[h - 1].double()
    grid = token_grid(n)
    return {
        "step": h,
        "grid": list(grid) if grid is not None else None,
        "rollout_mse": m.tolist(),
        "copy_mse": c.tolist(),
        "ratio_to_copy": (m / c.clamp_min(1e-12)).tolist(),
    }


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


def candidate_separation(
    predicted: torch.Tensor, true: torch.Tensor, goal: torch.Tensor
) -> dict[str, float]:
    """Does a world model separate one start's candidates as their true outcomes do?

    A planner only compares candidates of the same start, so what it needs from
    the model is the *differences* between their final latents, not the latents
    themselves: a model can err little on every latent and still predict the
    same outcome for every candidate.

    Args:
        predicted: (W, N, n, d) the model's final latents of N candidates of each of W starts.
        true: (W, N, n, d) their true final latents (e.g. the frames rendered at their end
            poses, encoded).
        goal: (W, n, d) each start's goal latent.

    Returns:
        ``terminal_mse``: mean squared error of the final latents;
        ``unexplained_difference``: over every pair of candidates of one start, the mean
        squared error of the predicted difference over the mean square of the true
        difference (0: the differences are exact; 1: no better than predicting one outcome
        for all);
        ``difference_power``: mean square of the predicted differences over that of the
        true ones (below 1: the model predicts them smaller, as a model unsure of them
        does under a squared loss);
        ``difference_cosine``: cosine between the predicted and the true differences, all
        pairs pooled (how well they point the right way; scaling the predicted differences
        at best leaves ``1 - difference_cosine**2`` unexplained);
        ``pick_agreement``: share of starts where the lowest predicted goal cost (eq.
        plan_cost) picks the candidate of lowest true cost (1 / N by chance);
        ``rank_correlation``: Spearman correlation of predicted against true costs among
        each start's candidates, averaged over starts.

    Example:
        >>> true = torch.randn(5, 4, 3, 2, generator=torch.Generator().manual_seed(0))
        >>> goal = torch.zeros(5, 3, 2)
        >>> exact = candidate_separation(true, true, goal)
        >>> exact["unexplained_difference"], exact["pick_agreement"], exact["rank_correlation"]
        (0.0, 1.0, 1.0)
        >>> same = candidate_separation(true.mean(1, keepdim=True).expand_as(true), true, goal)
        >>> round(same["unexplained_difference"], 6)
        1.0
    """
    if predicted.shape != true.shape or predicted.dim() != 4:
        raise ValueError(
            f"predicted, true: expected the same (W, N, n, d) shape, found "
            f"{tuple(predicted.shape)} and {tuple(true.shape)}"
        )
    W, N = true.shape[:2]
    if goal.shape != (W, *true.shape[2:]):
        raise ValueError(f"goal: expected {(W, *true.shape[2:])}, found {tuple(goal.shape)}")
    if N < 2:
        raise ValueError(f"expected at least 2 candidates per start, found {N}")
    predicted, true, goal = predicted.double(), true.double(), goal.double()
    i, j = torch.triu_indices(N, N, 1)  # every pair once
    d_pred = predicted[:, i] - predicted[:, j]  # (W, P, n, d)
    d_true = true[:, i] - true[:, j]
    true_power = d_true.pow(2).mean().clamp_min(1e-30)
    unexplained = (d_pred - d_true).pow(2).mean() / true_power
    pred_power = d_pred.pow(2).mean()
    cosine = (d_pred * d_true).mean() / (pred_power * true_power).sqrt().clamp_min(1e-30)
    cost_pred = goal_cost(predicted, goal[:, None])  # (W, N)
    cost_true = goal_cost(true, goal[:, None])
    # Spearman per start, all starts at once (pose_metric.spearman is 1-D numpy, and
    # importing it here would close a circle: it imports this package's goal_cost)
    ranks_pred = cost_pred.argsort(-1).argsort(-1).double()
    ranks_true = cost_true.argsort(-1).argsort(-1).double()
    ranks_pred -= ranks_pred.mean(-1, keepdim=True)
    ranks_true -= ranks_true.mean(-1, keepdim=True)
    rho = (ranks_pred * ranks_true).sum(-1) / (
        ranks_pred.pow(2).sum(-1) * ranks_true.pow(2).sum(-1)
    ).sqrt()
    return {
        "terminal_mse": float((predicted - true).pow(2).mean()),
        "unexplained_difference": float(unexplained),
        "difference_power": float(pred_power / true_power),
        "difference_cosine": float(cosine),
        "pick_agreement": float((cost_pred.argmin(-1) == cost_true.argmin(-1)).double().mean()),
        "rank_correlation": float(rho.mean()),
    }
