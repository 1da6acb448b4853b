import json
import shutil

import numpy as np
import pytest
import torch

from pijepa_trl import keys
from pijepa_trl.cli import main as cli_main
from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode
from pijepa_trl.data.windows import fit_action_normalizer
from pijepa_trl.encoders.cache import FeatureCache
from pijepa_trl.training import TrainerConfig
from pijepa_trl.world_model import (
    JEPAWorldModelEnv,
    PredictorConfig,
    WorldModelLossConfig,
    load_world_model,
    rollout_errors,
    rollout_metrics,
    token_errors,
    train_world_model,
    validation_batch,
)
from pijepa_trl.world_model.data import LatentWindows, gather_windows
from pijepa_trl.world_model.train import WorldModelEvalConfig, WorldModelTrainingConfig


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """8 episodes of 12 frames whose images shift with the robot's motion, encoded with a tiny encoder."""
    from pijepa_trl.encoders import load_encoder
    from pijepa_trl.encoders.cache import encode_store

    root = tmp_path_factory.mktemp("wm_data")
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (32, 96, 3), dtype=np.uint8)
    for e in range(8):
        T = 12
        turn = rng.uniform(-0.2, 0.2)
        yaw = np.cumsum(np.full(T, turn)) - turn
        step = rng.uniform(0.1, 0.3)
        x = np.cumsum(step * np.cos(yaw))
        y = np.cumsum(step * np.sin(yaw))
        pose = np.stack([x, y, yaw], 1)
        cols = (np.round(yaw * 20).astype(int) + 32) % 64
        pixels = np.stack(
            [base[:, c : c + 32] for c in cols]
        )  # (T, 32, 32, 3) the view pans with yaw
        split = "val" if e >= 6 else "train"
        write_episode(root / "data", Episode(f"ep{e}", pixels, pose, ["go"], split=split))
    encode_store(
        root / "data", load_encoder("navworld", grid=(2, 2), dim=8), root / "cache", progress=False
    )
    return root


def _configs(out, steps, stop_after=None):
    pcfg = PredictorConfig(
        num_tokens=4, token_dim=8, width=16, depth=1, heads=2, window=2, action_hidden=16
    )
    lcfg = WorldModelLossConfig(context=2, rollout_steps=3, bptt=2)
    tcfg = TrainerConfig(
        steps=steps,
        batch_size=8,
        lr=3e-3,
        out_dir=str(out),
        progress=False,
        logger="csv",
        stop_after=stop_after,
    )
    return pcfg, lcfg, tcfg


def test_train_evaluate_load_and_plan(tiny_data, tmp_path):
    pcfg, lcfg, tcfg = _configs(tmp_path / "run", 15)
    store = EpisodeStore(tiny_data / "data")
    _, summary = train_world_model(
        store=store,
        features=FeatureCache(tiny_data / "cache", store=store),
        config=WorldModelTrainingConfig(
            predictor=pcfg,
            loss=lcfg,
            trainer=tcfg,
            eval=WorldModelEvalConfig(horizon=4, count=16),
        ),
    )
    assert summary["samples_per_s"] > 0
    ev = summary["eval"]
    assert {"rollout_mse_h1", "copy_mse_h4", "final_ratio_to_copy"} <= set(ev)
    assert all(np.isfinite(v) for v in ev.values())
    predictor = load_world_model(tmp_path / "run", expected_config=pcfg)
    normalizer, extras = predictor.normalizer, predictor.extras
    assert normalizer.action_space == "local" and normalizer.split == "train"
    assert (tmp_path / "run" / "normalizer.json").is_file()
    assert (tmp_path / "run" / "config.json").is_file()
    assert extras["tokens_shape"] == [4, 8]
    assert not torch.equal(predictor.latent_std, torch.ones(8))  # statistics fitted and saved
    # The validation windows, rebuilt from the checkpoint's config, give the errors training
    # logged; the per-token errors average to them, step by step.
    eval_config = WorldModelEvalConfig(**extras["config"]["eval"])
    batch = validation_batch(
        store,
        FeatureCache(tiny_data / "cache", store=store),
        normalizer,
        context=pcfg.window,
        config=eval_config,
    )
    errors = rollout_errors(predictor, batch, context=pcfg.window)
    assert rollout_metrics(errors)["final_ratio_to_copy"] == pytest.approx(
        ev["final_ratio_to_copy"]
    )
    assert errors["model_tokens"].shape == (4, 4)  # (H, n)
    torch.testing.assert_close(errors["model_tokens"].mean(-1), errors["model"])
    torch.testing.assert_close(errors["copy_tokens"].mean(-1), errors["copy"])
    tokens = token_errors(errors)
    assert tokens["step"] == 4 and tokens["grid"] == [2, 2]
    assert np.mean(tokens["rollout_mse"]) == pytest.approx(ev["rollout_mse_final"], rel=1e-5)
    assert token_errors(errors, step=1)["copy_mse"] == pytest.approx(
        errors["copy_tokens"][0].tolist()
    )
    env = JEPAWorldModelEnv(predictor=predictor)
    assert env.predictor.config == pcfg
    with pytest.raises(ValueError, match="another config.*width: checkpoint=16 expected=32"):
        load_world_model(
            tmp_path / "run", expected_config=PredictorConfig(**{**pcfg.__dict__, "width": 32})
        )


