"""Per-token rollout errors: what they average to, and where a copying model stands."""

import pytest
import torch
from tensordict import TensorDict

from pijepa_trl.world_model import FrameCausalPredictor, PredictorConfig, rollout_errors
from pijepa_trl.world_model.evaluate import token_errors, token_grid


def _batch(B=6, T=7, n=9, d=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "latent": torch.randn(B, T, n, d, generator=g),
            "action": torch.randn(B, T - 1, 4, generator=g),
        },
        [B],
    )


def test_an_untrained_delta_model_is_the_copy_baseline_token_by_token():
    # predict_delta with adaLN-Zero: the untrained predictor outputs the last frame unchanged
    config = PredictorConfig(
        num_tokens=9, token_dim=4, width=8, depth=1, heads=2, window=2, action_hidden=8
    )
    errors = rollout_errors(FrameCausalPredictor(config=config), _batch(), context=2)
    torch.testing.assert_close(errors["model_tokens"], errors["copy_tokens"])
    tokens = token_errors(errors)
    assert tokens["step"] == 5 and tokens["grid"] == [3, 3]
    assert tokens["ratio_to_copy"] == pytest.approx([1.0] * 9)


def test_token_errors_average_to_the_step_errors_in_chunks():
    torch.manual_seed(0)
    config = PredictorConfig(
        num_tokens=6, token_dim=4, width=8, depth=2, heads=2, window=2, action_hidden=8
    )
    model = FrameCausalPredictor(config=config)
    for p in model.parameters():  # leave adaLN-Zero's copy so the model errs on its own
        torch.nn.init.normal_(p, std=0.3)
    batch = _batch(n=6)
    whole = rollout_errors(model, batch, context=2)
    chunked = rollout_errors(model, batch, context=2, chunk=4)  # 4 + 2 windows
    for key in whole:
        torch.testing.assert_close(chunked[key], whole[key])
    torch.testing.assert_close(whole["model_tokens"].mean(-1), whole["model"])
    assert not torch.allclose(whole["model_tokens"], whole["copy_tokens"])
    tokens = token_errors(whole, step=3)
    assert tokens["grid"] is None  # 6 tokens: no square grid
    expected = (whole["model_tokens"][2] / whole["copy_tokens"][2]).tolist()
    assert tokens["ratio_to_copy"] == pytest.approx(expected)


@pytest.mark.parametrize("step", [0, 6])
def test_a_step_outside_the_rollout_is_refused(step):
    errors = {"model_tokens": torch.ones(5, 4), "copy_tokens": torch.ones(5, 4)}
    with pytest.raises(ValueError, match=r"step: expected 1\.\.5"):
        token_errors(errors, step=step)


def test_token_grid_is_the_square_one_or_none():
    assert [token_grid(n) for n in (1, 4, 16, 256, 12)] == [(1, 1), (2, 2), (4, 4), (16, 16), None]
