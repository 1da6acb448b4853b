import pytest
import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.policy import DiffusionPolicyLoss, OctoPolicyConfig
from tests.policy.conftest import D_LATENT, D_TEXT, L_TEXT, N_TOKENS, H, tiny_config, tiny_policy


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_sample_shapes_and_determinism(batch):
    policy = tiny_policy()
    latent = torch.randn(*batch, N_TOKENS, D_LATENT)
    tokens = torch.randn(*batch, L_TEXT, D_TEXT)
    mask = torch.ones(*batch, L_TEXT, dtype=torch.bool)
    a = policy.sample(
        latent, tokens, mask, num_samples=4, generator=torch.Generator().manual_seed(0)
    )
    b = policy.sample(
        latent, tokens, mask, num_samples=4, generator=torch.Generator().manual_seed(0)
    )
    assert a.shape == (*batch, 4, H, 4)
    assert torch.equal(a, b)
    assert a.abs().max() <= 1
    assert not a.is_inference()  # sampled in inference mode, returned as an ordinary tensor
    a.add_(0.0)


def test_history_policy_and_pooling():
    policy = tiny_policy(history=2, obs_pool=1)
    latent = torch.randn(3, 2, N_TOKENS, D_LATENT)
    out = policy.sample(latent, torch.randn(3, L_TEXT, D_TEXT), None, num_samples=2)
    assert out.shape == (3, 2, H, 4)
    with pytest.raises(ValueError, match="history of 2"):
        policy.sample(torch.randn(3, 1, N_TOKENS, D_LATENT), torch.randn(3, L_TEXT, D_TEXT), None)


def test_wrong_latent_shape_is_a_clear_error():
    policy = tiny_policy()
    with pytest.raises(
        ValueError, match=r"latent: expected shape \(\.\.\., 4, 6\).*found shape \(2, 4, 7\)"
    ):
        policy.sample(torch.randn(2, N_TOKENS, 7), torch.randn(2, L_TEXT, D_TEXT), None)
    with pytest.raises(ValueError, match="instruction_tokens"):
        policy.sample(torch.randn(2, N_TOKENS, D_LATENT), torch.randn(2, L_TEXT + 1, D_TEXT), None)
    with pytest.raises(ValueError, match="obs_pool"):
        tiny_config(obs_pool=99)


def test_config_round_trips_through_dict():
    cfg = tiny_config(history=2)
    again = OctoPolicyConfig(**cfg.to_dict())
    assert again == cfg
    small = OctoPolicyConfig.octo_small(latent_tokens=256, latent_dim=384, text_dim=768)
    assert (
        small.transformer.dim == 384 and small.transformer.depth == 12 and small.text_tokens == 16
    )


def _instruction_task(batch: int, generator: torch.Generator):
    """Two instructions (token patterns); the target chunk's sign follows the instruction."""
    which = torch.randint(0, 2, (batch,), generator=generator)
    tokens = torch.zeros(batch, L_TEXT, D_TEXT)
    tokens[:, 0, 0] = which * 2.0 - 1  # +1 / -1
    latent = torch.randn(batch, N_TOKENS, D_LATENT, generator=generator)
    target = (which * 2.0 - 1)[:, None, None] * 0.6 * torch.ones(batch, H, 4)
    return TensorDict(
        {
            keys.LATENT: latent,
            keys.INSTRUCTION_TOKENS: tokens,
            keys.INSTRUCTION_MASK: torch.ones(batch, L_TEXT, dtype=torch.bool),
            keys.POLICY_TARGET: target,
        },
        [batch],
    )


