import pytest
import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.geometry import actions_to_poses
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.policy import OctoPolicyModule, chunk_mean
from pijepa_trl.policy.module import CachedTextEncoder, flatten_instructions
from tests.policy.conftest import (
    D_LATENT,
    D_TEXT,
    L_TEXT,
    N_TOKENS,
    H,
    tiny_policy,
    unit_normalizer,
)


class FakeText:
    """Deterministic toy text encoder: a hash of the string in the first token."""

    def __init__(self):
        self.calls = 0

    def __call__(self, texts):
        self.calls += 1
        tokens = torch.zeros(len(texts), L_TEXT, D_TEXT)
        for i, t in enumerate(texts):
            tokens[i, 0] = torch.tensor([(sum(map(ord, t)) % (k + 7)) / 7.0 for k in range(D_TEXT)])
        mask = torch.zeros(len(texts), L_TEXT, dtype=torch.bool)
        mask[:, 0] = True
        return tokens, mask


@pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
def test_module_outputs_metric_chunks(batch):
    norm = BoundsNormalizer(
        low=torch.tensor([0.0, -0.2, -0.5, 0.8]), high=torch.tensor([0.4, 0.2, 0.5, 1.0])
    )
    module = OctoPolicyModule(
        policy=tiny_policy(), normalizer=norm, text_encoder=FakeText(), num_samples=4
    )
    td = TensorDict({keys.LATENT: torch.randn(*batch, N_TOKENS, D_LATENT)}, batch)
    td[keys.INSTRUCTION] = "turn left"
    out = module(td, generator=torch.Generator().manual_seed(0))
    chunks, mean = out[keys.ACTION_CHUNKS], out[keys.ACTION_CHUNK_MEAN]
    assert chunks.shape == (*batch, 4, H, 4) and mean.shape == (*batch, H, 4)
    assert (chunks[..., 0] >= 0).all() and (chunks[..., 0] <= 0.4).all()  # unnormalised metres
    assert torch.allclose(chunks[..., 2] ** 2 + chunks[..., 3] ** 2, torch.ones(()), atol=1e-5)
    actions_to_poses(chunks, "start")  # valid actions
    assert torch.allclose(mean, chunk_mean(chunks))
    again = module(td.clone(), generator=torch.Generator().manual_seed(0))
    assert torch.equal(again[keys.ACTION_CHUNKS], chunks)


def test_module_samples_with_its_ddpm_variance():
    td = TensorDict({keys.LATENT: torch.randn(3, N_TOKENS, D_LATENT)}, [3])
    td[keys.INSTRUCTION] = "stop"
    chunks = {}
    for variance in ("beta", "posterior"):
        module = OctoPolicyModule(
            policy=tiny_policy(),
            normalizer=unit_normalizer(),
            text_encoder=FakeText(),
            variance=variance,
        )
        out = module(td.clone(), generator=torch.Generator().manual_seed(0))
        chunks[variance] = out[keys.ACTION_CHUNKS]
    assert not torch.allclose(chunks["beta"], chunks["posterior"])
    with pytest.raises(ValueError, match="variance: expected one of"):
        OctoPolicyModule(policy=tiny_policy(), normalizer=unit_normalizer(), variance="fixed")


def test_with_variance_shares_the_networks_and_samples_like_a_module_built_so():
    td = TensorDict({keys.LATENT: torch.randn(3, N_TOKENS, D_LATENT)}, [3])
    td[keys.INSTRUCTION] = "stop"
    beta = OctoPolicyModule(
        policy=tiny_policy(), normalizer=unit_normalizer(), text_encoder=FakeText()
    )
    beta.extras = {"mean_forward_step": 0.2}
    posterior = beta.with_variance("posterior")
    assert posterior.policy is beta.policy and posterior.text_encoder is beta.text_encoder
    assert (beta.variance, posterior.variance) == ("beta", "posterior")
    assert posterior.extras == beta.extras
    built = OctoPolicyModule(
        policy=tiny_policy(),
        normalizer=unit_normalizer(),
        text_encoder=FakeText(),
        variance="posterior",
    )
    a = posterior(td.clone(), generator=torch.Generator().manual_seed(0))[keys.ACTION_CHUNKS]
    b = built(td.clone(), generator=torch.Generator().manual_seed(0))[keys.ACTION_CHUNKS]
    assert torch.equal(a, b)


def test_module_tokens_path_equals_text_path():
    text = FakeText()
    module = OctoPolicyModule(policy=tiny_policy(), normalizer=unit_normalizer(), text_encoder=text)
    latent = torch.randn(2, N_TOKENS, D_LATENT)
    td_text = TensorDict({keys.LATENT: latent}, [2])
    td_text[keys.INSTRUCTION] = ["go left", "go right"]
    tokens, mask = text(["go left", "go right"])
    td_tok = TensorDict(
        {keys.LATENT: latent, keys.INSTRUCTION_TOKENS: tokens, keys.INSTRUCTION_MASK: mask}, [2]
    )
    a = module(td_text, generator=torch.Generator().manual_seed(0))[keys.ACTION_CHUNKS]
    b = module(td_tok, generator=torch.Generator().manual_seed(0))[keys.ACTION_CHUNKS]
    assert torch.allclose(a, b)


def test_text_cache_encodes_each_string_once():
    fake = FakeText()
    cached = CachedTextEncoder(fake)
    cached(["a", "b", "a"])
    cached(["b", "a"])
    assert fake.calls == 1
    tokens, mask = cached(["c", "a"])
    assert fake.calls == 2 and tokens.shape == (2, L_TEXT, D_TEXT) and mask.dtype == torch.bool


def test_history_module_pads_short_context():
    module = OctoPolicyModule(
        policy=tiny_policy(history=3), normalizer=unit_normalizer(), num_samples=2
    )
    td = TensorDict(
        {
            keys.LATENT_CONTEXT: torch.randn(2, 1, N_TOKENS, D_LATENT),
            keys.INSTRUCTION_TOKENS: torch.randn(2, L_TEXT, D_TEXT),
        },
        [2],
    )
    out = module(td)
    assert out[keys.ACTION_CHUNKS].shape == (2, 2, H, 4)


def test_bad_inputs_give_clear_errors():
    module = OctoPolicyModule(
        policy=tiny_policy(), normalizer=unit_normalizer(), text_encoder=FakeText()
    )
    td = TensorDict({keys.LATENT: torch.randn(2, N_TOKENS, D_LATENT)}, [2])
    td[keys.INSTRUCTION] = ["a", "b"]
    bad = td.clone()
    bad[keys.LATENT] = torch.randn(2, N_TOKENS + 1, D_LATENT)
    with pytest.raises(ValueError, match="latent: expected shape"):
        module(bad)
    with pytest.raises(ValueError, match="empty list"):
        flatten_instructions([], (2,))
    with pytest.raises(ValueError, match="expected 1 or 2 strings"):
        flatten_instructions(["a", "b", "c"], (2,))
    no_text = OctoPolicyModule(policy=tiny_policy(), normalizer=unit_normalizer())
    with pytest.raises(ValueError, match="text_encoder"):
        no_text(td)
    with pytest.raises(KeyError, match="instruction"):
        module(TensorDict({keys.LATENT: torch.randn(2, N_TOKENS, D_LATENT)}, [2]))
    with pytest.raises(ValueError, match="normalizer"):
        OctoPolicyModule(
            policy=tiny_policy(),
            normalizer=BoundsNormalizer(low=torch.zeros(3), high=torch.ones(3)),
        )
