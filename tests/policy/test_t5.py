"""The T5 path: a tiny random T5 and a word-level tokenizer saved locally (no download)."""

import pytest
import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.policy import (
    DiffusionHeadConfig,
    OctoPolicy,
    OctoPolicyConfig,
    OctoPolicyModule,
    TransformerConfig,
)

transformers = pytest.importorskip("transformers")
tokenizers = pytest.importorskip("tokenizers")

WORDS = ["turn", "left", "right", "go", "forward", "stop", "to", "the", "red", "pillar"]


@pytest.fixture(scope="module")
def t5_folder(tmp_path_factory):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, T5Config, T5EncoderModel

    folder = tmp_path_factory.mktemp("tiny_t5")
    vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2, **{w: i + 3 for i, w in enumerate(WORDS)}}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>"
    )
    fast.save_pretrained(folder)
    torch.manual_seed(0)
    cfg = T5Config(vocab_size=len(vocab), d_model=16, d_kv=8, d_ff=32, num_layers=1, num_heads=2)
    T5EncoderModel(cfg).save_pretrained(folder)
    return folder


def test_t5_text_encoder_drives_the_policy(t5_folder):
    from pijepa_trl.encoders import load_text_encoder

    text = load_text_encoder("t5", weights=t5_folder, length=16)
    tokens, mask = text(["turn left", "go forward to the red pillar"])
    assert tokens.shape == (2, 16, 16) and mask.sum(1).tolist() == [2, 6]
    cfg = OctoPolicyConfig(
        latent_tokens=4,
        latent_dim=6,
        text_dim=text.dim,
        text_tokens=text.length,
        horizon=3,
        transformer=TransformerConfig(dim=8, depth=1, heads=2),
        head=DiffusionHeadConfig(hidden_dim=16, num_blocks=1, diffusion_steps=4),
    )
    torch.manual_seed(0)
    module = OctoPolicyModule(
        policy=OctoPolicy(config=cfg).eval(),
        normalizer=BoundsNormalizer(low=-torch.ones(4), high=torch.ones(4)),
        text_encoder=text,
        num_samples=2,
    )
    td = TensorDict({keys.LATENT: torch.randn(2, 4, 6)}, [2])
    td[keys.INSTRUCTION] = ["turn left", "turn right"]
    out = module(td, generator=torch.Generator().manual_seed(0))
    assert out[keys.ACTION_CHUNKS].shape == (2, 2, 3, 4)
    # the embedding depends on the instruction text
    emb = {
        t: module.policy.embed(td[keys.LATENT][:1], *[x[:1] for x in text([t])])
        for t in ("turn left", "turn right")
    }
    assert not torch.allclose(emb["turn left"], emb["turn right"])
    # policy parameters do not include T5's (frozen, outside the optimiser)
    assert all(name.startswith("policy.") for name, _ in module.named_parameters())
