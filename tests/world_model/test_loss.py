import pytest
import torch
from tensordict import TensorDict
from torch._dynamo.testing import CompileCounterWithBackend

from pijepa_trl.world_model import WorldModelLoss, WorldModelLossConfig
from tests.world_model.conftest import make_predictor


def _window(B=4, T=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "latent": torch.randn(B, T, 3, 4, generator=g),
            "action": torch.randn(B, T - 1, 4, generator=g),
        },
        [B],
    )


def test_loss_terms_and_shapes(predictor):
    loss = WorldModelLoss(
        predictor=predictor,
        config=WorldModelLossConfig(context=2, rollout_steps=4, one_step_weight=1.0),
    )
    out = loss(_window())
    assert out["loss_one_step"].ndim == 0 and out["loss_rollout"].ndim == 0
    assert out["rollout_mse"].shape == (4,) and out["copy_mse"].shape == (4,)
    torch.testing.assert_close(out["loss_rollout"], out["rollout_mse"].sum())


def test_short_window_raises_no_silent_fallback(predictor):
    loss = WorldModelLoss(
        predictor=predictor, config=WorldModelLossConfig(context=3, rollout_steps=4)
    )
    with pytest.raises(ValueError, match="too short.*at least 7 frames"):
        loss(_window(T=6))


def test_bad_action_shape_and_nan(predictor):
    loss = WorldModelLoss(
        predictor=predictor, config=WorldModelLossConfig(context=2, rollout_steps=2)
    )
    td = _window(T=5)
    td["action"] = torch.randn(4, 3, 4)
    with pytest.raises(ValueError, match="4 actions taken"):
        loss(td)
    td = _window(T=5)
    td["action"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        loss(td)


@pytest.mark.parametrize(
    "bptt, expect_nonzero",
    [(None, [True, True, True]), (2, [True, False, False]), (1, [False, False, False])],
)
def test_gradients_flow_through_the_unroll_up_to_truncation(predictor, bptt, expect_nonzero):
    loss = WorldModelLoss(
        predictor=predictor, config=WorldModelLossConfig(context=2, rollout_steps=4, bptt=bptt)
    )
    td = _window(T=6)
    preds = loss.rollout_predictions(td["latent"], td["action"])
    target = td["latent"][:, 2:6]
    for k in (1, 2, 3):  # loss of step k (0-based) w.r.t. the first prediction
        lk = (preds[k] - target[:, k]).pow(2).mean()
        (g,) = torch.autograd.grad(lk, preds[0], retain_graph=True, allow_unused=True)
        nonzero = g is not None and g.abs().max() > 0
        assert nonzero == expect_nonzero[k - 1], (bptt, k)


def test_loss_decreases_when_training(predictor):
    torch.manual_seed(0)
    # a learnable toy dynamics: next frame = rotate tokens by the action's first component
    B, T = 16, 6
    z0 = torch.randn(B, 1, 3, 4)
    acts = torch.rand(B, T - 1, 4) * 2 - 1
    frames = [z0[:, 0]]
    for t in range(T - 1):
        frames.append(0.9 * frames[-1] + 0.3 * acts[:, t, :1, None])
    td = TensorDict({"latent": torch.stack(frames, 1), "action": acts}, [B])
    loss = WorldModelLoss(
        predictor=predictor,
        config=WorldModelLossConfig(context=2, rollout_steps=3, bptt=2, one_step_weight=1.0),
    )
    opt = torch.optim.Adam(predictor.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        out = loss(td)
        total = out["loss_one_step"] + out["loss_rollout"]
        first = first if first is not None else total.item()
        opt.zero_grad()
        total.backward()
        opt.step()
    assert total.item() < 0.3 * first


@pytest.mark.parametrize("context, window", [(1, 3), (2, 3), (4, 2)])
def test_rollout_predictions_equal_predictor_rollout(context, window):
    model = make_predictor(window=window, depth=2)
    loss = WorldModelLoss(
        predictor=model, config=WorldModelLossConfig(context=context, rollout_steps=3)
    )
    td = _window(T=context + 3)
    z, a = td["latent"], td["action"]
    preds = torch.stack(loss.rollout_predictions(z, a), dim=1)
    ref = model.rollout(z[:, :context], a[:, context - 1 :], past_actions=a[:, : context - 1])
    torch.testing.assert_close(preds, ref, rtol=1e-5, atol=1e-5)


def test_rollout_loss_alone_is_the_full_losss_rollout_term(predictor):
    """The paper's eq. wm_loss alone (the main job's default) runs the teacher-forced pass
    on the context frames only; its rollout term and gradients must not change."""
    td = _window(T=7)
    full = WorldModelLoss(
        predictor=predictor,
        config=WorldModelLossConfig(context=2, rollout_steps=4, one_step_weight=1.0),
    )
    paper = WorldModelLoss(
        predictor=predictor, config=WorldModelLossConfig(context=2, rollout_steps=4)
    )
    out_full, out_paper = full(td), paper(td)
    assert "loss_one_step" not in out_paper
    torch.testing.assert_close(out_paper["loss_rollout"], out_full["loss_rollout"])
    grads = []
    for out in (out_full, out_paper):
        predictor.zero_grad()
        out["loss_rollout"].backward()
        grads.append([p.grad.clone() for p in predictor.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 0
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)


def _two_steps(config, *, compile, backend="aot_eager"):
    """Terms of the second of two calls (the second reuses the graph) and the summed grads."""
    model = make_predictor(seed=3, depth=1)
    loss = WorldModelLoss(predictor=model, config=config, compile=compile, backend=backend)
    for seed in (0, 1):
        out = loss(_window(T=5, seed=seed))
        (out["loss_one_step"] + out["loss_rollout"]).backward()
    grads = {k: p.grad for k, p in model.named_parameters()}
    terms = {k: out[k].detach() for k in ("loss_one_step", "loss_rollout", "rollout_mse")}
    return loss, terms, grads


def test_compiled_loss_matches_the_eager_one_and_keeps_the_checks():
    """``compile=True``: the same terms and gradients (within float reordering), through
    the compiled graphs (not the fallback); bad input still raises before any graph."""
    config = WorldModelLossConfig(context=2, rollout_steps=3, bptt=2, one_step_weight=1.0)
    _, eager_terms, eager_grads = _two_steps(config, compile=False)
    # aot_eager: dynamo and AOTAutograd as inductor gets them, without its C++ build;
    # counted, so that a frame dynamo skips (it runs eagerly, with no error) fails here
    counter = CompileCounterWithBackend("aot_eager")
    loss, terms, grads = _two_steps(config, compile=True, backend=counter)
    assert loss._terms.compiled
    assert counter.frame_count == 1 and counter.op_count > 50  # one graph, reused
    for k, v in terms.items():
        torch.testing.assert_close(v, eager_terms[k], rtol=1e-5, atol=1e-6)
    for k, g in grads.items():
        torch.testing.assert_close(g, eager_grads[k], rtol=1e-4, atol=1e-6)
    bad = _window(T=5)
    bad["latent"][0, 2, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        loss(bad)
