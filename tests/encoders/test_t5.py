"""T5 text encoder from a local folder (a tiny random T5 and a tokenizer built offline)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from pijepa_trl.encoders import load_text_encoder

transformers = pytest.importorskip("transformers")
tokenizers = pytest.importorskip("tokenizers")

WORDS = ["turn", "left", "right", "go", "forward", "to", "the", "red", "pillar", "stop"]


@pytest.fixture(scope="module")
def t5_folder(tmp_path_factory):
    from tokenizers import Tokenizer, models, pre_tokenizers, processors

    vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2, **{w: i + 3 for i, w in enumerate(WORDS)}}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(
        single="$A </s>", special_tokens=[("</s>", 1)]
    )
    fast = transformers.PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>"
    )
    torch.manual_seed(0)
    cfg = transformers.T5Config(
        vocab_size=len(vocab),
        d_model=16,
        d_kv=8,
        d_ff=32,
        num_layers=2,
        num_heads=2,
        decoder_start_token_id=0,
    )
    model = transformers.T5EncoderModel(cfg).eval()
    folder = tmp_path_factory.mktemp("t5")
    model.save_pretrained(folder)
    fast.save_pretrained(folder)
    return folder, model, fast


def test_matches_transformers(t5_folder):
    folder, model, fast = t5_folder
    enc = load_text_encoder("t5", weights=folder)
    texts = ["turn left", "go forward to the red pillar", " ".join(WORDS * 3)]
    tokens, mask = enc(texts)
    assert (
        tokens.shape == (3, 16, 16) and mask.shape == (3, 16) and enc.dim == 16 and enc.length == 16
    )
    assert mask.sum(1).tolist() == [3, 7, 16]  # words + </s>, truncated to 16
    batch = fast(texts, padding="max_length", truncation=True, max_length=16, return_tensors="pt")
    with torch.no_grad():
        ref = model(**batch).last_hidden_state
    torch.testing.assert_close(tokens[mask], ref[mask], atol=1e-5, rtol=1e-5)
    assert torch.all(tokens[~mask] == 0)


def test_frozen_and_hidden_from_parents(t5_folder):
    folder, _, _ = t5_folder
    enc = load_text_encoder("t5", weights=folder, length=8)
    parent = nn.Module()
    parent.text = enc
    parent.head = nn.Linear(16, 1)
    assert [n for n, _ in parent.named_parameters()] == ["head.weight", "head.bias"]
    assert all(not k.startswith("text") for k in parent.state_dict())
    parent.train()
    assert not enc.training and not enc.model.training
    tokens, mask = enc(["stop"])
    assert tokens.shape == (1, 8, 16) and not tokens.requires_grad
    assert all(not p.requires_grad for p in enc.model.parameters())
    parent.to(torch.float64)
    assert enc.model.dtype == torch.float64


def test_missing_folder(tmp_path):
    with pytest.raises(ValueError, match="without a readable config.json"):
        load_text_encoder("t5", weights=tmp_path)


def test_the_folder_is_checked_before_any_work(t5_folder, tmp_path, capsys):
    """``check_text_encoder`` (the commands' check) reads the folder's config.json and
    tokenizer file: an empty folder, another model's folder or one without a tokenizer
    are refused with what was expected; ``train-policy`` exits 2 with one line."""
    import json
    import shutil

    from pijepa_trl.cli import main
    from pijepa_trl.encoders.text import check_text_encoder

    folder = t5_folder[0]
    check_text_encoder("t5", folder)
    other = tmp_path / "bert"
    shutil.copytree(folder, other)
    (other / "config.json").write_text(json.dumps({"model_type": "bert"}))
    no_tokenizer = tmp_path / "no_tokenizer"
    no_tokenizer.mkdir()
    shutil.copy(folder / "config.json", no_tokenizer)
    for bad, expected in (
        (tmp_path / "empty", "without a readable config.json"),
        (other, "expected a T5 model in"),
        (no_tokenizer, "expected a tokenizer in"),
    ):
        bad.mkdir(exist_ok=True)
        with pytest.raises(ValueError, match=expected):
            check_text_encoder("t5", bad)
    args = ["train-policy", "--data", "D", "--features", "F", "--out", str(tmp_path / "p")]
    assert main([*args, "--text-encoder", "t5", "--text-weights", str(other)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expected a T5 model in" in err[0], err
    assert not (tmp_path / "p").exists()
