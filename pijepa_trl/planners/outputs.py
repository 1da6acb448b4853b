"""Writing a plan and its diagnostics under ``("planner", ...)``: one layout for every planner."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from pijepa_trl import keys


def write_plan_outputs(
    td: TensorDictBase,
    *,
    plan: torch.Tensor,
    mean: torch.Tensor,
    std: torch.Tensor,
    action_shape: tuple[int, ...],
    costs: torch.Tensor | None = None,
    cost: torch.Tensor | None = None,
    prior_mean: torch.Tensor | None = None,
    prior_std: torch.Tensor | None = None,
    action_key=None,
) -> TensorDictBase:
    """Set ``keys.PLAN``/``PLAN_MEAN``/``PLAN_STD`` (*B, H, *S) and, when given, the costs.

    Args:
        td: batch ``*B``; written in place and returned.
        plan, mean, std: (*B, H, A) with A = prod(action_shape).
        action_shape: the env's action shape S.
        costs: (*B, J, N) every candidate's cost; cost: (*B,) the plan's cost.
        prior_mean, prior_std: (*B, H, A) the initial distribution.
        action_key: when given, the plan's first action (*B, *S) is written there.
    """
    batch = td.batch_size
    seq_shape = (*batch, plan.shape[-2], *action_shape)  # (*B, H, *S)
    td.set(keys.PLAN, plan.reshape(seq_shape))
    td.set(keys.PLAN_MEAN, mean.reshape(seq_shape))
    td.set(keys.PLAN_STD, std.reshape(seq_shape))
    if costs is not None:
        td.set(keys.PLAN_COSTS, costs)
    if cost is not None:
        td.set(keys.PLAN_COST, cost)
    if prior_mean is not None:
        td.set(keys.PRIOR_MEAN, prior_mean.reshape(seq_shape))
    if prior_std is not None:
        td.set(keys.PRIOR_STD, prior_std.reshape(seq_shape))
    if action_key is not None:
        td.set(action_key, plan.select(-2, 0).reshape(*batch, *action_shape))
    return td