def test_validation_windows_read_only_their_episodes(tiny_data, monkeypatch):
    """gather_windows gives LatentWindows.gather's batch, bit for bit, reading only the
    episodes its windows lie in; windows outside their episode are refused by name."""
    store = EpisodeStore(tiny_data / "data")
    cache = FeatureCache(tiny_data / "cache", store=store)
    normalizer = fit_action_normalizer(store, frame="local", split="train")
    everything = LatentWindows(
        store=store, cache=cache, split="train", context=2, horizon=3, normalizer=normalizer
    )
    windows = torch.tensor([[1, 0], [1, 4], [3, 7]])  # two of the six train episodes
    read = []
    original = FeatureCache.latent
    monkeypatch.setattr(
        FeatureCache, "latent", lambda self, ep: read.append(ep) or original(self, ep)
    )
    batch = gather_windows(store, cache, windows, length=5, normalizer=normalizer)
    assert sorted(read) == [1, 3]
    expected = everything.gather(windows)
    assert torch.equal(batch[keys.LATENT], expected[keys.LATENT])
    assert torch.equal(batch[keys.ACTION], expected[keys.ACTION])
    with pytest.raises(IndexError, match=r"frames \[8, 13\) outside episode 'ep3' of 12"):
        gather_windows(store, cache, torch.tensor([[3, 8]]), length=5, normalizer=normalizer)
    with pytest.raises(ValueError, match="at least one"):
        gather_windows(store, cache, torch.zeros(0, 2), length=5, normalizer=normalizer)


def test_short_windows_raise(tiny_data, tmp_path):
    pcfg, _, tcfg = _configs(tmp_path / "run", 2)
    with pytest.raises(ValueError, match="no valid window"):
        store = EpisodeStore(tiny_data / "data")
        train_world_model(
            store=store,
            features=FeatureCache(tiny_data / "cache", store=store),
            config=WorldModelTrainingConfig(
                predictor=pcfg,
                loss=WorldModelLossConfig(context=2, rollout_steps=20),
                trainer=tcfg,
            ),
        )


def test_cli_train_wm_and_resume(tiny_data, tmp_path, capsys):
    args = [
        "train-wm",
        "--data",
        str(tiny_data / "data"),
        "--features",
        str(tiny_data / "cache"),
        "--width",
        "16",
        "--depth",
        "1",
        "--heads",
        "2",
        "--window",
        "2",
        "--action-hidden",
        "16",
        "--rollout-steps",
        "2",
        "--batch-size",
        "4",
        "--eval.horizon",
        "3",
        "--eval.count",
        "8",
        "--no-progress",
    ]
    assert cli_main([*args, "--out", str(tmp_path / "a"), "--steps", "6"]) == 0
    full = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert full["step"] == full["trained_steps"] == 6 and len(full["rollout_mse_per_step"]) == 3
    assert full["checkpoint"] == str(tmp_path / "a" / "checkpoint.pt") and "loss" in full["train"]
    assert cli_main([*args, "--out", str(tmp_path / "b"), "--steps", "6", "--stop-after", "3"]) == 0
    assert cli_main([*args, "--out", str(tmp_path / "b"), "--steps", "6"]) == 0
    resumed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert resumed["step"] == 6 and resumed["trained_steps"] == 3
    final = resumed["eval"]["rollout_mse_final"]
    assert final == pytest.approx(full["eval"]["rollout_mse_final"], rel=1e-5)
    # a finished training run again trains nothing and reports what its checkpoint recorded
    assert cli_main([*args, "--out", str(tmp_path / "b"), "--steps", "6"]) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert again["trained_steps"] == 0
    for key in ("step", "samples_per_s", "train", "eval", "final_ratio_to_copy"):
        assert again[key] == resumed[key], key


