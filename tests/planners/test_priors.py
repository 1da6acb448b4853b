"""Priors: Gaussian (Default MPPI), policy (PiJEPA), warm start (closed loop)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from pijepa_trl import keys
from pijepa_trl.geometry import poses_to_actions, start_to_local
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.planners import (
    GaussianPrior,
    MPPIConfig,
    PolicyPrior,
    PolicyPriorMPPIPlanner,
    WarmStartPrior,
)
from pijepa_trl.planners.testing import FastLinearLatentEnv
from pijepa_trl.policy import OctoPolicy, OctoPolicyModule
from pijepa_trl.policy.diffusion import DiffusionHeadConfig
from pijepa_trl.policy.model import OctoPolicyConfig
from pijepa_trl.policy.transformer import TransformerConfig
from tests.planners.conftest import make_state

WM_NORM = BoundsNormalizer(
    low=torch.tensor([0.0, -0.3, -0.5, 0.8]), high=torch.tensor([0.4, 0.3, 0.5, 1.0])
)
POLICY_NORM = BoundsNormalizer(
    low=torch.tensor([0.0, -1.0, -0.5, 0.8]), high=torch.tensor([2.0, 1.0, 0.5, 1.0])
)


def arc_chunks(batch, n, h, generator):
    """Start-frame chunks of noisy arcs (*B, n, h, 4): forward 0.2 m/step, turning."""
    turn = 0.2 * torch.rand(*batch, n, 1, generator=generator) - 0.1
    yaw = torch.cumsum(turn.expand(*batch, n, h), -1)
    yaw = torch.cat((torch.zeros(*batch, n, 1), yaw), -1)  # (*B, n, h+1)
    step = torch.stack((0.2 * yaw[..., :-1].cos(), 0.2 * yaw[..., :-1].sin()), -1)
    xy = torch.cat((torch.zeros(*batch, n, 1, 2), torch.cumsum(step, -2)), -2)
    return poses_to_actions(torch.cat((xy, yaw[..., None]), -1), "start")


class FakePolicy(TensorDictModuleBase):
    """Writes N_pi arc chunks, drawn from the generator it is given."""

    in_keys = [keys.LATENT]
    out_keys = [keys.ACTION_CHUNKS]

    def __init__(self, n=4, h=8):
        super().__init__()
        self.n, self.h = n, h
        self.calls = 0

    def forward(self, td, *, generator=None):
        self.calls += 1
        td.set(keys.ACTION_CHUNKS, arc_chunks(td.batch_size, self.n, self.h, generator))
        return td


def policy_td(batch=(), seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({keys.LATENT: torch.randn(*batch, 4, 6, generator=g)}, list(batch))


def test_gaussian_prior_gives_default_mppi_start():
    env = FastLinearLatentEnv(latent_dim=4, action_dim=4)
    out = PolicyPriorMPPIPlanner(
        env, prior=GaussianPrior(), generator=torch.Generator().manual_seed(0)
    )(make_state(env, (2,)))
    assert torch.equal(out[keys.PRIOR_MEAN], torch.zeros(2, 8, 4))
    assert torch.allclose(out[keys.PRIOR_STD], torch.full((2, 8, 4), 0.05))
    with pytest.raises(ValueError, match="std"):
        GaussianPrior(std=0.0)


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
def test_policy_prior_is_transform_then_world_model_normaliser(batch):
    prior = PolicyPrior(FakePolicy(), normalizer=WM_NORM, num_samples=4)
    td = policy_td(batch)
    out = prior(
        td, horizon=8, action_dim=4, dtype=torch.float32, generator=torch.Generator().manual_seed(1)
    )
    chunks = arc_chunks(batch, 4, 8, torch.Generator().manual_seed(1))
    expected = WM_NORM.normalize(start_to_local(chunks)).values  # (*B, 4, 8, 4)
    n_dim = len(batch)
    assert out.mean.shape == (*batch, 8, 4)
    assert torch.allclose(out.mean, expected.mean(n_dim), atol=1e-6)
    assert torch.allclose(out.std, expected.std(n_dim, correction=0), atol=1e-6)
    # NOT the policy's normaliser (the authors' code's defect)
    wrong = POLICY_NORM.normalize(start_to_local(chunks)).values.mean(n_dim)
    assert not torch.allclose(out.mean, wrong, atol=1e-3)
    assert keys.ACTION_CHUNKS not in td.keys(True)  # the caller's td is left alone


def test_policy_prior_uses_the_transform():
    """T matters: turning chunks differ between start and local frame."""
    td = policy_td((2,))
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    with_t = PolicyPrior(FakePolicy(), normalizer=WM_NORM).samples(td, horizon=8, generator=g())
    without = PolicyPrior(FakePolicy(), normalizer=WM_NORM, transform=lambda x: x).samples(
        td, horizon=8, generator=g()
    )
    assert with_t.shape == (2, 4, 8, 4)
    assert torch.allclose(with_t[..., 0, :], without[..., 0, :])  # first step: frames agree
    assert not torch.allclose(with_t[..., 1:, :2], without[..., 1:, :2], atol=1e-4)


def test_policy_prior_checks():
    td = policy_td((2,))
    with pytest.raises(ValueError, match="N_pi = 3"):
        PolicyPrior(FakePolicy(n=4), normalizer=WM_NORM, num_samples=3).samples(td, horizon=8)
    with pytest.raises(ValueError, match="at least H = 8"):
        PolicyPrior(FakePolicy(h=5), normalizer=WM_NORM).samples(td, horizon=8)
    with pytest.raises(ValueError, match="BoundsNormalizer"):
        PolicyPrior(FakePolicy(), normalizer={"low": 0})
    # longer chunks are truncated to the plan
    assert PolicyPrior(FakePolicy(h=10), normalizer=WM_NORM).samples(td, horizon=8).shape == (
        2,
        4,
        8,
        4,
    )


def tiny_octo(num_samples=4):
    cfg = OctoPolicyConfig(
        latent_tokens=4,
        latent_dim=6,
        text_dim=5,
        text_tokens=3,
        horizon=8,
        transformer=TransformerConfig(dim=8, depth=1, heads=2),
        head=DiffusionHeadConfig(hidden_dim=8, num_blocks=1, diffusion_steps=4),
    )
    torch.manual_seed(0)
    return OctoPolicyModule(
        policy=OctoPolicy(config=cfg), normalizer=POLICY_NORM, num_samples=num_samples
    )


@pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
def test_pijepa_with_the_real_policy_module(batch):
    """PolicyPrior drives OctoPolicyModule through the planner's generator: same seed, same plan."""
    env = FastLinearLatentEnv(latent_dim=4, action_dim=4, latent_key="z", goal_key="z_goal")
    state = make_state(env, batch)
    td = state.update(policy_td(batch))
    td.set(keys.INSTRUCTION_TOKENS, torch.zeros(*batch, 3, 5))
    prior = PolicyPrior(tiny_octo(), normalizer=WM_NORM, num_samples=4)
    plans = []
    for _ in range(2):
        planner = PolicyPriorMPPIPlanner(
            env, prior=prior, generator=torch.Generator().manual_seed(5)
        )
        out = planner(td.clone())
        plans.append(out[keys.PLAN])
        assert out[keys.PRIOR_MEAN].shape == (*batch, 8, 4)
        assert ((out[keys.PRIOR_STD] >= 0.01 - 1e-7) & (out[keys.PRIOR_STD] <= 0.05 + 1e-7)).all()
    assert torch.equal(plans[0], plans[1])
    planner = PolicyPriorMPPIPlanner(env, prior=prior, generator=torch.Generator().manual_seed(6))
    assert not torch.equal(planner(td.clone())[keys.PRIOR_MEAN], out[keys.PRIOR_MEAN])


