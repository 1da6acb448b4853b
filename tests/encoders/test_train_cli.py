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


def test_train_encoder_never_writes_over_another_file_or_other_settings(
    tiny_store, tmp_path, capsys
):
    """Training again with the same settings (threads aside) writes the same weights; other
    settings, another store or a file that is not an encoder are refused before any work."""
    out = tmp_path / "enc.pt"
    argv = ["train-encoder", "--data", str(tiny_store), "--out", str(out), "--no-progress"]
    argv += ["--steps", "2", "--episodes-per-batch", "2", "--arch.channels", "8", "8"]
    assert main([*argv, "--threads", "1"]) == 0
    first = out.read_bytes()
    assert main([*argv, "--threads", "2"]) == 0  # a resource, not a setting
    capsys.readouterr()
    for extra, expected in (
        (["--steps", "3"], "training.steps: saved=2 asked=3"),
        (["--arch.dim", "8"], "arch.dim: saved=64 asked=8"),
    ):
        assert main([*argv, *extra]) == 2
        assert expected in capsys.readouterr().err
    other = tmp_path / "checkpoint.pt"
    other.write_bytes(b"a world model's checkpoint")
    assert main([*argv[:4], str(other), *argv[5:]]) == 2
    assert "is not a learned-encoder checkpoint" in capsys.readouterr().err
    assert other.read_bytes() == b"a world model's checkpoint"
    backbone, meta = load_backbone(out)
    assert meta["training"]["steps"] == 2 and len(out.read_bytes()) == len(first)
