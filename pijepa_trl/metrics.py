"""Trajectory errors of the open-loop protocol (docs/architecture.md, "Evaluation").

Predicted and ground-truth poses 1..H are both written in the frame of the
start pose, which is the origin ``(0, 0, 0)`` for both.
"""

from __future__ import annotations

import math

import torch

from pijepa_trl.checks import check_finite, check_last_dim, check_min_ndim
from pijepa_trl.geometry import rotate, wrap_angle

#: Keys of :func:`trajectory_errors`, in table order.
ERROR_KEYS = (
    "ate_xy_rmse",
    "ate_xy_mean",
    "ate_xy_final",
    "ate_hdg_rmse",
    "ate_hdg_mean",
    "ate_hdg_final",
    "rpe_xy_rmse",
    "rpe_xy_mean",
    "rpe_hdg_rmse",
    "rpe_hdg_mean",
)


def _relative_motions(poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """SE(2) motions between consecutive poses, the origin prepended.

    (..., H, 3) -> translations (..., H, 2) in the earlier pose's frame, rotations (..., H).
    """
    origin = poses.new_zeros(*poses.shape[:-2], 1, 3)
    full = torch.cat((origin, poses), dim=-2)  # (..., H+1, 3)
    step = full[..., 1:, :2] - full[..., :-1, :2]
    trans = rotate(step, -full[..., :-1, 2])
    rot = wrap_angle(full[..., 1:, 2] - full[..., :-1, 2])
    return trans, rot


def _rmse_mean(e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.sqrt((e * e).mean(dim=-1)), e.mean(dim=-1)


def trajectory_errors(pred_poses: torch.Tensor, gt_poses: torch.Tensor) -> dict[str, torch.Tensor]:
    """ATE and RPE of predicted poses against ground truth.

    Args:
        pred_poses: (..., H, 3) predicted poses 1..H, start frame.
        gt_poses: (..., H, 3) ground-truth poses 1..H, start frame.

    Returns:
        A dict with the keys of :data:`ERROR_KEYS`, each a tensor over the
        leading dimensions; ``xy`` in metres, ``hdg`` in degrees.

    Example:
        >>> gt = torch.tensor([[1.0, 0, 0], [2.0, 0, 0]])
        >>> pred = torch.tensor([[1.0, 1, 0], [2.0, 1, 0]])  # 1 m to the left
        >>> e = trajectory_errors(pred, gt)
        >>> e["ate_xy_rmse"].item(), e["rpe_xy_mean"].item()
        (1.0, 0.5)
    """
    for name, p in (("pred_poses", pred_poses), ("gt_poses", gt_poses)):
        check_last_dim(p, 3, name, "(..., H, 3) as (x, y, yaw)")
        check_min_ndim(p, 2, name, "(..., H, 3)")
        check_finite(p, name)
    if pred_poses.shape != gt_poses.shape:
        raise ValueError(
            f"pred_poses and gt_poses must have one shape, found {tuple(pred_poses.shape)} "
            f"and {tuple(gt_poses.shape)}"
        )
    deg = 180.0 / math.pi
    ate_xy = torch.linalg.vector_norm(pred_poses[..., :2] - gt_poses[..., :2], dim=-1)  # (..., H)
    ate_hdg = wrap_angle(pred_poses[..., 2] - gt_poses[..., 2]).abs() * deg
    pred_t, pred_r = _relative_motions(pred_poses)
    gt_t, gt_r = _relative_motions(gt_poses)
    # Translation error of inv(rel_gt) @ rel_pred: a rotation keeps the norm.
    rpe_xy = torch.linalg.vector_norm(pred_t - gt_t, dim=-1)
    rpe_hdg = wrap_angle(pred_r - gt_r).abs() * deg

    out: dict[str, torch.Tensor] = {}
    out["ate_xy_rmse"], out["ate_xy_mean"] = _rmse_mean(ate_xy)
    out["ate_xy_final"] = ate_xy[..., -1]
    out["ate_hdg_rmse"], out["ate_hdg_mean"] = _rmse_mean(ate_hdg)
    out["ate_hdg_final"] = ate_hdg[..., -1]
    out["rpe_xy_rmse"], out["rpe_xy_mean"] = _rmse_mean(rpe_xy)
    out["rpe_hdg_rmse"], out["rpe_hdg_mean"] = _rmse_mean(rpe_hdg)
    return {k: out[k] for k in ERROR_KEYS}


def bootstrap_interval(
    values: torch.Tensor,
    *,
    n_resamples: int = 1000,
    confidence: float = 0.95,
    generator: torch.Generator | None = None,
) -> tuple[float, float, float]:
    """Mean of ``values`` (any shape, pooled) and its percentile bootstrap interval."""
    flat = values.detach().reshape(-1).double().cpu()
    if flat.numel() == 0:
        raise ValueError("bootstrap_interval: expected at least one value, found none")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence: expected a value in (0, 1), found {confidence}")
    idx = torch.randint(0, flat.numel(), (n_resamples, flat.numel()), generator=generator)
    means = flat[idx].mean(dim=1)  # (n_resamples,)
    return (float(flat.mean()), *percentile_interval(means, confidence))


def grouped_bootstrap_interval(
    values: torch.Tensor,
    groups: torch.Tensor,
    *,
    n_resamples: int = 1000,
    confidence: float = 0.95,
    generator: torch.Generator | None = None,
) -> tuple[float, float, float]:
    """Mean of ``values`` (N,) and its bootstrap interval, resampling whole ``groups`` (N,).

    For values that are not independent within a group (the paraphrases of one start's
    instruction, say): each resample draws as many groups as there are, with replacement,
    and takes the mean over all the values of the groups drawn.

    Example:
        >>> v, g = torch.tensor([1.0, 1.0, 0.0, 0.0]), torch.tensor([0, 0, 1, 1])
        >>> mean, low, high = grouped_bootstrap_interval(v, g, generator=torch.Generator().manual_seed(0))
        >>> mean, low, high
        (0.5, 0.0, 1.0)
    """
    flat = values.detach().reshape(-1).double().cpu()
    labels = groups.detach().reshape(-1).cpu()
    if flat.numel() == 0 or flat.numel() != labels.numel():
        raise ValueError(
            "grouped_bootstrap_interval: expected as many group labels as values (at least one), "
            f"found {labels.numel()} labels for {flat.numel()} values"
        )
    if not 0 < confidence < 1:
        raise ValueError(f"confidence: expected a value in (0, 1), found {confidence}")
    _, inverse = torch.unique(labels, return_inverse=True)
    count = int(inverse.max()) + 1
    sums = torch.zeros(count, dtype=torch.float64).index_add_(0, inverse, flat)  # (G,)
    sizes = torch.bincount(inverse, minlength=count).double()  # (G,)
    idx = torch.randint(0, count, (n_resamples, count), generator=generator)  # (R, G)
    means = sums[idx].sum(dim=1) / sizes[idx].sum(dim=1)  # (R,)
    return (float(flat.mean()), *percentile_interval(means, confidence))


def percentile_interval(samples: torch.Tensor, confidence: float = 0.95) -> tuple[float, float]:
    """The central ``confidence`` interval of bootstrap ``samples`` (1-D), by percentiles."""
    alpha = (1 - confidence) / 2
    low, high = torch.quantile(samples, torch.tensor([alpha, 1 - alpha], dtype=samples.dtype))
    return float(low), float(high)


def aggregate(
    errors: dict[str, torch.Tensor],
    *,
    n_resamples: int = 1000,
    confidence: float = 0.95,
    generator: torch.Generator | None = None,
) -> dict[str, dict[str, float]]:
    """Mean and bootstrap interval of every error, pooled over all leading dims.

    Returns ``{key: {"mean": m, "low": lo, "high": hi, "n": count}}``.

    Example:
        >>> agg = aggregate({"ate_xy_rmse": torch.ones(10)}, generator=torch.Generator().manual_seed(0))
        >>> agg["ate_xy_rmse"]["mean"], agg["ate_xy_rmse"]["low"], agg["ate_xy_rmse"]["high"]
        (1.0, 1.0, 1.0)
    """
    result = {}
    for key, values in errors.items():
        mean, low, high = bootstrap_interval(
            values, n_resamples=n_resamples, confidence=confidence, generator=generator
        )
        result[key] = {"mean": mean, "low": low, "high": high, "n": int(values.numel())}
    return result