def test_warm_start_shifts_previous_plan():
    plan = torch.arange(8.0)[None, :, None].expand(2, 8, 3) / 10  # (B, H, A)
    td = TensorDict({keys.PLAN: plan}, [2])
    out = WarmStartPrior()(td, horizon=8, action_dim=3, dtype=torch.float32)
    assert torch.allclose(out.mean[:, :7], plan[:, 1:])
    assert torch.allclose(out.mean[:, 7], plan[:, 7])  # "repeat" pad
    assert torch.isinf(out.std).all()  # -> std_max in the planner
    out = WarmStartPrior(pad="fallback", std=0.02)(td, horizon=8, action_dim=3, dtype=torch.float32)
    assert torch.equal(out.mean[:, 7], torch.zeros(2, 3))
    assert torch.allclose(out.std, torch.full_like(out.std, 0.02))
    # no previous plan, or a fresh episode: the fallback prior
    out = WarmStartPrior()(TensorDict({}, [2]), horizon=8, action_dim=3, dtype=torch.float32)
    assert torch.equal(out.mean, torch.zeros(2, 8, 3))
    td.set(keys.IS_INIT, torch.tensor([[True], [False]]))
    out = WarmStartPrior()(td, horizon=8, action_dim=3, dtype=torch.float32)
    assert torch.equal(out.mean[0], torch.zeros(8, 3))
    assert torch.allclose(out.mean[1, :7], plan[1, 1:])
    with pytest.raises(ValueError, match="pad"):
        WarmStartPrior(pad="zeros")


def test_warm_start_in_a_torchrl_rollout():
    """torchrl carries the plan from one step to the next: the prior is the shifted plan."""
    env = FastLinearLatentEnv(latent_dim=4, action_dim=2)
    td = make_state(env, (2,), goal_scale=0.05)
    planner = PolicyPriorMPPIPlanner(
        env, prior=WarmStartPrior(), generator=torch.Generator().manual_seed(0)
    )
    traj = env.rollout(3, planner, auto_reset=False, tensordict=td)
    plans, priors = traj[keys.PLAN], traj[keys.PRIOR_MEAN]  # (B, T, H, A)
    assert torch.equal(priors[:, 0], torch.zeros(2, 8, 2))
    for t in (1, 2):
        assert torch.allclose(priors[:, t, :7], plans[:, t - 1, 1:].clamp(-1, 1))
    assert not math.isnan(float(traj["next", "reward"].sum()))


def test_custom_prior_hook():
    """Any ActionPrior subclass plugs in; its std is clamped to [std_min, std_max]."""

    class Wide(GaussianPrior):
        pass

    env = FastLinearLatentEnv(latent_dim=4, action_dim=2)
    cfg = MPPIConfig(std_min=0.02, std_max=0.3)
    out = PolicyPriorMPPIPlanner(env, prior=Wide(mean=0.5, std=10.0), config=cfg)(make_state(env))
    assert torch.allclose(out[keys.PRIOR_STD], torch.full((8, 2), 0.3))
    assert torch.allclose(out[keys.PRIOR_MEAN], torch.full((8, 2), 0.5))
