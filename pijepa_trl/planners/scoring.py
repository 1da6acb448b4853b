"""Scoring candidate action sequences with a model-based env.

Two paths, chosen per env:

* Fast path: an env with a ``candidate_costs(state, actions)`` method (such as
  :class:`pijepa_trl.world_model.JEPAWorldModelEnv`) scores all candidates in
  one batched call: ``state`` is the planner's input TensorDict (batch ``*B``)
  and ``actions`` are ``(*B, N, H, *action_shape)``; it returns ``(*B, N)``
  costs (lower is better).
* Generic path: any torchrl :class:`~torchrl.envs.EnvBase` that is not
  batch-locked (typically a :class:`~torchrl.envs.model_based.ModelBasedEnvBase`).
  The input TensorDict is expanded to ``(*B, N)`` and stepped ``H`` times with
  the candidate actions (``env.step`` then ``step_mdp``: no auto-reset), and the cost is minus the reward at the last
  step ("terminal", the paper's eq. plan_cost when the reward is minus the
  latent distance to the goal) or minus the summed rewards ("sum"). A candidate
  that reaches ``done`` before ``H`` is scored at its first ``done`` step: later
  rewards are ignored, as torchrl's planners do.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

from pijepa_trl.planners.config import GENERIC_COSTS


def has_fast_path(env: EnvBase) -> bool:
    """Whether ``env`` scores candidates itself through ``candidate_costs``."""
    return callable(getattr(env, "candidate_costs", None))


def _state_keys(env: EnvBase, td: TensorDictBase) -> list:
    """Keys of ``td`` an env step can read: observations, states and done flags."""
    wanted = set(env.full_observation_spec.keys(True, True))
    wanted |= set(env.full_state_spec.keys(True, True))
    wanted |= set(env.full_done_spec.keys(True, True))
    return [k for k in td.keys(True, True) if k in wanted]


def model_state(env: EnvBase, td: TensorDictBase) -> TensorDictBase:
    """The env state to plan from: ``td`` itself, or ``td`` plus ``env.reset(td)``.

    When ``td`` already holds every key of ``env.state_spec`` it is returned
    unchanged; otherwise (an observation, e.g. ``latent_context``,
    ``action_context`` and ``goal_latent`` without ``JEPAWorldModelEnv``'s KV
    cache) the env is reset from it once and the reset entries are added to a
    shallow copy, so the other keys (latent, instruction) stay for the prior.
    """
    present = set(td.keys(True, True))
    missing = [k for k in env.state_spec.keys(True, True) if k not in present]
    if not missing:
        return td
    state = env.reset(td.copy())
    out = td.copy()
    done_keys = set(env.done_keys)
    for key in state.keys(True, True):
        if key not in done_keys:
            out.set(key, state.get(key))
    return out


def generic_candidate_costs(
    env: EnvBase,
    td: TensorDictBase,
    actions: torch.Tensor,
    *,
    cost: str = "terminal",
) -> torch.Tensor:
    """Score candidates through the env's own ``step``: the generic path.

    Args:
        env: a torchrl env that accepts any batch size (not batch-locked).
        td: the current state, batch ``*B``.
        actions: (*B, N, H, *action_shape) candidate action sequences.
        cost: "terminal" (minus the last reward) or "sum" (minus the return).

    Returns:
        (*B, N) costs, lower is better.
    """
    if cost not in GENERIC_COSTS:
        raise ValueError(f"cost: expected one of {GENERIC_COSTS}, found {cost!r}")
    batch = td.batch_size
    num, horizon = actions.shape[len(batch)], actions.shape[len(batch) + 1]
    state = td.select(*_state_keys(env, td))
    current = state.unsqueeze(-1).expand(*batch, num).clone()  # (*B, N)
    time_dim = len(batch) + 1
    rewards, dones = [], []
    for step in range(horizon):
        current.set(env.action_key, actions.select(time_dim, step))  # (*B, N, *S)
        current = env.step(current)
        nxt = current.get("next")
        rewards.append(nxt.get(env.reward_key).reshape(*batch, num, -1).sum(-1))  # (*B, N)
        done = torch.zeros(*batch, num, dtype=torch.bool, device=rewards[-1].device)
        for key in env.done_keys:
            key = key if isinstance(key, tuple) else (key,)
            if key[-1] == "done":  # "done" covers termination and truncation
                flag = nxt.get(key, None)
                if flag is not None:
                    done |= flag.reshape(*batch, num, -1).any(-1)
        dones.append(done)
        current = step_mdp(
            current,
            keep_other=True,
            reward_keys=env.reward_keys,
            done_keys=env.done_keys,
            action_keys=env.action_keys,
        )
    reward = torch.stack(rewards, dim=-1)  # (*B, N, H)
    done = torch.stack(dones, dim=-1)  # (*B, N, H)
    done[..., -1] = True
    first_done = done.int().argmax(-1)  # (*B, N) first step that ends the episode
    if cost == "terminal":
        return -reward.gather(-1, first_done[..., None]).squeeze(-1)
    steps = torch.arange(horizon, device=reward.device)
    valid = steps <= first_done[..., None]  # (*B, N, H)
    return -(reward * valid).sum(-1)


def candidate_costs(
    env: EnvBase,
    td: TensorDictBase,
    actions: torch.Tensor,
    *,
    generic_cost: str = "terminal",
) -> torch.Tensor:
    """Costs (*B, N) of candidates (*B, N, H, *action_shape): fast path if the env has one.

    The result is checked for shape; NaN and +inf are left for the caller to
    handle (the planner treats them as the worst cost).
    """
    batch = td.batch_size
    expected = actions.shape[: len(batch) + 1]
    if has_fast_path(env):
        costs = env.candidate_costs(td, actions)
    else:
        costs = generic_candidate_costs(env, td, actions, cost=generic_cost)
    if tuple(costs.shape) != tuple(expected):
        raise ValueError(
            f"candidate costs: expected shape {tuple(expected)} (*B, N), found {tuple(costs.shape)}"
        )
    return costs
