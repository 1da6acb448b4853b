"""Candidate scoring: the fast path and the generic env-step path agree."""

from __future__ import annotations

import pytest
import torch

from pijepa_trl.planners import candidate_costs, generic_candidate_costs, has_fast_path
from pijepa_trl.planners.testing import FastLinearLatentEnv, LinearLatentEnv
from tests.planners.conftest import make_state


@pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
def test_generic_terminal_cost_equals_fast_path(batch):
    slow = LinearLatentEnv(latent_dim=4, action_dim=2)
    fast = FastLinearLatentEnv(latent_dim=4, action_dim=2)
    assert not has_fast_path(slow) and has_fast_path(fast)
    td = make_state(slow, batch)
    actions = torch.rand(*batch, 5, 8, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    expected = fast.candidate_costs(td, actions)
    assert expected.shape == (*batch, 5)
    assert torch.allclose(generic_candidate_costs(slow, td, actions), expected, atol=1e-5)
    assert torch.allclose(candidate_costs(slow, td, actions), expected, atol=1e-5)


def test_generic_sum_cost_is_minus_the_return():
    env = LinearLatentEnv(latent_dim=3, action_dim=2)
    td = make_state(env, (2,))
    actions = torch.full((2, 1, 3, 2), 0.1)
    costs = generic_candidate_costs(env, td, actions, cost="sum")
    z, g = td["latent"], td["goal_latent"]
    expected = 0
    for _ in range(3):
        z = z + actions[:, 0, 0] @ env.matrix.T
        expected = expected + (z - g).square().mean(-1)
    assert torch.allclose(costs[:, 0], expected, atol=1e-5)


def test_generic_cost_stops_at_done():
    class Ends(LinearLatentEnv):
        """Done after the first step: later rewards must not count."""

        def _step(self, td):
            out = super()._step(td)
            out["done"] = torch.ones_like(out["done"])
            out["terminated"] = out["done"].clone()
            return out

    env = Ends(latent_dim=3, action_dim=2)
    td = make_state(env, ())
    actions = torch.rand(4, 5, 2, generator=torch.Generator().manual_seed(0))
    one_step = LinearLatentEnv(latent_dim=3, action_dim=2)
    first = generic_candidate_costs(one_step, td, actions[:, :1])
    assert torch.allclose(generic_candidate_costs(env, td, actions), first, atol=1e-6)
    assert torch.allclose(generic_candidate_costs(env, td, actions, cost="sum"), first, atol=1e-6)


def test_bad_fast_path_shape_is_reported():
    class Wrong(FastLinearLatentEnv):
        def candidate_costs(self, state, actions):
            return super().candidate_costs(state, actions)[..., :1]

    env = Wrong(latent_dim=3, action_dim=2)
    with pytest.raises(ValueError, match=r"expected shape \(2, 5\)"):
        candidate_costs(env, make_state(env, (2,)), torch.zeros(2, 5, 8, 2))


def test_unknown_generic_cost():
    env = LinearLatentEnv(latent_dim=3, action_dim=2)
    with pytest.raises(ValueError, match="cost"):
        generic_candidate_costs(env, make_state(env), torch.zeros(1, 8, 2), cost="max")
