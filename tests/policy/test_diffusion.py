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
