import pytest
import torch

from pijepa_trl.world_model import FrameCausalPredictor, PredictorConfig
from tests.world_model.conftest import make_predictor


def _seq(B=2, T=6, n=3, d=4, A=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, T, n, d, generator=g), torch.randn(B, T, A, generator=g)


def test_causality_future_frames_never_change_the_past(predictor):
    z, a = _seq()
    out = predictor(z, a)
    z2, a2 = z.clone(), a.clone()
    z2[:, 4:] += 5.0
    a2[:, 4:] -= 2.0
    out2 = predictor(z2, a2)
    torch.testing.assert_close(out[:, :4], out2[:, :4], rtol=0, atol=1e-6)
    assert (out[:, 4:] - out2[:, 4:]).abs().max() > 1e-2


def test_window_limits_what_a_single_layer_sees():
    model = make_predictor(window=2, depth=1)
    z, a = _seq(T=5)
    out = model(z, a)
    z2 = z.clone()
    z2[:, 1] += 3.0  # frame 1 is outside frame 3's window of 2 frames (frames 2, 3)
    out2 = model(z2, a)
    torch.testing.assert_close(out[:, 3:], out2[:, 3:], rtol=0, atol=1e-6)
    assert (out[:, 2] - out2[:, 2]).abs().max() > 1e-2


def test_actions_condition_the_prediction(predictor):
    z, a = _seq()
    base = predictor.predict(z[:, :3], a[:, :3])
    a2 = a[:, :3].clone()
    a2[:, -1] = -a2[:, -1]
    assert (predictor.predict(z[:, :3], a2) - base).abs().max() > 1e-2
    a3 = a[:, :3].clone()
    a3[:, 0] += 1.0  # an earlier frame's action matters too (through attention)
    assert (predictor.predict(z[:, :3], a3) - base).abs().max() > 1e-3


@pytest.mark.parametrize("window", [1, 2, 3])
@pytest.mark.parametrize("context", [1, 2, 4])
def test_kv_cached_rollout_equals_uncached_forward(window, context):
    model = make_predictor(window=window, depth=3)
    H = 5
    z, a = _seq(T=context + H)
    past, future = a[:, : context - 1], a[:, context - 1 : context - 1 + H]
    preds = model.rollout(z[:, :context], future, past_actions=past)  # (B, H, n, d)
    # uncached: the full frame sequence (context + fed-back predictions) through forward()
    frames = torch.cat([z[:, :context], preds[:, :-1]], dim=1)  # (B, context+H-1, n, d)
    acts = torch.cat([past, future], dim=1)
    ref = model(frames, acts)[:, context - 1 :]
    torch.testing.assert_close(preds, ref, rtol=1e-5, atol=1e-5)


def test_teacher_forced_steps_equal_forward(predictor):
    z, a = _seq(T=7)
    ref = predictor(z, a)
    cache = predictor.empty_cache(z.shape[0])
    for t in range(7):
        out, cache = predictor.step(z[:, t], a[:, t], cache)
        torch.testing.assert_close(out, ref[:, t], rtol=1e-5, atol=1e-5)
        assert cache.shape[-2] == min(t + 1, predictor.config.window - 1) * 3


def test_predict_is_first_rollout_step(predictor):
    z, a = _seq(T=3)
    first = predictor.rollout(z, a[:, 2:3], past_actions=a[:, :2])[:, 0]
    torch.testing.assert_close(predictor.predict(z, a), first, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("lead", [(), (2,), (2, 3)])
def test_batch_shapes(predictor, lead):
    z = torch.randn(*lead, 3, 3, 4)
    a = torch.randn(*lead, 3, 4)
    assert predictor.predict(z, a).shape == (*lead, 3, 4)
    assert predictor.rollout(z, torch.randn(*lead, 4, 4), past_actions=a[..., :2, :]).shape == (
        *lead,
        4,
        3,
        4,
    )


def test_untrained_model_copies_the_last_frame():
    model = FrameCausalPredictor(
        config=PredictorConfig(num_tokens=3, token_dim=4, width=8, depth=1, heads=2)
    )
    z, a = _seq(T=3)
    torch.testing.assert_close(model.predict(z, a), z[:, -1])


def test_bad_inputs_raise_clear_errors(predictor):
    z, a = _seq(T=3)
    with pytest.raises(ValueError, match=r"expected shape \(\*B, T, n=3, d=4\)"):
        predictor.predict(torch.randn(2, 3, 5, 4), a)
    with pytest.raises(ValueError, match="A=4"):
        predictor.predict(z, torch.randn(2, 3, 2))
    bad = a.clone()
    bad[0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        predictor.predict(z, bad)
    with pytest.raises(ValueError, match="past_actions"):
        predictor.rollout(z, a)
    with pytest.raises(ValueError, match="same leading batch dims"):
        predictor.predict(z, a[:1])
    with pytest.raises(ValueError, match="latent stats"):
        predictor.set_latent_stats(torch.zeros(3), torch.ones(3))


@pytest.mark.parametrize("window", [1, 2, 3])
def test_banded_teacher_forcing_equals_the_full_mask(window):
    """Training's band-only attention gives the full-mask forward's values and gradients."""
    model = make_predictor(window=window, depth=2)
    with torch.no_grad():
        model.time_bias.normal_()
    z, a = _seq(T=7)
    B, T, n, _ = z.shape
    empty = model._layers(model.empty_cache(B))

    def forward(banded: bool) -> torch.Tensor:
        x = model.in_proj((z - model.latent_mean) / model.latent_std) + model.spatial_pos
        mods = model.modulation(model.action_encoder(a)).view(B, T, -1, x.shape[-1])
        mods = mods + model._scale_offset
        band = model._band_bias(T, z.device, z.dtype)
        full = model._attn_bias(T, 0, z.device, z.dtype)
        for i, block in enumerate(model.blocks):
            mod = mods[:, :, 6 * i : 6 * (i + 1)]
            if banded:
                x, _ = block(x, mod, empty[i], band[i], window)
            else:
                x, _ = block(x, mod, empty[i], full[i])
        return x

    band, full = forward(True), forward(False)
    torch.testing.assert_close(band, full, rtol=1e-5, atol=1e-5)
    (g_band,) = torch.autograd.grad(band.square().sum(), model.time_bias)
    (g_full,) = torch.autograd.grad(full.square().sum(), model.time_bias)
    torch.testing.assert_close(g_band, g_full, rtol=1e-4, atol=1e-4)
    assert g_band.abs().max() > 0
