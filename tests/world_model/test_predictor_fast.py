"""The inference rollout (``final_prediction``, ring-buffer KV cache) equals the autograd rollout."""

from __future__ import annotations

from collections import deque

import pytest
import torch

from pijepa_trl.world_model import FrameCausalPredictor, PredictorConfig
from tests.world_model.conftest import make_predictor

N, D, A = 3, 4, 4


def _inputs(B, context, H, seed=2):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(B, context, N, D, generator=g)
    return z, torch.rand(B, context - 1, A, generator=g) * 2 - 1, torch.randn(B, H, A, generator=g)


@pytest.mark.parametrize("window", [1, 2, 3])
@pytest.mark.parametrize("context", [1, 2, 3])
@pytest.mark.parametrize("predict_delta", [True, False])
def test_final_prediction_equals_the_last_step_of_iter_rollout(window, context, predict_delta):
    """Every cache fill (empty, partial, full ring), horizons longer than the window."""
    model = make_predictor(window=window, depth=2, predict_delta=predict_delta).eval()
    context = min(context, window)  # the env keeps w frames: at most w-1 are cached
    z, past, actions = _inputs(B=5, context=context, H=window + 3)
    cache = model.prefill(z, past if context > 1 else None)
    ref = deque(model.iter_rollout(z[:, -1], actions, cache), maxlen=1)[0]
    got = model.final_prediction(z[:, -1], actions, cache)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("window", [1, 3])
def test_plan_step_costs_are_every_step_of_iter_rollout_against_the_goal(window):
    model = make_predictor(window=window, depth=2).eval()
    z, past, actions = _inputs(B=4, context=window, H=window + 2)
    goal = torch.randn(4, N, D, generator=torch.Generator().manual_seed(5))
    cache = model.prefill(z, past if window > 1 else None)
    ref = torch.stack(list(model.iter_rollout(z[:, -1], actions, cache)), dim=1)  # (B, H, N, D)
    got = model.plan_step_costs(z[:, -1], actions, cache, goal)
    assert got.shape == (4, window + 2)
    expected = (ref - goal[:, None]).square().sum(-1).mean(-1)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_final_prediction_with_latent_statistics():
    model = make_predictor(window=3, depth=3).eval()
    model.set_latent_stats(torch.tensor([1.0, -2.0, 0.5, 3.0]), torch.tensor([2.0, 0.5, 1.0, 4.0]))
    z, past, actions = _inputs(B=4, context=3, H=8)
    cache = model.prefill(z, past)
    ref = deque(model.iter_rollout(z[:, -1], actions, cache), maxlen=1)[0]
    torch.testing.assert_close(
        model.final_prediction(z[:, -1], actions, cache), ref, rtol=1e-5, atol=1e-5
    )


def test_final_prediction_needs_no_autograd_and_leaves_inputs_alone():
    model = make_predictor(window=3, depth=2)
    z, past, actions = _inputs(B=2, context=3, H=4)
    cache = model.prefill(z, past).detach()
    before = cache.clone()
    out = model.final_prediction(z[:, -1], actions, cache)
    assert not out.requires_grad
    # the step costs too, though called with grad enabled and weights that require grad
    costs = model.plan_step_costs(z[:, -1], actions, cache, torch.zeros(2, N, D))
    assert torch.is_grad_enabled() and not costs.requires_grad
    torch.testing.assert_close(cache, before, rtol=0, atol=0)


def test_final_prediction_at_the_embedded_default_size():
    """The default PredictorConfig (n=16, d=64, width 64, depth 3, 4 heads, w=3), random weights."""
    torch.manual_seed(0)
    model = FrameCausalPredictor(config=PredictorConfig()).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.05)
    cfg = model.config
    g = torch.Generator().manual_seed(3)
    z = torch.randn(4, cfg.window, cfg.num_tokens, cfg.token_dim, generator=g)
    past = torch.rand(4, cfg.window - 1, A, generator=g) * 2 - 1
    actions = torch.rand(4, 8, A, generator=g) * 2 - 1
    cache = model.prefill(z, past)
    ref = deque(model.iter_rollout(z[:, -1], actions, cache), maxlen=1)[0]
    got = model.final_prediction(z[:, -1], actions, cache)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