@pytest.fixture(scope="module")
def trained():
    torch.manual_seed(0)
    policy = tiny_policy(head={"hidden_dim": 32, "num_blocks": 2, "diffusion_steps": 10}).train()
    loss_fn = DiffusionPolicyLoss(policy=policy, repeats=4)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(300):
        loss = loss_fn(_instruction_task(32, g))["loss_diffusion"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return policy.eval(), losses


def test_loss_decreases(trained):
    _, losses = trained
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < 0.6 * first, (first, last)


def test_changing_the_instruction_changes_the_chunk(trained):
    policy, _ = trained
    latent = torch.randn(1, N_TOKENS, D_LATENT, generator=torch.Generator().manual_seed(5))
    chunks = {}
    for sign in (-1.0, 1.0):
        tokens = torch.zeros(1, L_TEXT, D_TEXT)
        tokens[:, 0, 0] = sign
        chunks[sign] = policy.sample(
            latent, tokens, None, num_samples=16, generator=torch.Generator().manual_seed(0)
        )
    pos, neg = chunks[1.0].mean(dim=(0, 1)), chunks[-1.0].mean(dim=(0, 1))  # (H, 4)
    assert (pos > 0.2).float().mean() > 0.9, pos
    assert (neg < -0.2).float().mean() > 0.9, neg


def test_trimming_padded_language_tokens_is_exact():
    policy = tiny_policy()
    latent, tokens = torch.randn(3, N_TOKENS, D_LATENT), torch.randn(3, L_TEXT, D_TEXT)
    mask = torch.tensor([[True, False, False], [True, True, False], [True, False, False]])
    trimmed = policy.embed(latent, tokens, mask)
    policy.trim_padding = False
    full = policy.embed(latent, tokens, mask)
    assert torch.allclose(trimmed, full, atol=1e-5)
    # an all-padding instruction keeps one (masked) task token and stays finite
    policy.trim_padding = True
    assert torch.isfinite(
        policy.embed(latent, tokens, torch.zeros(3, L_TEXT, dtype=torch.bool))
    ).all()


def _loss_batch(n: int = 6, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.LATENT: torch.randn(n, N_TOKENS, D_LATENT, generator=g),
            keys.INSTRUCTION_TOKENS: torch.randn(n, L_TEXT, D_TEXT, generator=g),
            keys.INSTRUCTION_MASK: torch.ones(n, L_TEXT, dtype=torch.bool),
            keys.POLICY_TARGET: torch.rand(n, H, 4, generator=g) * 2 - 1,
        },
        [n],
    )


def test_readout_regression_adds_a_weighted_term_beside_the_unchanged_diffusion_loss():
    batch = _loss_batch()
    plain = tiny_policy()
    assert not hasattr(plain, "readout_regressor")
    out = DiffusionPolicyLoss(policy=plain, repeats=2, generator=torch.Generator().manual_seed(1))
    assert set(out(batch).keys()) == {"loss_diffusion"} == set(out.out_keys)
    for weight in (1.0, 2.5):
        policy = tiny_policy(readout_regression=weight)
        loss = DiffusionPolicyLoss(policy=policy, repeats=2)
        assert loss.out_keys == ["loss_diffusion", "loss_readout_regression"]
        terms = loss.__class__(
            policy=policy, repeats=2, generator=torch.Generator().manual_seed(1)
        )(batch)
        # the regression term: weight x MSE of the regressor's chunk from the readout embedding
        with torch.no_grad():
            cond = policy.embed(
                batch[keys.LATENT], batch[keys.INSTRUCTION_TOKENS], batch[keys.INSTRUCTION_MASK]
            )
            guess = policy.readout_regressor(cond).view(-1, H, 4)
            mse = (guess - batch[keys.POLICY_TARGET]).pow(2).mean()
        assert terms["loss_readout_regression"].item() == pytest.approx(weight * mse.item())
        # ... and the diffusion term is the one `loss` gives alone (same noise)
        alone = policy.loss(
            batch[keys.LATENT],
            batch[keys.INSTRUCTION_TOKENS],
            batch[keys.INSTRUCTION_MASK],
            batch[keys.POLICY_TARGET],
            repeats=2,
            generator=torch.Generator().manual_seed(1),
        )
        assert terms["loss_diffusion"].item() == pytest.approx(alone.item())
    with pytest.raises(ValueError, match="readout_regression"):
        tiny_config(readout_regression=-1.0)
