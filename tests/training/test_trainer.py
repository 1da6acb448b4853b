import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from pijepa_trl.training import (
    CHECKPOINT_NAME,
    Trainer,
    TrainerConfig,
    interrupt,
    load_checkpoint,
    warmup_cosine,
)
from pijepa_trl.training.interrupt import TrainingInterrupted
from tests.torchrun import run_torchrun, single_process_env

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
import _tiny_run  # noqa: E402


def _params(out_dir):
    return load_checkpoint(Path(out_dir) / CHECKPOINT_NAME)["model"]


def _assert_same(a, b, atol=0.0):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=atol, rtol=0 if atol == 0 else 1e-5)


def test_loss_decreases_and_checkpoint_content(tmp_path):
    out = _tiny_run.main(str(tmp_path), 40)
    assert out["step"] == 40
    state = load_checkpoint(tmp_path, {"hidden": 16}, expected_kind="tiny")
    assert state["extras"] == {"stats": [1.0, 2.0]}
    assert state["step"] == 40
    assert {"optimizer", "scheduler", "rng", "trainer_config"} <= set(state)
    losses = (
        (tmp_path / "logs" / "train" / "scalars" / "train" / "loss_mse.csv").read_text().split()
    )
    first, last = float(losses[0].split(",")[1]), float(losses[-1].split(",")[1])
    assert last < 0.5 * first
    assert "w_norm" in out["eval"]


def test_resume_gives_same_parameters(tmp_path):
    _tiny_run.main(str(tmp_path / "full"), 12)
    _tiny_run.main(str(tmp_path / "split"), 12, stop_after=6)
    half = load_checkpoint(tmp_path / "split")
    assert half["step"] == 6
    _tiny_run.main(str(tmp_path / "split"), 12)  # resumes from step 6
    assert load_checkpoint(tmp_path / "split")["step"] == 12
    _assert_same(_params(tmp_path / "full"), _params(tmp_path / "split"))


def test_resume_refuses_other_setup(tmp_path):
    _tiny_run.main(str(tmp_path), 4)
    model, sample, loss = _tiny_run.build()

    with pytest.raises(ValueError, match="lr: checkpoint=0.01 expected=0.02"):
        Trainer(
            model=model,
            loss_module=loss,
            sample_batch=sample,
            config=TrainerConfig(
                steps=4, batch_size=8, lr=2e-2, out_dir=str(tmp_path), logger="none"
            ),
            model_config={"hidden": 16},
            kind="tiny",
        )


def test_load_checkpoint_errors(tmp_path):
    _tiny_run.main(str(tmp_path), 2)
    with pytest.raises(ValueError, match=r"another config.*hidden: checkpoint=16 expected=32"):
        load_checkpoint(tmp_path, {"hidden": 32})
    with pytest.raises(ValueError, match="expected a 'policy' checkpoint, found kind 'tiny'"):
        load_checkpoint(tmp_path, expected_kind="policy")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "nope.pt")
    torch.save({"x": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="expected a checkpoint of format"):
        load_checkpoint(tmp_path / "other.pt")


def test_ddp_two_processes_match_one(tmp_path):
    env = single_process_env()
    script = str(HERE / "_tiny_run.py")
    subprocess.run(
        [sys.executable, script, str(tmp_path / "one"), "6"], check=True, env=env, timeout=120
    )
    run_torchrun([script, str(tmp_path / "two"), "6"], timeout=180)
    one, two = _params(tmp_path / "one"), _params(tmp_path / "two")
    _assert_same(one, two, atol=1e-6)
    # and the run really trained: parameters moved from their initialisation
    init = _tiny_run.build()[0].state_dict()
    assert any((init[k] - one[k]).abs().max() > 1e-3 for k in init)


def test_schedule_and_config_validation():
    assert warmup_cosine(0, total=10, warmup=0, min_ratio=0.1) == pytest.approx(1.0)
    assert warmup_cosine(10, total=10, warmup=0, min_ratio=0.1) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="logger"):
        TrainerConfig(logger="wandb")
    with pytest.raises(ValueError, match="warmup_steps"):
        TrainerConfig(steps=5, warmup_steps=6)
    with pytest.raises(ValueError, match="grad_clip"):
        TrainerConfig(grad_clip=0.0)


class _SignalOnDraw:
    """A batch sampler that sends this process SIGINT (``count`` times) on its ``call``-th draw."""

    def __init__(self, sample, call: int, count: int = 1, pause_s: float = 0.0):
        self.sample, self.call, self.count, self.pause_s, self.calls = (
            sample,
            call,
            count,
            pause_s,
            0,
        )

    def __call__(self, g):
        self.calls += 1
        if self.calls == self.call:
            for i in range(self.count):
                if i:
                    time.sleep(self.pause_s)
                os.kill(os.getpid(), signal.SIGINT)
        return self.sample(g)


def _signalled_trainer(out_dir, sampler_args, steps=12):
    def wrap(sample):
        return _SignalOnDraw(sample, *sampler_args)

    return _tiny_run.trainer(str(out_dir), steps, wrap_sample=wrap)


def test_ctrl_c_stops_after_the_step_with_its_checkpoint_and_resumes_exactly(
    tmp_path, ctrl_c_raises
):
    _tiny_run.main(str(tmp_path / "full"), 12)
    # the terminal's Ctrl-C and torchrun's forwarded copy arrive together: one stop
    trainer = _signalled_trainer(tmp_path / "cut", (5, 2))
    with pytest.raises(TrainingInterrupted, match=r"at step 5 of 12; its checkpoint is .*resumes"):
        trainer.fit()
    assert load_checkpoint(tmp_path / "cut")["step"] == 5
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler put back
    _tiny_run.main(str(tmp_path / "cut"), 12)  # the same command resumes from step 5
    _assert_same(_params(tmp_path / "full"), _params(tmp_path / "cut"))


def test_a_second_ctrl_c_stops_at_once(tmp_path, monkeypatch, ctrl_c_raises):
    monkeypatch.setattr(interrupt, "REPEAT_WINDOW_S", 0.05)
    trainer = _signalled_trainer(tmp_path / "cut", (3, 2, 0.2))
    with pytest.raises(KeyboardInterrupt) as info:
        trainer.fit()
    assert not isinstance(info.value, TrainingInterrupted)  # raised inside the step's draw
    assert not (tmp_path / "cut" / CHECKPOINT_NAME).exists()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_an_ignored_ctrl_c_stays_ignored(tmp_path):
    """A shell's background job starts with SIGINT ignored: the training runs on."""
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        trainer = _signalled_trainer(tmp_path / "bg", (3, 1), steps=6)
        assert trainer.fit()["step"] == 6
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)
