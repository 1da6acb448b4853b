import pytest
import torch

from pijepa_trl.policy.diffusion import (
    DiffusionActionHead,
    DiffusionHeadConfig,
    cosine_beta_schedule,
)


def _head(steps=6):
    torch.manual_seed(0)
    return DiffusionActionHead(
        config=DiffusionHeadConfig(hidden_dim=16, num_blocks=2, diffusion_steps=steps, time_dim=8),
        cond_dim=8,
        horizon=3,
        action_dim=4,
    ).eval()


def test_cosine_schedule_properties():
    betas = cosine_beta_schedule(20)
    abar = torch.cumprod(1 - betas, 0)
    assert betas.shape == (20,)
    assert (betas > 0).all() and (betas <= 0.999).all()
    assert (abar[1:] < abar[:-1]).all()
    assert abar[0] > 0.99 and abar[-1] < 1e-3


@pytest.mark.parametrize("sampler,steps", [("ddpm", None), ("ddim", 3), ("ddim", None)])
def test_sample_shape_clip_and_determinism(sampler, steps):
    head = _head()
    cond = torch.randn(5, 8)
    a = head.sample(
        cond,
        num_samples=4,
        generator=torch.Generator().manual_seed(1),
        sampler=sampler,
        steps=steps,
    )
    b = head.sample(
        cond,
        num_samples=4,
        generator=torch.Generator().manual_seed(1),
        sampler=sampler,
        steps=steps,
    )
    c = head.sample(
        cond,
        num_samples=4,
        generator=torch.Generator().manual_seed(2),
        sampler=sampler,
        steps=steps,
    )
    assert a.shape == (5, 4, 3, 4)
    assert a.abs().max() <= 1.0
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_sample_rows_are_independent_of_batch_neighbours():
    # chunks of row 0 depend only on row 0's condition (and the noise)
    head = _head()
    cond = torch.randn(3, 8)
    a = head.sample(cond, num_samples=2, generator=torch.Generator().manual_seed(0))
    cond2 = cond.clone()
    cond2[1:] += 3
    b = head.sample(cond2, num_samples=2, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a[0], b[0])


def test_loss_is_scalar_and_masked():
    head = _head()
    cond, actions = torch.randn(4, 8), torch.rand(4, 3, 4) * 2 - 1
    g = torch.Generator().manual_seed(0)
    loss = head.loss(cond, actions, generator=g)
    assert loss.shape == () and loss > 0
    zero_mask = torch.zeros(4, 3, dtype=torch.bool)
    assert head.loss(cond, actions, mask=zero_mask, generator=g) == 0


def test_bad_arguments():
    head = _head()
    with pytest.raises(ValueError, match="sampler"):
        head.sample(torch.zeros(1, 8), sampler="euler")
    with pytest.raises(ValueError, match="DDIM steps"):
        head.sample(torch.zeros(1, 8), sampler="ddim", steps=100)
    with pytest.raises(ValueError, match="time_dim"):
        DiffusionHeadConfig(time_dim=7)
    with pytest.raises(ValueError, match="diffusion_steps"):
        DiffusionHeadConfig(diffusion_steps=0)


def _oracle(head: DiffusionActionHead, x0: torch.Tensor) -> DiffusionActionHead:
    """Make ``head`` predict exactly what its parameterisation asks for a known clean chunk.

    The time embedding is replaced by the step itself, so the oracle can look up abar.
    """
    hidden = head.config.hidden_dim
    flat = x0.flatten(-2)  # (M, H*A)

    def time_hidden(t):
        return t.to(torch.float32)[..., None].expand(*t.shape, hidden)

    def output(x, cond_hidden, th):
        ab = head.alpha_bars[th[..., 0].round().long()]
        ab = ab[:, None] if ab.ndim else ab
        eps = (x - ab.sqrt() * flat) / (1 - ab).sqrt()
        if head.config.prediction == "epsilon":
            return eps
        return ab.sqrt() * eps - (1 - ab).sqrt() * flat  # v

    head._time_hidden, head._output = time_hidden, output
    return head


def _head_predicting(prediction: str) -> DiffusionActionHead:
    return DiffusionActionHead(
        config=DiffusionHeadConfig(
            hidden_dim=16, num_blocks=1, diffusion_steps=8, time_dim=8, prediction=prediction
        ),
        cond_dim=8,
        horizon=3,
        action_dim=4,
    ).eval()


