"""A stopped encoder training resumes from ``OUT.resume`` to the weights of an uninterrupted one."""

from __future__ import annotations

import os
import signal

import pytest
import torch

from pijepa_trl.cli import main
from pijepa_trl.encoders import self_supervised
from pijepa_trl.encoders.learned_encoder import LearnedEncoderConfig, load_backbone
from pijepa_trl.encoders.resume import resume_path
from pijepa_trl.encoders.self_supervised import EncoderTrainingConfig, train_encoder
from pijepa_trl.training.interrupt import TrainingInterrupted

ARCH = LearnedEncoderConfig(channels=(8, 8), dim=16)


def _config(**overrides) -> EncoderTrainingConfig:
    return EncoderTrainingConfig(**{"steps": 6, "episodes_per_batch": 2, **overrides})


def _train(store, out, **overrides) -> dict:
    return train_encoder(
        store, out, config=_config(**overrides), encoder_config=ARCH, progress=False
    )


def _assert_same_weights(a, b) -> None:
    (model_a, meta_a), (model_b, meta_b) = load_backbone(a), load_backbone(b)
    for (name, x), y in zip(model_a.state_dict().items(), model_b.state_dict().values()):
        assert torch.equal(x, y), name
    assert (meta_a["loss"], meta_a["tau"]) == (meta_b["loss"], meta_b["tau"])


def _stop_at(monkeypatch, step: int, how) -> None:
    """Make the encoder's ``step``-th optimisation step end with ``how()`` (a signal, a crash)."""
    real, calls = self_supervised._encoder_step, []

    def step_then(*args):
        loss = real(*args)
        calls.append(loss)
        if len(calls) == step:
            how()
        return loss

    monkeypatch.setattr(self_supervised, "_encoder_step", step_then)


def test_ctrl_c_keeps_the_progress_and_the_same_call_resumes_exactly(
    tiny_store, tmp_path, monkeypatch, ctrl_c_raises
):
    _train(tiny_store, tmp_path / "full.pt")
    out = tmp_path / "cut.pt"
    _stop_at(monkeypatch, 3, lambda: os.kill(os.getpid(), signal.SIGINT))
    with pytest.raises(
        TrainingInterrupted, match=r"at step 3 of 6; its progress is in .*cut\.pt\.resume; the same"
    ):
        _train(tiny_store, out)
    assert resume_path(out).is_file() and not out.exists()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler put back
    monkeypatch.undo()
    _train(tiny_store, out)
    _assert_same_weights(tmp_path / "full.pt", out)
    assert not resume_path(out).exists()  # removed once the weights are written


def test_a_crash_resumes_from_the_last_periodic_progress(tiny_store, tmp_path, monkeypatch):
    _train(tiny_store, tmp_path / "full.pt")
    out = tmp_path / "crashed.pt"

    def crash():
        raise MemoryError("the machine ran out")

    _stop_at(monkeypatch, 5, crash)
    with pytest.raises(MemoryError):
        _train(tiny_store, out, ckpt_every=2)
    monkeypatch.undo()
    # steps 1-4 are kept (the last write at step 4), and ckpt_every is a resource
    _train(tiny_store, out, ckpt_every=3)
    _assert_same_weights(tmp_path / "full.pt", out)


def _argv(store, out, *extra) -> list[str]:
    argv = ["train-encoder", "--data", str(store), "--out", str(out), "--no-progress"]
    return [
        *argv,
        "--steps",
        "6",
        "--episodes-per-batch",
        "2",
        "--arch.channels",
        "8",
        "8",
        "--arch.dim",
        "16",
        *extra,
    ]


def test_the_command_says_where_it_stopped_and_refuses_another_trainings_progress(
    tiny_store, tmp_path, monkeypatch, capsys, ctrl_c_raises
):
    out = tmp_path / "enc.pt"
    _stop_at(monkeypatch, 2, lambda: os.kill(os.getpid(), signal.SIGINT))
    assert main(_argv(tiny_store, out)) == 130
    err = capsys.readouterr().err
    assert "pijepa train-encoder: interrupted: stopped by a signal at step 2 of 6" in err
    progress = resume_path(out).read_bytes()
    monkeypatch.undo()
    assert main(_argv(tiny_store, out, "--lr", "0.01")) == 2  # other settings: refused
    err = capsys.readouterr().err
    assert "holds a stopped training" in err and "training.lr: saved=0.002 asked=0.01" in err
    assert resume_path(out).read_bytes() == progress and not out.exists()
    assert main(_argv(tiny_store, out)) == 0  # its own settings finish it
    assert not resume_path(out).exists() and out.is_file()


def test_a_damaged_progress_file_is_named_and_left_as_it_is(tiny_store, tmp_path, capsys):
    out = tmp_path / "enc.pt"
    resume_path(out).write_bytes(b"cut short")
    assert main(_argv(tiny_store, out)) == 2
    err = capsys.readouterr().err
    assert "enc.pt.resume" in err and "move it away to train" in err
    assert resume_path(out).read_bytes() == b"cut short" and not out.exists()


def test_a_second_training_of_one_out_is_refused_while_the_first_runs(
    tiny_store, tmp_path, holder, capsys, monkeypatch, ctrl_c_raises
):
    """Two ``train-encoder`` runs on one ``--out`` would both pass the checks above and
    write each other's progress file: the second is refused at once and changes nothing."""
    out = tmp_path / "enc.pt"
    _stop_at(monkeypatch, 2, lambda: os.kill(os.getpid(), signal.SIGINT))
    assert main(_argv(tiny_store, out)) == 130
    monkeypatch.undo()
    progress = resume_path(out).read_bytes()
    first = holder(out, "file")  # the same command, still running elsewhere
    assert main(_argv(tiny_store, out)) == 2
    err = capsys.readouterr().err
    assert "is being written by another pijepa command" in err and "enc.pt.lock" in err
    assert resume_path(out).read_bytes() == progress and not out.exists()
    # a sweep writing another file of the same folder runs beside it
    assert main(_argv(tiny_store, tmp_path / "other.pt")) == 0
    first.kill()  # killed: its lock file stays behind, unlocked, and is taken over
    first.wait()
    assert (tmp_path / "enc.pt.lock").exists()
    assert main(_argv(tiny_store, out)) == 0
    assert out.is_file() and not resume_path(out).exists()
    assert sorted(p.name for p in tmp_path.glob("*.lock")) == []