def test_compile_is_a_run_setting_not_a_result_setting(tmp_path):
    """A run trained eagerly is reused by the same settings with ``compile`` on."""
    from pijepa_trl.configuration import check_reuse, write_config
    from pijepa_trl.world_model.train import CHECKPOINT_KIND, WorldModelTrainingConfig

    write_config(tmp_path, {CHECKPOINT_KIND: WorldModelTrainingConfig()})
    assert check_reuse(
        tmp_path, {CHECKPOINT_KIND: WorldModelTrainingConfig(compile=True)}, what="t"
    )


def _tree(folder):
    """{relative path: (size, mtime)} of every file under ``folder``."""
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.mark.parametrize("into", ["data", "cache"])
def test_cli_refuses_to_train_into_the_store_or_its_cache(tiny_data, into, capsys):
    # `--out` the --data folder once trained a world model into the episode store
    folder = tiny_data / into
    before = _tree(folder)
    argv = ["train-wm", "--data", str(tiny_data / "data"), "--features", str(tiny_data / "cache")]
    assert cli_main([*argv, "--out", str(folder), "--steps", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    holds = "an episode store (store.json)" if into == "data" else "a feature cache (cache.json)"
    assert len(err) == 1 and f"{folder} holds {holds}" in err[0], err
    assert _tree(folder) == before


@pytest.mark.parametrize(
    "flags, reader",
    [
        (["--rollout-steps", "20"], "the world model's training reads windows of 22 frames"),
        (["--eval.horizon", "11"], "the world model's validation reads windows of 13 frames"),
    ],
)
def test_cli_refuses_windows_longer_than_the_episodes_before_any_work(
    tiny_data, tmp_path, flags, reader, capsys
):
    argv = ["train-wm", "--data", str(tiny_data / "data"), "--features", str(tiny_data / "cache")]
    argv += ["--window", "2", "--out", str(tmp_path / "wm"), "--no-progress", *flags]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and reader in err[0] and "the longest 12 steps" in err[0], err
    assert not (tmp_path / "wm").exists()


def _nan_at_step_3(pose):
    pose[3, 0] = np.nan
    return pose


@pytest.mark.parametrize(
    "damage, found",
    [
        (_nan_at_step_3, "holds NaN/inf at 1 step(s), the first [3]"),
        (lambda pose: pose[:, :2], "has shape (12, 2), expected (12, 3)"),
    ],
)
def test_cli_names_a_pose_file_damaged_from_outside_before_any_work(
    tiny_data, tmp_path, damage, found, capsys
):
    # stores validate poses when written, yet a NaN edited into pose.npy reached the loss
    # (exit 1, "poses: ... first at index (21, 1, 0)", naming no episode)
    shutil.copytree(tiny_data / "data", tmp_path / "data")
    path = tmp_path / "data" / "episodes" / "ep2" / "pose.npy"
    np.save(path, damage(np.load(path)))
    argv = ["train-wm", "--data", str(tmp_path / "data"), "--features", str(tiny_data / "cache")]
    assert cli_main([*argv, "--out", str(tmp_path / "wm"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pose.npy of episode 'ep2' " + found in err[0], err
    assert f"delete {tmp_path / 'data' / 'episodes' / 'ep2'}" in err[0]
    assert not (tmp_path / "wm").exists()