@pytest.mark.parametrize("prediction", ["epsilon", "v"])
@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_exact_prediction_samples_the_clean_chunk(prediction, sampler):
    # A network predicting exactly (epsilon or v) of one clean chunk must sample that chunk:
    # checks that each parameterisation is turned back into the sampler's noise correctly.
    x0 = torch.rand(1, 3, 4, generator=torch.Generator().manual_seed(0)) * 1.6 - 0.8
    head = _oracle(_head_predicting(prediction), x0.expand(6, 3, 4))
    chunks = head.sample(
        torch.zeros(3, 8),
        num_samples=2,
        generator=torch.Generator().manual_seed(1),
        sampler=sampler,
    )
    torch.testing.assert_close(chunks, x0.expand(3, 2, 3, 4), atol=1e-4, rtol=0)


@pytest.mark.parametrize("prediction", ["epsilon", "v"])
def test_exact_prediction_has_zero_loss_and_recovers_the_noise(prediction):
    actions = torch.rand(5, 3, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    head = _oracle(_head_predicting(prediction), actions)
    loss = head.loss(torch.zeros(5, 8), actions, generator=torch.Generator().manual_seed(2))
    assert float(loss) < 1e-9
    t = torch.tensor([0, 2, 4, 6, 7])
    noise = torch.randn(5, 3, 4, generator=torch.Generator().manual_seed(3))
    ab = head.alpha_bars[t][:, None, None]
    noisy = ab.sqrt() * actions + (1 - ab).sqrt() * noise
    torch.testing.assert_close(head.predict_noise(noisy, t, torch.zeros(5, 8)), noise)


def test_v_loss_regresses_the_velocity():
    # The untrained network's v loss is the MSE to v = sqrt(abar) eps - sqrt(1 - abar) x0
    # with the same draws of the step and the noise as the loss makes.
    head = _head_predicting("v")
    cond, actions = torch.randn(4, 8), torch.rand(4, 3, 4) * 2 - 1
    loss = head.loss(cond, actions, generator=torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(5)
    t = torch.randint(0, 8, (4,), generator=g)
    noise = torch.randn(4, 3, 4, generator=g)
    ab = head.alpha_bars[t][:, None, None]
    noisy = ab.sqrt() * actions + (1 - ab).sqrt() * noise
    out = head._output(noisy.flatten(-2), head.in_cond(cond), head._time_hidden(t)).view_as(noisy)
    v = ab.sqrt() * noise - (1 - ab).sqrt() * actions
    torch.testing.assert_close(loss, (out - v).pow(2).mean())


def test_unknown_prediction_is_refused():
    with pytest.raises(ValueError, match="prediction.*'x0'"):
        DiffusionHeadConfig(prediction="x0")


def _gaussian_score(head: DiffusionActionHead, std: float) -> DiffusionActionHead:
    """Make ``head`` predict the exact noise for clean chunks drawn from N(0, std^2) per value."""
    hidden = head.config.hidden_dim

    def time_hidden(t):
        return t.to(torch.float32)[..., None].expand(*t.shape, hidden)

    def output(x, cond_hidden, th):
        ab = head.alpha_bars[th[..., 0].round().long()]
        return (1 - ab).sqrt() * x / (ab * std**2 + 1 - ab)  # E[eps | x_t]

    head._time_hidden, head._output = time_hidden, output
    return head


def test_posterior_variances_follow_the_schedule():
    head = _head(steps=20)
    b, ab = head.betas, head.alpha_bars
    post = head.posterior_variances
    torch.testing.assert_close(post[1:], b[1:] * (1 - ab[:-1]) / (1 - ab[1:]))
    assert (post[1:] < b[1:]).all()
    # the figure the docstring quotes: std 0.08 instead of 0.14 at t = 1
    assert round(float(post[1].sqrt()), 2) == 0.08 and round(float(b[1].sqrt()), 2) == 0.14


def test_posterior_variance_samples_closer_to_the_mode():
    # The same noise, the exact score of N(0, 0.2^2) chunks: the posterior variance's chunks
    # spread less than the beta variance's (a colder sampler), and the default is beta.
    head = _gaussian_score(_head(steps=20), std=0.2)
    spread = {}
    for variance in ("beta", "posterior"):
        g = torch.Generator().manual_seed(0)
        chunks = head.sample(torch.zeros(500, 8), num_samples=4, generator=g, variance=variance)
        spread[variance] = float(chunks.std())
    default = head.sample(
        torch.zeros(500, 8), num_samples=4, generator=torch.Generator().manual_seed(0)
    )
    assert float(default.std()) == spread["beta"]
    assert abs(spread["beta"] - 0.2) < 0.02  # about the data's spread
    assert spread["posterior"] < 0.8 * spread["beta"]


def test_unknown_variance_is_refused():
    with pytest.raises(ValueError, match="variance: expected one of .*found 'fixed'"):
        _head().sample(torch.zeros(1, 8), variance="fixed")
