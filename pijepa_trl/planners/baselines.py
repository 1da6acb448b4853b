"""The paper's baselines, with the planner's output keys: Octo-WM and Octo (section 4.2).

* :class:`OctoWMBaseline`: draw N_pi policy chunks, map them to the world
  model's normalised local frame (as :class:`PolicyPrior` does), score each
  with one world-model rollout and keep the cheapest: the world model used for
  scoring only, no trajectory optimisation.
* :class:`OctoBaseline`: the policy alone: the mean of the transformed,
  normalised samples, i.e. exactly PiJEPA's mu^0 (so Octo vs PiJEPA isolates
  what MPPI adds). With an ``env`` it also scores that plan, for diagnostics.

Both write ``keys.ACTION`` (the first action) and ``keys.PLAN``,
``keys.PLAN_MEAN``, ``keys.PLAN_STD`` (the samples' mean and population std)
and, when scored, ``keys.PLAN_COSTS`` (*B, 1, N) and ``keys.PLAN_COST``.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from pijepa_trl import keys
from pijepa_trl.planners.outputs import write_plan_outputs
from pijepa_trl.planners.policy_prior import PolicyPrior
from pijepa_trl.planners.scoring import candidate_costs, model_state

_DIAGNOSTICS = [keys.PLAN, keys.PLAN_MEAN, keys.PLAN_STD]
_COSTS = [keys.PLAN_COSTS, keys.PLAN_COST]


def _check_horizon(horizon: int) -> int:
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon: expected a positive int, found {horizon!r}")
    return horizon


def _in_keys(prior: PolicyPrior, env: EnvBase | None) -> list:
    found = list(getattr(prior.policy, "in_keys", []))
    if env is not None:
        found += [k for k in env.observation_spec.keys(True, True) if k not in found]
    return found


class _PolicySampleBaseline(TensorDictModuleBase):
    """What both baselines hold: the policy prior, an optional world-model env, H, the generator."""

    def __init__(
        self,
        *,
        prior: PolicyPrior,
        env: EnvBase | None,
        horizon: int,
        generator: torch.Generator | None,
        generic_cost: str,
        action_key,
    ) -> None:
        super().__init__()
        if not isinstance(prior, PolicyPrior):
            raise ValueError(f"prior: expected a PolicyPrior, found {type(prior).__name__}")
        self.prior = prior
        self.env = env
        self.horizon = _check_horizon(horizon)
        self.generator = generator
        self.generic_cost = generic_cost
        self.action_key = action_key
        self.action_shape = tuple(env.action_spec.shape) if env is not None else None
        self.in_keys = _in_keys(prior, env)


class OctoWMBaseline(_PolicySampleBaseline):
    """Score the N_pi policy samples with the world model; return the cheapest.

    Args:
        env: the world-model env (``candidate_costs`` fast path or generic ``step``).
        prior: the :class:`PolicyPrior` that draws and transforms the samples.
        horizon: H.
        generator: source of all randomness.
        generic_cost: cost on envs without ``candidate_costs`` ("terminal" or "sum").
        action_key: where the first action is written.
    """

    def __init__(
        self,
        env: EnvBase,
        *,
        prior: PolicyPrior,
        horizon: int = 8,
        generator: torch.Generator | None = None,
        generic_cost: str = "terminal",
        action_key=keys.ACTION,
    ) -> None:
        super().__init__(
            prior=prior,
            env=env,
            horizon=horizon,
            generator=generator,
            generic_cost=generic_cost,
            action_key=action_key,
        )
        self.out_keys = [action_key, *_DIAGNOSTICS, *_COSTS]

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        batch = td.batch_size
        samples = self.prior.samples(td, horizon=self.horizon, generator=self.generator)
        samples = samples.to(self.env.action_spec.dtype)  # (*B, N_pi, H, A)
        actions = samples.reshape(*samples.shape[:-1], *self.action_shape)
        costs = candidate_costs(
            self.env, model_state(self.env, td), actions, generic_cost=self.generic_cost
        )
        costs = torch.nan_to_num(costs, nan=math.inf, posinf=math.inf)  # (*B, N_pi)
        best = costs.argmin(-1)  # (*B,)
        gather = best[..., None, None, None].expand(*batch, 1, *samples.shape[-2:])
        plan = samples.gather(-3, gather).squeeze(-3)  # (*B, H, A)
        n_dim = len(batch)
        return write_plan_outputs(
            td,
            plan=plan,
            mean=samples.mean(n_dim),
            std=samples.std(n_dim, correction=0),
            action_shape=self.action_shape,
            costs=costs.unsqueeze(-2),  # (*B, 1, N_pi)
            cost=costs.gather(-1, best[..., None]).squeeze(-1),
            action_key=self.action_key,
        )


class OctoBaseline(_PolicySampleBaseline):
    """The policy alone: the mean of its transformed, normalised samples.

    Args:
        prior: the :class:`PolicyPrior` that draws and transforms the samples.
        horizon: H.
        env: optional world-model env; when given, the plan is scored (diagnostics only).
        generator: source of all randomness.
        generic_cost: cost on envs without ``candidate_costs``.
        action_key: where the first action is written.
    """

    def __init__(
        self,
        *,
        prior: PolicyPrior,
        horizon: int = 8,
        env: EnvBase | None = None,
        generator: torch.Generator | None = None,
        generic_cost: str = "terminal",
        action_key=keys.ACTION,
    ) -> None:
        super().__init__(
            prior=prior,
            env=env,
            horizon=horizon,
            generator=generator,
            generic_cost=generic_cost,
            action_key=action_key,
        )
        self.out_keys = [action_key, *_DIAGNOSTICS, *(_COSTS if env is not None else [])]

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        samples = self.prior.samples(td, horizon=self.horizon, generator=self.generator)
        n_dim = len(td.batch_size)
        mean = samples.mean(n_dim)  # (*B, H, A)
        action_shape = self.action_shape or (mean.shape[-1],)
        costs = cost = None
        if self.env is not None:
            mean = mean.to(self.env.action_spec.dtype)
            actions = mean.unsqueeze(-3).reshape(*mean.shape[:-2], 1, mean.shape[-2], *action_shape)
            costs = candidate_costs(
                self.env, model_state(self.env, td), actions, generic_cost=self.generic_cost
            )
            costs = costs.unsqueeze(-2)  # (*B, 1, 1)
            cost = costs[..., 0, 0]
        return write_plan_outputs(
            td,
            plan=mean,
            mean=mean,
            std=samples.std(n_dim, correction=0),
            action_shape=action_shape,
            costs=costs,
            cost=cost,
            action_key=self.action_key,
        )
