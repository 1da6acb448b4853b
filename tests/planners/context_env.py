"""A stand-in latent-context model env for closed-loop tests (fast path only)."""

from __future__ import annotations

import torch
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from pijepa_trl import keys
from pijepa_trl.world_model import FrameCausalPredictor, PredictorConfig


class PredictorCostEnv(ModelBasedEnvBase):
    """Scores candidates with a tiny FrameCausalPredictor rollout from the latent context."""

    def __init__(self, *, n=4, d=8, w=3):
        torch.manual_seed(0)
        cfg = PredictorConfig(
            num_tokens=n, token_dim=d, width=8, depth=1, heads=2, window=w, action_hidden=8
        )
        super().__init__(FrameCausalPredictor(config=cfg), batch_size=torch.Size([]))
        self.observation_spec = Composite(
            {
                keys.LATENT_CONTEXT: Unbounded((w, n, d)),
                keys.ACTION_CONTEXT: Unbounded((w, 4)),
                keys.GOAL_LATENT: Unbounded((n, d)),
            }
        )
        self.action_spec = Bounded(-1.0, 1.0, (4,))
        self.reward_spec = Unbounded((1,))
        self.calls = 0

    def candidate_costs(self, state, actions):
        self.calls += 1
        batch = state.batch_size
        num = actions.shape[len(batch)]
        ctx = (
            state[keys.LATENT_CONTEXT]
            .unsqueeze(len(batch))
            .expand(*batch, num, *state[keys.LATENT_CONTEXT].shape[len(batch) :])
        )
        past = (
            state[keys.ACTION_CONTEXT][..., 1:, :].unsqueeze(len(batch)).expand(*batch, num, -1, -1)
        )
        final = self.world_model.rollout(ctx, actions, past_actions=past)[..., -1, :, :]
        goal = state[keys.GOAL_LATENT].unsqueeze(len(batch))
        return (final - goal).square().sum(-1).mean(-1)

    def _reset(self, tensordict=None, **kwargs):
        return tensordict.select(*self.observation_spec.keys()).clone()

    def _step(self, tensordict):
        raise NotImplementedError("fast path only")

    def _set_seed(self, seed):
        return None
