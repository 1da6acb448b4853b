"""``pijepa train-policy`` end to end on a tiny synthetic store (a few steps)."""

import json

import numpy as np

from pijepa_trl.cli import main
from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode
from pijepa_trl.encoders import encode_store, load_encoder
from pijepa_trl.policy.train import load_policy


def test_train_policy_cli(tmp_path, capsys):
    data, feats, out = tmp_path / "data", tmp_path / "feats", tmp_path / "out"
    rng = np.random.default_rng(0)
    for k, (text, dyaw) in enumerate([("turn left", 0.2), ("turn right", -0.2)]):
        pose = np.zeros((12, 3))
        for t in range(1, 12):
            pose[t] = pose[t - 1] + [
                0.25 * np.cos(pose[t - 1, 2]),
                0.25 * np.sin(pose[t - 1, 2]),
                dyaw,
            ]
        pixels = rng.integers(0, 255, (12, 32, 32, 3), dtype=np.uint8)
        meta = {"counterfactual": k == 1, "group": 0, "behaviour": text.replace(" ", "_")}
        write_episode(data, Episode(f"e{k}", pixels, pose, [text], metadata=meta))
    encode_store(EpisodeStore(data), load_encoder("navworld"), feats, progress=False)
    args = ["train-policy", "--data", str(data), "--features", str(feats), "--out", str(out)]
    args += [
        "--steps",
        "3",
        "--batch-size",
        "4",
        "--horizon",
        "4",
        "--warmup-steps",
        "1",
        "--no-progress",
    ]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["step"] == 3 and (out / "checkpoint.pt").is_file()
    module = load_policy(out)  # the text encoder is rebuilt from the stored spec
    assert module.policy.config.horizon == 4 and module.extras["windows"] == {
        "original": 8,
        "counterfactual": 8,
    }
    # resuming a finished run is a no-op reporting what the checkpoint recorded (the format
    # of train-wm's summary); a bad path is a clean CLI error
    assert summary["trained_steps"] == 3 and summary["checkpoint"] == str(out / "checkpoint.pt")
    assert main(args) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["trained_steps"] == 0 and "loss" in again["train"]
    for key in ("step", "samples_per_s", "train", "eval"):
        assert again[key] == summary[key], key
    assert (
        main(
            [
                "train-policy",
                "--data",
                str(tmp_path / "nope"),
                "--features",
                str(feats),
                "--out",
                str(out),
            ]
        )
        == 2
    )
    assert "not an episode store" in capsys.readouterr().err
    # chunks longer than the episodes, or --out the store itself: refused before any work
    base = ["train-policy", "--data", str(data), "--features", str(feats), "--no-progress"]
    assert main([*base, "--out", str(tmp_path / "long"), "--horizon", "12"]) == 2
    err = capsys.readouterr().err
    assert "the policy's training reads windows of 13 frames" in err and "longest 12" in err
    assert not (tmp_path / "long").exists()
    before = sorted((p.name, p.stat().st_mtime_ns) for p in data.iterdir())
    assert main([*base, "--out", str(data)]) == 2
    assert f"{data} holds an episode store (store.json)" in capsys.readouterr().err
    assert sorted((p.name, p.stat().st_mtime_ns) for p in data.iterdir()) == before
