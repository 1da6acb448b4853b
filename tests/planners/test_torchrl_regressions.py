"""Robust numerics, side by side with torchrl's own planners (torchrl 0.14.1 behaviour).

Each test runs torchrl's planner on the same env and states what it does, then
checks that ours gives a finite, correct plan in the same case. If a torchrl
release fixes one of these, the torchrl assertion fails and the test says so.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from torchrl.modules import CEMPlanner, MPPIPlanner

from pijepa_trl import keys
from pijepa_trl.planners import MPPIConfig, PolicyPriorMPPIPlanner, generic_candidate_costs
from pijepa_trl.planners.testing import LinearLatentEnv, RolloutAdvantage
from tests.planners.conftest import make_state


def torchrl_mppi(env, top_k=4):
    return MPPIPlanner(
        env,
        RolloutAdvantage(terminal=True),
        temperature=0.8,
        planning_horizon=8,
        optim_steps=4,
        num_candidates=32,
        top_k=top_k,
    )


def torchrl_cem(env, top_k=4):
    return CEMPlanner(env, planning_horizon=8, optim_steps=4, num_candidates=32, top_k=top_k)


def ours(env, top_k=4, selection="sample"):
    cfg = MPPIConfig(num_elites=top_k, selection=selection)
    return PolicyPriorMPPIPlanner(env, config=cfg, generator=torch.Generator().manual_seed(0))


def test_cost_scale_1e4_torchrl_mppi_gives_nan_ours_is_finite():
    env = LinearLatentEnv(latent_dim=4, action_dim=2, reward_scale=1e4)
    td = make_state(env, (2,), goal_scale=1.0)
    torch.manual_seed(0)
    theirs = torchrl_mppi(env)(td.clone())["action"]
    assert torch.isnan(theirs).all(), "torchrl's MPPIPlanner no longer overflows: update this test"
    out = ours(env)(td.clone())
    assert torch.isfinite(out[keys.ACTION]).all() and torch.isfinite(out[keys.PLAN_COST]).all()
    # weights concentrate on the best elite instead of overflowing: plan = an elite
    costs = out[keys.PLAN_COSTS][:, -1]
    assert (
        (costs - out[keys.PLAN_COST][:, None]).abs().min(-1).values <= 1e-3 * costs.abs().max()
    ).all()


def test_top_k_1_torchrl_cem_gives_nan_ours_is_finite():
    env = LinearLatentEnv(latent_dim=4, action_dim=2)
    td = make_state(env, (2,))
    torch.manual_seed(0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        theirs = torchrl_cem(env, top_k=1)(td.clone())["action"]
    # torchrl 0.14.1: std over one elite is NaN (with a "degrees of freedom" warning); it does not raise
    assert torch.isnan(theirs).all(), "torchrl's CEMPlanner no longer fails at top_k=1"
    assert any("degrees of freedom" in str(w.message) for w in caught)
    out = ours(env, top_k=1)(td.clone())
    assert torch.isfinite(out[keys.PLAN]).all()
    assert torch.allclose(out[keys.PLAN_STD], torch.full_like(out[keys.PLAN_STD], 0.01))


def test_top_k_1_torchrl_mppi_is_finite_too():
    """torchrl's MPPI survives top_k=1 (one weight): the failure is CEM's, not MPPI's."""
    env = LinearLatentEnv(latent_dim=4, action_dim=2)
    torch.manual_seed(0)
    assert torch.isfinite(torchrl_mppi(env, top_k=1)(make_state(env, (2,)))["action"]).all()


@pytest.mark.parametrize("make_theirs", [torchrl_mppi, torchrl_cem], ids=["mppi", "cem"])
def test_2d_action_spec_torchrl_raises_ours_plans(make_theirs):
    env = LinearLatentEnv(latent_dim=4, action_shape=(2, 2))
    td = make_state(env, (3,), goal_scale=0.02)
    # torchrl 0.14.1 indexes time at dim -2 of the (*B, N, H, 2, 2) candidates, which is an
    # action dim: it feeds the env (*B, N, H, 2)-shaped "actions" (an env that does not check
    # its input then fails with "Precomputed actions sequence is too short" after 2 steps)
    with pytest.raises(
        ValueError, match=r"expected action of shape \(3, 32, 2, 2\).*\(3, 32, 8, 2\)"
    ):
        make_theirs(env)(td.clone())
    out = ours(env, selection="best")(td.clone())
    assert out[keys.ACTION].shape == (3, 2, 2)
    assert out[keys.PLAN].shape == (3, 8, 2, 2)
    assert torch.isfinite(out[keys.PLAN]).all()
    zero = generic_candidate_costs(env, td, torch.zeros(3, 1, 8, 2, 2))[:, 0]
    assert (out[keys.PLAN_COST] <= zero + 1e-6).all()


def test_torchrl_and_ours_agree_on_the_easy_case():
    """Where torchrl works, both planners move towards the goal on the same env."""
    env = LinearLatentEnv(latent_dim=4, action_dim=2)
    td = make_state(env, (4,), goal_scale=0.5)
    direction = torch.linalg.lstsq(
        env.matrix, (td[keys.GOAL_LATENT] - td[keys.LATENT]).T
    ).solution.T
    torch.manual_seed(0)
    theirs = torchrl_mppi(env)(td.clone())["action"]
    mine = ours(env)(td.clone())[keys.ACTION]
    assert ((theirs * direction).sum(-1) > 0).float().mean() >= 0.75
    assert ((mine * direction).sum(-1) > 0).all()
