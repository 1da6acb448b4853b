"""Per-token rollout errors: what they average to, and where a copying model stands."""

import pytest
import torch
from tensordict import TensorDict

from pijepa_trl.world_model import FrameCausalPredictor, PredictorConfig, rollout_errors
from pijepa_trl.world_model.evaluate import (
    action_use,
    candidate_separation,
    token_errors,
    token_grid,
)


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


def _outcomes(W=40, N=4, n=3, d=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(W, N, n, d, generator=g), torch.randn(W, n, d, generator=g)


def test_candidate_separation_of_exact_and_of_outcome_blind_predictions():
    true, goal = _outcomes()
    exact = candidate_separation(true, true, goal)
    assert exact["terminal_mse"] == 0.0 and exact["unexplained_difference"] == 0.0
    assert exact["pick_agreement"] == 1.0 and exact["rank_correlation"] == pytest.approx(1.0)
    assert exact["difference_power"] == 1.0 and exact["difference_cosine"] == pytest.approx(1.0)
    # one outcome for every candidate (what copying the last frame predicts): no difference
    # is explained, however small the terminal error
    blind = candidate_separation(true.mean(1, keepdim=True).expand_as(true), true, goal)
    assert blind["unexplained_difference"] == pytest.approx(1.0)
    assert blind["difference_power"] == pytest.approx(0.0, abs=1e-20)
    assert blind["difference_cosine"] == pytest.approx(0.0, abs=1e-6)
    assert blind["terminal_mse"] < exact["terminal_mse"] + true.var().item()


def test_candidate_separation_scores_the_differences_not_the_offset():
    true, goal = _outcomes()
    # half of every difference, plus an offset shared by the candidates of a start
    offset = torch.randn(
        true.shape[0], 1, *true.shape[2:], generator=torch.Generator().manual_seed(3)
    )
    shifted = 0.5 * true + offset
    sep = candidate_separation(shifted, true, goal)
    assert sep["unexplained_difference"] == pytest.approx(0.25, abs=1e-9)
    # they point the right way and are a quarter as strong
    assert sep["difference_power"] == pytest.approx(0.25) and sep["difference_cosine"] == (
        pytest.approx(1.0)
    )
    assert sep["terminal_mse"] > 0.5  # the offset makes every latent wrong


def test_candidate_separation_parts_direction_from_size():
    true, goal = _outcomes()
    noise = torch.randn(true.shape, generator=torch.Generator().manual_seed(5))
    # the true differences plus as much independent noise: the cosine about 1 / sqrt(2)
    sep = candidate_separation(true + noise, true, goal)
    assert sep["difference_power"] == pytest.approx(2.0, rel=0.1)
    assert sep["difference_cosine"] == pytest.approx(2**-0.5, abs=0.05)
    # flipped differences: as strong, pointing the other way
    flipped = candidate_separation(-true, true, goal)
    assert flipped["difference_power"] == pytest.approx(1.0)
    assert flipped["difference_cosine"] == pytest.approx(-1.0)
    assert flipped["unexplained_difference"] == pytest.approx(4.0)


def test_candidate_separation_sees_a_reversed_ranking():
    true = torch.arange(4.0).view(1, 4, 1, 1).expand(30, 4, 2, 3).contiguous()
    goal = torch.zeros(30, 2, 3)
    reversed_ = true.flip(1)  # the nearest candidate predicted farthest
    sep = candidate_separation(reversed_, true, goal)
    assert sep["pick_agreement"] == 0.0 and sep["rank_correlation"] == pytest.approx(-1.0)


def test_candidate_separation_refuses_mismatched_shapes():
    true, goal = _outcomes()
    with pytest.raises(ValueError, match="same"):
        candidate_separation(true[:, :3], true, goal)
    with pytest.raises(ValueError, match="goal"):
        candidate_separation(true, true, goal[:, :2])
    with pytest.raises(ValueError, match="at least 2"):
        candidate_separation(true[:, :1], true[:, :1], goal)


def _action_reading_model(seed=0):
    """A predictor whose output depends on its actions (random AdaLN modulation)."""
    torch.manual_seed(seed)
    config = PredictorConfig(
        num_tokens=9, token_dim=4, width=8, depth=1, heads=2, window=2, action_hidden=8
    )
    model = FrameCausalPredictor(config=config).eval()
    with torch.no_grad():
        for p in (*model.modulation.parameters(), *model.out_proj.parameters()):
            p.normal_(0, 0.5)
    return model


def test_action_use_of_a_model_blind_to_its_actions_is_the_same_every_way():
    # the untrained predictor's zero modulation ignores the actions: one error for all three
    config = PredictorConfig(
        num_tokens=9, token_dim=4, width=8, depth=1, heads=2, window=2, action_hidden=8
    )
    use = action_use(
        FrameCausalPredictor(config=config),
        _batch(),
        context=2,
        generator=torch.Generator().manual_seed(0),
    )
    assert use["windows"] == 6 and use["steps"] == [1, 2, 3, 4, 5]
    for name in ("swapped", "mean_action"):
        assert use["ratio_to_copy"][name] == pytest.approx(use["ratio_to_copy"]["true"])


def test_action_use_sees_a_model_that_reads_its_actions():
    model, batch = _action_reading_model(), _batch(B=16, T=6)
    before = batch["action"].clone()
    use = action_use(model, batch, context=2, generator=torch.Generator().manual_seed(0))
    assert torch.equal(batch["action"], before)  # the caller's windows are left as they were
    true, swapped = use["ratio_to_copy"]["true"], use["ratio_to_copy"]["swapped"]
    assert true == pytest.approx(
        (lambda e: (e["model"] / e["copy"]).tolist())(rollout_errors(model, batch, context=2))
    )
    assert all(abs(s - t) > 1e-4 for s, t in zip(swapped, true))
    assert all(abs(m - t) > 1e-4 for m, t in zip(use["ratio_to_copy"]["mean_action"], true))


def test_action_use_swaps_planned_actions_only_and_never_a_window_with_itself():
    batch = _batch(B=5, T=6)
    seen = []

    class Recorder(FrameCausalPredictor):
        def rollout(self, latent_context, actions, *, past_actions=None, bptt=None):
            seen.append((actions.clone(), past_actions.clone()))
            return super().rollout(latent_context, actions, past_actions=past_actions)

    config = PredictorConfig(
        num_tokens=9, token_dim=4, width=8, depth=1, heads=2, window=3, action_hidden=8
    )
    action_use(
        Recorder(config=config), batch, context=3, generator=torch.Generator().manual_seed(1)
    )
    (true, past), (swapped, swapped_past), (mean, mean_past) = seen
    torch.testing.assert_close(past, swapped_past)  # the context's actions are kept
    torch.testing.assert_close(past, mean_past)
    for i in range(5):  # every window's planned actions are another window's
        others = [j for j in range(5) if torch.equal(swapped[i], true[j])]
        assert others and i not in others
    torch.testing.assert_close(mean, true.mean(dim=(0, 1)).expand_as(true))


def test_action_use_needs_two_windows():
    model = _action_reading_model()
    with pytest.raises(ValueError, match="at least 2 windows"):
        action_use(model, _batch(B=1), context=2, generator=torch.Generator())


def test_action_use_reuses_the_callers_true_rollout():
    model, batch = _action_reading_model(), _batch(B=8, T=6)
    gen = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    fresh = action_use(model, batch, context=2, generator=gen())
    given = rollout_errors(model, batch, context=2)
    reused = action_use(model, batch, context=2, generator=gen(), true_errors=given)
    assert reused == fresh
