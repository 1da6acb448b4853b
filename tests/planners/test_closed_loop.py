"""ClosedLoopPlanner on NavWorldEnv: a torchrl rollout with encoding, context and replanning."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import step_mdp

from pijepa_trl import keys
from pijepa_trl.encoders import load_encoder
from pijepa_trl.navworld import NavWorldEnv, NavWorldEnvConfig, expert_action_normalizer
from pijepa_trl.planners import MPPIConfig, PolicyPriorMPPIPlanner, WarmStartPrior
from pijepa_trl.planners.closed_loop import ClosedLoopPlanner
from pijepa_trl.world_model import FrameCausalPredictor, JEPAWorldModelEnv, PredictorConfig


class CountingEnv(JEPAWorldModelEnv):
    calls = 0

    def candidate_costs(self, state, actions):
        self.calls += 1
        return super().candidate_costs(state, actions)


@pytest.fixture(scope="module")
def normalizer():
    return expert_action_normalizer(episodes=12)


def make(normalizer, batch=2, prior=None):
    nav = NavWorldEnv(
        normalizer=normalizer,
        batch_size=batch,
        config=NavWorldEnvConfig(resolution=32, world_pool=2, max_steps=4),
    )
    torch.manual_seed(0)
    cfg = PredictorConfig(
        num_tokens=4, token_dim=8, width=8, depth=1, heads=2, window=3, action_hidden=8
    )
    model_env = CountingEnv(predictor=FrameCausalPredictor(config=cfg))
    planner = PolicyPriorMPPIPlanner(
        model_env,
        prior=prior,
        config=MPPIConfig(iterations=2, num_samples=8, num_elites=2),
        generator=torch.Generator().manual_seed(0),
    )
    encoder = load_encoder("navworld", grid=(2, 2), dim=8)
    loop = ClosedLoopPlanner(planner=planner, encoder=encoder, normalizer=normalizer, context=3)
    return nav, model_env, loop


def test_rollout_on_navworld(normalizer):
    nav, model_env, loop = make(normalizer, prior=WarmStartPrior())
    traj = nav.rollout(3, loop)
    assert traj.batch_size == (2, 3)
    assert traj[keys.ACTION].shape == (2, 3, 4)
    assert traj[keys.LATENT_CONTEXT].shape == (2, 3, 3, 4, 8)
    assert model_env.calls == 3 * 2  # one batched call per iteration per step
    assert keys.IS_INIT not in traj  # the planner's flag does not leak into the env's td
    assert torch.equal(traj[keys.PRIOR_MEAN][:, 0], torch.zeros(2, 8, 4))  # fresh start
    ctx, act, lat = traj[keys.LATENT_CONTEXT], traj[keys.ACTION_CONTEXT], traj[keys.LATENT]
    # first step: the first frame repeated, rest actions; then a sliding window
    assert torch.equal(ctx[:, 0], lat[:, 0, None].expand_as(ctx[:, 0]))
    rest = normalizer.normalize(torch.tensor([0.0, 0.0, 0.0, 1.0])).values
    assert torch.allclose(act[:, 0], rest.expand(2, 3, 4))
    assert torch.equal(ctx[:, 1, -1], lat[:, 1]) and torch.equal(ctx[:, 1, -2], lat[:, 0])
    assert torch.allclose(act[:, 1, -1], traj[keys.ACTION][:, 0])
    assert torch.allclose(act[:, 2, -1], traj[keys.ACTION][:, 1])
    # warm start: the prior at step t is the plan of step t-1 shifted
    assert torch.allclose(traj[keys.PRIOR_MEAN][:, 2, :7], traj[keys.PLAN][:, 1, 1:])
    # the goal is encoded once and kept
    assert torch.equal(traj[keys.GOAL_LATENT][:, 0], traj[keys.GOAL_LATENT][:, 2])


def test_episode_restart_resets_the_context(normalizer):
    """After a reset (step_count 0) the context starts again from the new frame."""
    nav, _, loop = make(normalizer, batch=1)
    td = nav.reset()
    for _ in range(2):
        td = loop(td)
        td = step_mdp(nav.step(td))
    before = td[keys.LATENT_CONTEXT].clone()
    td.update(nav.reset())  # new episode; our carried keys are stale
    td = loop(td)
    assert torch.equal(td[keys.LATENT_CONTEXT], td[keys.LATENT][:, None].expand_as(before))
