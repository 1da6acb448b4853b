"""Text encoders: the embedded hashed encoder (T5 is tested in test_t5.py)."""

from __future__ import annotations

import pytest
import torch

from pijepa_trl.encoders import load_text_encoder


def test_contract_and_determinism():
    enc = load_text_encoder("navworld")
    texts = ["turn left", "go forward to the red pillar", "", "a " * 40]
    tokens, mask = enc(texts)
    assert tokens.shape == (4, 16, 64) and mask.shape == (4, 16) and mask.dtype == torch.bool
    assert mask.sum(1).tolist() == [2, 6, 1, 16]
    assert torch.all(tokens[~mask] == 0)
    again, _ = load_text_encoder("navworld")(texts)
    torch.testing.assert_close(tokens, again)
    assert list(enc.parameters()) == []
    enc.train()
    assert not enc.training


def test_instructions_are_distinguishable():
    enc = load_text_encoder("navworld")
    t, _ = enc(["turn left", "turn right", "left turn"])
    assert not torch.allclose(t[0], t[1])
    assert not torch.allclose(t[0], t[2])  # word order is visible
    torch.testing.assert_close(enc("turn left")[0][0], t[0])


def test_options_and_errors():
    tokens, mask = load_text_encoder("navworld", length=4, dim=8)(["one two three four five"])
    assert tokens.shape == (1, 4, 8) and mask.all()
    with pytest.raises(ValueError, match="unknown text encoder"):
        load_text_encoder("bert")
    with pytest.raises(ValueError, match="needs weights"):
        load_text_encoder("t5")
    with pytest.raises(ValueError, match="list of str"):
        load_text_encoder("navworld")([1, 2])
