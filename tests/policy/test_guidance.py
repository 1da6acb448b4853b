"""Classifier-free guidance: instruction dropout in training, guided sampling."""

import pytest
import torch

from pijepa_trl.policy.diffusion import DiffusionActionHead, DiffusionHeadConfig
from pijepa_trl.policy.module import OctoPolicyModule
from tests.policy.conftest import D_LATENT, D_TEXT, L_TEXT, N_TOKENS, tiny_policy, unit_normalizer


def _gaussian_head(std: float = 0.1) -> DiffusionActionHead:
    """A head whose noise prediction is exact for clean values drawn from N(mu, std^2),
    with mu the first entry of the conditioning vector."""
    head = DiffusionActionHead(
        config=DiffusionHeadConfig(hidden_dim=8, num_blocks=1, diffusion_steps=20, time_dim=8),
        cond_dim=8,
        horizon=3,
        action_dim=4,
    ).eval()

    def time_hidden(t):
        return t.to(torch.float32)[..., None].expand(*t.shape, 8)

    def output(x, cond_hidden, th):
        ab = head.alpha_bars[th[..., 0].round().long()]
        mu = cond_hidden[..., :1]
        return (1 - ab).sqrt() * (x - ab.sqrt() * mu) / (ab * std**2 + 1 - ab)  # E[eps | x_t]

    head._time_hidden, head._output = time_hidden, output
    head.in_cond = torch.nn.Identity()
    return head


def test_guidance_extrapolates_from_the_null_condition():
    # eps_null + w (eps - eps_null) is the exact noise of N(w mu, std^2) when the null
    # condition's mean is 0: the samples' mean moves from mu to w mu.
    head = _gaussian_head()
    cond, null = torch.zeros(400, 8), torch.zeros(400, 8)
    cond[:, 0] = 0.2
    means = {}
    for w in (1.0, 2.0, 0.0):
        g = torch.Generator().manual_seed(0)
        kwargs = {} if w == 1.0 else {"uncond": null, "guidance": w}
        means[w] = float(head.sample(cond, num_samples=2, generator=g, **kwargs).mean())
    assert abs(means[1.0] - 0.2) < 0.01
    assert abs(means[2.0] - 0.4) < 0.01
    assert abs(means[0.0]) < 0.01


def test_head_refuses_a_weight_without_a_null_condition():
    head = _gaussian_head()
    with pytest.raises(ValueError, match="guidance: expected uncond with a weight != 1"):
        head.sample(torch.zeros(2, 8), guidance=2.0)
    with pytest.raises(ValueError, match="guidance: expected uncond with a weight != 1"):
        head.sample(torch.zeros(2, 8), uncond=torch.zeros(2, 8))


def _inputs(seed=0, batch=3):
    g = torch.Generator().manual_seed(seed)
    latent = torch.randn(batch, N_TOKENS, D_LATENT, generator=g)
    tokens = torch.randn(batch, L_TEXT, D_TEXT, generator=g)
    mask = torch.tensor([[True, True, False], [True, False, False], [True, True, True]])
    return latent, tokens, mask[:batch]


def test_the_null_instruction_ignores_the_words():
    policy = tiny_policy(instruction_dropout=0.2)
    latent, tokens, mask = _inputs()
    everywhere = torch.ones((), dtype=torch.bool)
    a = policy.embed(latent, tokens, mask, null=everywhere)
    b = policy.embed(latent, torch.randn_like(tokens), torch.ones_like(mask), null=everywhere)
    torch.testing.assert_close(a, b)
    nowhere = torch.zeros(3, dtype=torch.bool)
    torch.testing.assert_close(
        policy.embed(latent, tokens, mask, null=nowhere), policy.embed(latent, tokens, mask)
    )
    # per row: only the flagged row changes
    one = torch.tensor([False, True, False])
    mixed = policy.embed(latent, tokens, mask, null=one)
    torch.testing.assert_close(mixed[[0, 2]], policy.embed(latent, tokens, mask)[[0, 2]])
    torch.testing.assert_close(mixed[1], a[1])


def test_instruction_dropout_acts_in_training_only_and_follows_the_generator():
    policy = tiny_policy(instruction_dropout=0.5)
    latent, tokens, mask = _inputs()
    target = torch.zeros(3, 3, 4)

    def loss(seed):
        return policy.losses(
            latent, tokens, mask, target, generator=torch.Generator().manual_seed(seed)
        )["diffusion"]

    policy.train()
    assert torch.equal(loss(0), loss(0))
    dropped = policy.losses(
        latent, tokens, mask, target, generator=torch.Generator().manual_seed(0)
    )
    policy.eval()
    kept = policy.losses(latent, tokens, mask, target, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(dropped["diffusion"], kept["diffusion"])  # some row was dropped
    # in eval mode nothing is dropped: the loss of the same model without dropout's draws
    plain = tiny_policy(instruction_dropout=0.5)
    plain.load_state_dict(policy.state_dict())
    plain.config.instruction_dropout = 0.0
    again = plain.losses(latent, tokens, mask, target, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(kept["diffusion"], again["diffusion"])


def test_guided_module_samples_and_weight_one_is_plain_sampling():
    policy = tiny_policy(instruction_dropout=0.1)
    latent, tokens, mask = _inputs()
    from tensordict import TensorDict

    td = TensorDict({"latent": latent, "instruction_tokens": tokens, "instruction_mask": mask}, [3])
    plain = OctoPolicyModule(policy=policy, normalizer=unit_normalizer(), num_samples=2)
    guided = plain.with_sampling(guidance=3.0)
    assert guided.policy is policy and guided.guidance == 3.0 and plain.guidance == 1.0
    a = plain(td.clone(), generator=torch.Generator().manual_seed(0))["policy", "action_chunks"]
    b = guided(td.clone(), generator=torch.Generator().manual_seed(0))["policy", "action_chunks"]
    direct = policy.sample(
        latent, tokens, mask, num_samples=2, generator=torch.Generator().manual_seed(0)
    )
    assert a.shape == b.shape == (3, 2, 3, 4)
    assert not torch.allclose(a, b)
    torch.testing.assert_close(a[..., :2], direct[..., :2])  # the normaliser is the identity here


def test_guidance_needs_a_policy_trained_with_instruction_dropout():
    with pytest.raises(
        ValueError,
        match="guidance: a weight of 2.0 needs a policy trained with instruction dropout",
    ):
        OctoPolicyModule(policy=tiny_policy(), normalizer=unit_normalizer(), guidance=2.0)
    with pytest.raises(ValueError, match="guidance: expected a finite weight >= 0, found -1.0"):
        OctoPolicyModule(
            policy=tiny_policy(instruction_dropout=0.1), normalizer=unit_normalizer(), guidance=-1.0
        )
    with pytest.raises(
        ValueError, match="instruction_dropout: expected a probability in \\[0, 1\\), found 1.0"
    ):
        tiny_policy(instruction_dropout=1.0)
