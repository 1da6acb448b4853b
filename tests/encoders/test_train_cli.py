"""``pijepa train-encoder``: writes weights ``load_encoder`` loads, recording the command line."""

from __future__ import annotations

import json
import sys

from pijepa_trl.cli import main
from pijepa_trl.encoders.learned_encoder import load_backbone
from pijepa_trl.encoders.registry import load_encoder


def test_train_encoder_writes_weights_that_load(tiny_store, tmp_path, monkeypatch, capsys):
    out = tmp_path / "enc.pt"
    argv = ["train-encoder", "--data", str(tiny_store), "--out", str(out)]
    argv += ["--steps", "2", "--episodes-per-batch", "2", "--threads", "1", "--no-progress"]
    argv += ["--arch.channels", "8", "8", "--arch.dim", "16"]
    monkeypatch.setattr(sys, "argv", ["pijepa", *argv])
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["command"] == "pijepa " + " ".join(argv)
    backbone, meta = load_backbone(out)
    assert meta["training"]["steps"] == 2 and meta["training"]["threads"] == 1
    assert backbone.config.channels == (8, 8) and backbone.config.dim == 16
    enc = load_encoder("navworld_learned", weights=out)
    assert enc.spec.weights is not None
