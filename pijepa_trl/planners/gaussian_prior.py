"""Zero-mean Gaussian prior: the paper's Default MPPI (mu^0 = 0, sigma^0 = sigma_max)."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from pijepa_trl.planners.prior_base import ActionPrior, PriorOutput


class GaussianPrior(ActionPrior):
    """A fixed Gaussian ``N(mean, std^2)`` on every action of the plan.

    Args:
        mean: the mean of every action component (normalised units).
        std: the std; the default ``inf`` is clamped by the planner to its
            ``std_max``, which is the paper's Default MPPI (sigma^0 = sigma_max).

    Example:
        >>> from tensordict import TensorDict
        >>> out = GaussianPrior()(TensorDict({}, [2]), horizon=3, action_dim=4, dtype=torch.float32)
        >>> tuple(out.mean.shape), float(out.mean.abs().sum()), bool(out.std.isinf().all())
        ((2, 3, 4), 0.0, True)
    """

    def __init__(self, *, mean: float = 0.0, std: float = math.inf) -> None:
        super().__init__()
        if not math.isfinite(mean):
            raise ValueError(f"mean: expected a finite float, found {mean!r}")
        if not std > 0:
            raise ValueError(f"std: expected > 0 (inf = the planner's std_max), found {std!r}")
        self.mean = float(mean)
        self.std = float(std)

    def forward(
        self,
        td: TensorDictBase,
        *,
        horizon: int,
        action_dim: int,
        dtype: torch.dtype,
        generator: torch.Generator | None = None,
    ) -> PriorOutput:
        shape = (*td.batch_size, horizon, action_dim)
        mean = torch.full(shape, self.mean, dtype=dtype, device=td.device)
        std = torch.full(shape, self.std, dtype=dtype, device=td.device)
        return PriorOutput(mean=mean, std=std)

    def extra_repr(self) -> str:
        return f"mean={self.mean}, std={self.std}"
