"""Warm start: the previous plan shifted by one step (closed-loop replanning)."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from pijepa_trl import keys
from pijepa_trl.planners.gaussian_prior import GaussianPrior
from pijepa_trl.planners.prior_base import ActionPrior, PriorOutput


class WarmStartPrior(ActionPrior):
    """Start MPPI from the plan of the previous control step, shifted by one.

    The previous plan is read from the planner's own output key ``plan_key``
    (*B, H, *S), which a torchrl rollout carries from one step to the next. The
    step after its end repeats its last action (``pad="repeat"``) or takes the
    fallback prior's mean (``pad="fallback"``). Rows with no previous plan (no
    ``plan_key`` in the td, or ``is_init`` True: the first step of an episode,
    as written by torchrl's ``InitTracker``) use the ``fallback`` prior.

    Args:
        fallback: prior for fresh episodes (zero-mean Gaussian by default).
        std: std of the warm-started distribution (``inf`` = the planner's std_max).
        pad: how to fill the last step, "repeat" or "fallback".
        plan_key: where the previous plan is read.
        init_key: the episode-start flag.

    Example:
        >>> from tensordict import TensorDict
        >>> plan = torch.arange(3.0)[:, None].expand(3, 2)  # (H, A)
        >>> td = TensorDict({keys.PLAN: plan[None]}, [1])
        >>> WarmStartPrior()(td, horizon=3, action_dim=2, dtype=torch.float32).mean[0, :, 0].tolist()
        [1.0, 2.0, 2.0]
    """

    def __init__(
        self,
        *,
        fallback: ActionPrior | None = None,
        std: float = math.inf,
        pad: str = "repeat",
        plan_key=keys.PLAN,
        init_key=keys.IS_INIT,
    ) -> None:
        super().__init__()
        if pad not in ("repeat", "fallback"):
            raise ValueError(f"pad: expected 'repeat' or 'fallback', found {pad!r}")
        if not std > 0:
            raise ValueError(f"std: expected > 0, found {std!r}")
        self.fallback = fallback if fallback is not None else GaussianPrior()
        self.std = float(std)
        self.pad = pad
        self.plan_key = plan_key
        self.init_key = init_key

    def forward(
        self,
        td: TensorDictBase,
        *,
        horizon: int,
        action_dim: int,
        dtype: torch.dtype,
        generator: torch.Generator | None = None,
    ) -> PriorOutput:
        fresh = self.fallback(
            td, horizon=horizon, action_dim=action_dim, dtype=dtype, generator=generator
        )
        previous = td.get(self.plan_key, None)
        if previous is None:
            return fresh
        batch = td.batch_size
        previous = previous.reshape(*batch, -1, action_dim).to(fresh.mean)  # (*B, H_prev, A)
        shifted = previous[..., 1:, :]  # (*B, H_prev - 1, A)
        if shifted.shape[-2] >= horizon:
            mean = shifted[..., :horizon, :]
        else:
            missing = horizon - shifted.shape[-2]
            if self.pad == "repeat":
                tail = previous[..., -1:, :].expand(*batch, missing, action_dim)
            else:
                tail = fresh.mean[..., shifted.shape[-2] :, :]
            mean = torch.cat((shifted, tail), dim=-2)  # (*B, H, A)
        std = torch.full_like(mean, self.std)
        is_init = td.get(self.init_key, None)
        if is_init is not None:
            start = is_init.reshape(*batch, -1).any(-1)[..., None, None]  # (*B, 1, 1)
            mean = torch.where(start, fresh.mean, mean)
            std = torch.where(start, fresh.std, std)
        return PriorOutput(mean=mean, std=std)
