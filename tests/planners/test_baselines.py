"""Octo-WM and Octo baselines: same output keys as the planner."""

from __future__ import annotations

import pytest
import torch

from pijepa_trl import keys
from pijepa_trl.planners import OctoBaseline, OctoWMBaseline, PolicyPrior, PolicyPriorMPPIPlanner
from pijepa_trl.planners.testing import FastLinearLatentEnv, LinearLatentEnv
from tests.planners.conftest import make_state
from tests.planners.test_priors import WM_NORM, FakePolicy, policy_td


def env_and_td(batch, fast=True):
    cls = FastLinearLatentEnv if fast else LinearLatentEnv
    env = cls(latent_dim=4, action_dim=4, latent_key="z", goal_key="z_goal")
    return env, make_state(env, batch).update(policy_td(batch))


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
@pytest.mark.parametrize("fast", [True, False])
def test_octo_wm_takes_the_cheapest_policy_sample(batch, fast):
    env, td = env_and_td(batch, fast)
    prior = PolicyPrior(FakePolicy(), normalizer=WM_NORM)
    out = OctoWMBaseline(env, prior=prior, generator=torch.Generator().manual_seed(0))(td.clone())
    samples = prior.samples(td, horizon=8, generator=torch.Generator().manual_seed(0))
    costs = FastLinearLatentEnv(latent_dim=4, action_dim=4, latent_key="z", goal_key="z_goal")
    costs = costs.candidate_costs(td, samples)  # (*B, 4)
    assert out[keys.PLAN_COSTS].shape == (*batch, 1, 4)
    assert torch.allclose(out[keys.PLAN_COSTS][..., 0, :], costs, atol=1e-5)
    best = costs.argmin(-1)
    expected = samples.gather(-3, best[..., None, None, None].expand(*batch, 1, 8, 4)).squeeze(-3)
    assert torch.allclose(out[keys.PLAN], expected)
    assert torch.allclose(out[keys.PLAN_COST], costs.min(-1).values, atol=1e-5)
    assert torch.equal(out[keys.ACTION], out[keys.PLAN][..., 0, :])
    assert out[keys.PLAN_MEAN].shape == out[keys.PLAN_STD].shape == (*batch, 8, 4)


@pytest.mark.parametrize("batch", [(), (3,)])
def test_octo_is_pijepa_mu0(batch):
    env, td = env_and_td(batch)
    prior = PolicyPrior(FakePolicy(), normalizer=WM_NORM)
    octo = OctoBaseline(prior=prior, generator=torch.Generator().manual_seed(2))(td.clone())
    assert keys.PLAN_COST not in octo.keys(True)  # no env: not scored
    pij = PolicyPriorMPPIPlanner(env, prior=prior, generator=torch.Generator().manual_seed(2))(
        td.clone()
    )
    assert torch.allclose(octo[keys.PLAN], pij[keys.PRIOR_MEAN])
    assert torch.equal(octo[keys.ACTION], octo[keys.PLAN][..., 0, :])
    scored = OctoBaseline(prior=prior, env=env, generator=torch.Generator().manual_seed(2))(
        td.clone()
    )
    expected = env.candidate_costs(td, octo[keys.PLAN].unsqueeze(-3))[..., 0]
    assert torch.allclose(scored[keys.PLAN_COST], expected, atol=1e-6)
    assert scored[keys.PLAN_COSTS].shape == (*batch, 1, 1)


def test_pijepa_beats_octo_wm_and_octo_on_the_linear_env():
    """With the same prior, MPPI's plan costs no more than the best policy sample, on average."""
    env, td = env_and_td((16,))
    prior = PolicyPrior(FakePolicy(), normalizer=WM_NORM)

    def run(module):
        return module(td.clone())[keys.PLAN_COST].mean()

    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    octo = OctoBaseline(prior=prior, env=env, generator=g())
    octo_wm = OctoWMBaseline(env, prior=prior, generator=g())
    pij = PolicyPriorMPPIPlanner(env, prior=prior, generator=g())
    assert run(pij) <= run(octo_wm) <= run(octo) + 1e-6


def test_baselines_need_a_policy_prior():
    env, _ = env_and_td(())
    with pytest.raises(ValueError, match="PolicyPrior"):
        OctoWMBaseline(env, prior=None)
    with pytest.raises(ValueError, match="horizon"):
        OctoBaseline(prior=PolicyPrior(FakePolicy(), normalizer=WM_NORM), horizon=0)
