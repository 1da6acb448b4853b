"""The frozen-encoder contract: shapes, freezing, eval mode, chunking, errors."""

from __future__ import annotations

import re

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from pijepa_trl import keys
from pijepa_trl.encoders import load_encoder


@pytest.fixture(scope="module")
def enc():
    return load_encoder("navworld")


@pytest.mark.parametrize("batch", [(), (3,), (2, 4)])
def test_shapes_over_batch_shapes(enc, batch):
    px = torch.randint(0, 256, (*batch, 48, 56, 3), dtype=torch.uint8)
    td = TensorDict({keys.PIXELS: px}, batch_size=list(batch))
    out = enc(td)[keys.LATENT]
    assert out.shape == (*batch, 16, 64)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, enc.encode(px))


def test_chunking_does_not_change_outputs():
    px = torch.randint(0, 256, (10, 64, 64, 3), dtype=torch.uint8)
    a = load_encoder("navworld", chunk_size=3).encode(px)
    b = load_encoder("navworld", chunk_size=64).encode(px)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_layer_norm_option():
    px = torch.randint(0, 256, (4, 64, 64, 3), dtype=torch.uint8)
    normed = load_encoder("navworld").encode(px)
    raw = load_encoder("navworld", layer_norm=False).encode(px)
    torch.testing.assert_close(normed.mean(-1), torch.zeros(4, 16), atol=1e-4, rtol=0)
    torch.testing.assert_close(normed.var(-1, unbiased=False), torch.ones(4, 16), atol=1e-3, rtol=0)
    assert not torch.allclose(raw.mean(-1), torch.zeros(4, 16), atol=1e-2)


def test_frozen_never_trains_and_hides_its_weights(enc):
    parent = nn.Module()
    parent.encoder = enc
    parent.head = nn.Linear(64, 1)
    assert list(enc.parameters()) == []
    assert [n for n, _ in parent.named_parameters()] == ["head.weight", "head.bias"]
    assert all(not k.startswith("encoder") for k in parent.state_dict())
    parent.train()
    assert not enc.training and not enc.module.training and not enc.backbone.training
    px = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)
    z = enc.encode(px)
    assert not z.requires_grad
    loss = parent.head(z).sum()
    loss.backward()
    assert parent.head.weight.grad is not None
    assert all(not b.requires_grad and b.grad is None for b in enc.buffers())
    opt = torch.optim.AdamW(parent.parameters())
    before = [b.clone() for b in enc.buffers()]
    opt.step()
    assert all(torch.equal(a, b) for a, b in zip(before, enc.buffers()))


def test_deterministic_across_instances():
    px = torch.randint(
        0, 256, (3, 64, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )
    torch.testing.assert_close(
        load_encoder("navworld").encode(px), load_encoder("navworld").encode(px)
    )
    assert not torch.allclose(
        load_encoder("navworld", seed=1).encode(px), load_encoder("navworld").encode(px)
    )


def test_configurable_tokens():
    enc = load_encoder("navworld", grid=(2, 3), dim=8)
    assert enc.tokens_shape() == (6, 8)
    assert enc.encode(torch.zeros(1, 64, 64, 3, dtype=torch.uint8)).shape == (1, 6, 8)


@pytest.mark.parametrize(
    "px, match",
    [
        (torch.zeros(2, 64, 64, 3), "uint8"),
        (torch.zeros(2, 64, 64, 4, dtype=torch.uint8), r"\(\.\.\., H, W, 3\)"),
    ],
)
def test_bad_pixels(enc, px, match):
    with pytest.raises(ValueError, match=match):
        enc.encode(px)


def test_bad_options():
    with pytest.raises(ValueError, match="unknown options"):
        load_encoder("navworld", nonsense=1)
    with pytest.raises(ValueError, match="unknown encoder"):
        load_encoder("resnet50")
    with pytest.raises(ValueError, match="takes no weights"):
        load_encoder("navworld", weights="x.pt")
    with pytest.raises(ValueError, match="chunk_size"):
        load_encoder("navworld", chunk_size=0)
    with pytest.raises(ValueError, match="grid"):
        load_encoder("navworld", grid=(32, 32))
    # encode --options is JSON: a value of the wrong type is named, not met in a comparison
    for options, expected in (
        ({"dim": "8"}, "dim: expected an integer, found '8'"),
        ({"grid": "x"}, "grid: expected a list of 2 integers, found 'x'"),
        ({"channels": [16, 2.5]}, "channels: expected a list of integers, found [16, 2.5]"),
        ({"layer_norm": 1}, "layer_norm: expected true or false, found 1"),
    ):
        with pytest.raises(ValueError, match=re.escape(expected)):
            load_encoder("navworld", **options)
    assert load_encoder("navworld", grid=[2, 2], dim=8).tokens_shape() == (4, 8)  # JSON lists


def test_empty_batch(enc):
    assert enc.encode(torch.zeros(0, 64, 64, 3, dtype=torch.uint8)).shape == (0, 16, 64)
