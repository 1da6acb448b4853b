"""A small model-based env with a known optimum, for planner tests and examples.

``LinearLatentEnv`` has linear latent dynamics ``z' = z + M a`` (``M`` a fixed
(d, A) matrix) and reward ``-(1/d) ||z' - g||^2``, so a plan's terminal cost is
``(1/d) ||z_0 + M sum_h a_h - g||^2``: any plan whose actions sum to
``M^+ (g - z_0)`` is optimal. ``FastLinearLatentEnv`` also implements
``candidate_costs`` (the fast-path interface of ``JEPAWorldModelEnv``) in
closed form; ``LinearLatentEnv`` only has the generic ``step``.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from pijepa_trl import keys


class _LinearDynamics(nn.Module):
    def __init__(self, matrix: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("matrix", matrix)

    def forward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return latent + action @ self.matrix.T  # (..., d)


class LinearLatentEnv(ModelBasedEnvBase):
    """Linear latent dynamics with a goal; batch size ``[]``, not batch-locked.

    Args:
        latent_dim: d.
        action_shape: action spec shape (an int A, or a tuple such as (2, 2)).
        action_dim: alias of ``action_shape`` for a 1-D spec.
        reward_scale: rewards are multiplied by this (to test numerics).
        seed: seed of the dynamics matrix.
        dtype: float dtype of the specs.
        latent_key, goal_key: where the state and the goal live.

    Example:
        >>> env = LinearLatentEnv(latent_dim=3, action_dim=2)
        >>> td = env.reset(TensorDict({"latent": torch.zeros(3), "goal_latent": torch.ones(3)}, []))
        >>> env.rollout(2, auto_reset=False, tensordict=td)["next", "reward"].shape
        torch.Size([2, 1])
    """

    def __init__(
        self,
        *,
        latent_dim: int = 4,
        action_dim: int | None = None,
        action_shape: int | tuple[int, ...] | None = None,
        reward_scale: float = 1.0,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
        latent_key=keys.LATENT,
        goal_key=keys.GOAL_LATENT,
    ) -> None:
        if action_shape is None:
            action_shape = action_dim if action_dim is not None else 2
        shape = (action_shape,) if isinstance(action_shape, int) else tuple(action_shape)
        g = torch.Generator().manual_seed(seed)
        matrix = torch.randn(latent_dim, math.prod(shape), generator=g, dtype=dtype)
        super().__init__(_LinearDynamics(matrix), batch_size=torch.Size([]))
        self.latent_dim = latent_dim
        self.latent_key = latent_key
        self.goal_key = goal_key
        self.reward_scale = float(reward_scale)
        self.observation_spec = Composite(
            {
                self.latent_key: Unbounded((latent_dim,), dtype=dtype),
                self.goal_key: Unbounded((latent_dim,), dtype=dtype),
            }
        )
        self.state_spec = self.observation_spec.clone()
        self.action_spec = Bounded(-1.0, 1.0, shape, dtype=dtype)
        self.reward_spec = Unbounded((1,), dtype=dtype)

    @property
    def matrix(self) -> torch.Tensor:
        """M (d, A): the latent moves by ``M a`` per step."""
        return self.world_model.matrix

    def optimal_cost(self, state: TensorDictBase) -> torch.Tensor:
        """Lowest terminal cost reachable ignoring action bounds (*B,)."""
        gap = state[self.goal_key] - state[self.latent_key]  # (*B, d)
        proj = self.matrix @ torch.linalg.pinv(self.matrix)  # (d, d)
        resid = gap - gap @ proj.T
        return self.reward_scale * resid.square().mean(-1)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is None or self.latent_key not in tensordict:
            raise ValueError(
                f"LinearLatentEnv.reset: expected a TensorDict with {self.latent_key!r} and "
                f"{self.goal_key!r}; it never invents a random state"
            )
        return tensordict.select(self.latent_key, self.goal_key).clone()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict[self.action_key]
        batch = tensordict.batch_size
        expected = (*batch, *self.action_spec.shape)
        if tuple(action.shape) != expected:
            raise ValueError(
                f"LinearLatentEnv.step: expected action of shape {expected} (*B, *S), "
                f"found {tuple(action.shape)}"
            )
        action = action.reshape(*batch, -1)  # (*B, A)
        latent = self.world_model(tensordict[self.latent_key], action)  # (*B, d)
        goal = tensordict[self.goal_key]
        reward = -self.reward_scale * (latent - goal).square().mean(-1, keepdim=True)
        done = torch.zeros(*batch, 1, dtype=torch.bool, device=latent.device)
        return TensorDict(
            {
                self.latent_key: latent,
                self.goal_key: goal,
                keys.REWARD: reward,
                keys.DONE: done,
                keys.TERMINATED: done.clone(),
            },
            batch,
        )

    def _set_seed(self, seed: int | None) -> None:
        return None


class FastLinearLatentEnv(LinearLatentEnv):
    """:class:`LinearLatentEnv` with the planner fast path ``candidate_costs``."""

    def candidate_costs(self, state: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Fast path: (*B, N) terminal costs of (*B, N, H, *S) candidates, in closed form."""
        batch = state.batch_size
        flat = actions.reshape(*actions.shape[: len(batch) + 2], -1)  # (*B, N, H, A)
        final = state[self.latent_key].unsqueeze(-2) + flat.sum(-2) @ self.matrix.T  # (*B, N, d)
        err = (final - state[self.goal_key].unsqueeze(-2)).square().mean(-1)
        return self.reward_scale * err


class RolloutAdvantage(nn.Module):
    """An "advantage module" for torchrl's ``MPPIPlanner``, which needs one.

    Writes ``"advantage"`` (..., T, 1) = the return from each step on
    (``terminal=False``), or the final step's reward at every step
    (``terminal=True``, the paper's terminal planning cost). No value network:
    torchrl's planner only reads the first step.
    """

    def __init__(self, *, terminal: bool = True, reward_key=("next", keys.REWARD)) -> None:
        super().__init__()
        self.terminal = terminal
        self.reward_key = reward_key

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        reward = td.get(self.reward_key)  # (..., T, 1)
        if self.terminal:
            adv = reward[..., -1:, :].expand_as(reward)
        else:
            adv = reward.flip(-2).cumsum(-2).flip(-2)
        td.set("advantage", adv)
        return td
