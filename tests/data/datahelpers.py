"""Helpers of the data tests: tiny stores, TFDS-layout writers, the CAST fixture path.

A uniquely named module (not ``conftest``): several test folders have a
``conftest.py``, and ``from conftest import`` would pick whichever came first.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode


def _find_fixtures() -> Path:
    """``$PIJEPA_FIXTURES``, else the first ``shared/fixtures`` beside the repository or above it."""
    if os.environ.get("PIJEPA_FIXTURES"):
        return Path(os.environ["PIJEPA_FIXTURES"])
    repo = Path(__file__).resolve().parents[2]
    for folder in (repo, *repo.parents):
        candidate = folder / "shared" / "fixtures"
        if candidate.is_dir():
            return candidate
    return repo.parent / "shared" / "fixtures"


#: The shared test fixtures (in the project layout, ``../shared/fixtures`` from the repository).
FIXTURES = _find_fixtures()
CAST_MINI = FIXTURES / "cast_mini"


def random_walk(rng: np.random.Generator, length: int) -> np.ndarray:
    """(T, 3) smooth random poses."""
    yaw = np.cumsum(rng.normal(0, 0.2, length))
    step = rng.uniform(0.1, 0.3, length)
    xy = np.cumsum(np.stack([step * np.cos(yaw), step * np.sin(yaw)], 1), 0)
    return np.concatenate([xy, yaw[:, None]], 1)


def build_store(
    root, lengths, *, tails=None, splits=None, sources=None, image=4, seed=0
) -> EpisodeStore:
    """A store of random episodes; ``tails[k]`` trailing placeholder frames in episode k."""
    rng = np.random.default_rng(seed)
    for k, n in enumerate(lengths):
        ph = np.zeros(n, bool)
        if tails is not None and tails[k]:
            ph[-tails[k] :] = True
        px = rng.integers(0, 255, (n, image, image, 3), dtype=np.uint8)
        px[ph] = 255
        write_episode(
            root,
            Episode(
                f"ep{k:03d}",
                px,
                random_walk(rng, n),
                [f"instr {k} a", f"instr {k} b"],
                split=splits[k] if splits else "train",
                source=sources[k] if sources else "synthetic",
                placeholder=ph,
            ),
        )
    return EpisodeStore(root)


def write_tfds_dataset(folder, name: str, features: dict, splits: dict, *, shards: int = 1) -> Path:
    """Write a TFDS-layout dataset: ``splits[split]`` is a list of flat example dicts.

    Each flat dict maps TFDS's flattened names to values accepted by
    :func:`pijepa_trl.data.example_proto.encode_feature`.
    """
    import json

    from pijepa_trl.data.example_proto import encode_example
    from pijepa_trl.data.tfrecord import write_records

    folder = Path(folder) / name / "1.0.0"
    folder.mkdir(parents=True)
    (folder / "features.json").write_text(json.dumps(features))
    info = {"name": name, "version": "1.0.0", "fileFormat": "tfrecord", "splits": []}
    for split, examples in splits.items():
        n = min(shards, max(1, len(examples)))
        parts = [examples[k::n] for k in range(n)]
        for k, part in enumerate(parts):
            path = folder / f"{name}-{split}.tfrecord-{k:05d}-of-{n:05d}"
            write_records(path, [encode_example(ex) for ex in part])
        info["splits"].append(
            {
                "name": split,
                "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
                "shardLengths": [str(len(p)) for p in parts],
            }
        )
    (folder / "dataset_info.json").write_text(json.dumps(info))
    return folder


def tensor_feature(dtype: str, shape=()) -> dict:
    return {
        "pythonClassName": "tensorflow_datasets.core.features.tensor_feature.Tensor",
        "tensor": {
            "dtype": dtype,
            "encoding": "none",
            "shape": {"dimensions": [str(d) for d in shape]},
        },
    }


def dict_feature(**features) -> dict:
    return {
        "pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
        "featuresDict": {"features": features},
    }


def image_feature(shape, fmt="png", dtype="uint8") -> dict:
    return {
        "pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
        "image": {
            "dtype": dtype,
            "encodingFormat": fmt,
            "shape": {"dimensions": [str(d) for d in shape]},
        },
    }


def dataset_feature(feature: dict) -> dict:
    return {
        "pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
        "sequence": {"feature": feature, "length": "-1"},
    }


TEXT = {"pythonClassName": "tensorflow_datasets.core.features.text_feature.Text", "text": {}}


def cast_like_dataset(
    folder,
    name: str,
    episodes: dict,
    *,
    image: int = 16,
    shards: int = 1,
    seed: int = 0,
    nan_states: tuple = (),
):
    """A CAST-schema RLDS dataset; ``episodes[split]`` is a list of episode lengths; the
    ``(split, k)`` in ``nan_states`` get a NaN state at their second step."""
    import cv2

    rng = np.random.default_rng(seed)
    features = dict_feature(
        episode_metadata=dict_feature(
            episode_id=TEXT, normalization_factor=tensor_feature("float64")
        ),
        steps=dataset_feature(
            dict_feature(
                observation=dict_feature(
                    image=image_feature((image, image, 3)), state=tensor_feature("float64", (3,))
                ),
                language_instruction=tensor_feature("string", (10,)),
                is_first=tensor_feature("bool"),
            )
        ),
    )
    splits = {}
    for split, lengths in episodes.items():
        examples = []
        for k, n in enumerate(lengths):
            frames = rng.integers(0, 256, (n, image, image, 3), dtype=np.uint8)
            pngs = [
                cv2.imencode(".png", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes()
                for f in frames
            ]
            slots = ["go forward", f"episode {k}"] + [""] * 8
            state = random_walk(rng, n)
            if (split, k) in nan_states:
                state[1, 0] = np.nan
            examples.append(
                {
                    "episode_metadata/episode_id": [f"{split}_{k}"],
                    "episode_metadata/normalization_factor": np.array([0.25]),
                    "steps/observation/image": pngs,
                    "steps/observation/state": state.reshape(-1),
                    "steps/language_instruction": slots * n,
                    "steps/is_first": np.arange(n) == 0,
                }
            )
        splits[split] = examples
    return write_tfds_dataset(folder, name, features, splits, shards=shards)


def cast_mini_dir() -> Path:
    """The CAST fixture folder; skips the calling test when it is absent."""
    if not CAST_MINI.is_dir():
        pytest.skip(
            f"CAST fixture folder not found at {CAST_MINI} (expected beside the repository)"
        )
    return CAST_MINI


def write_plain_gnm(
    root, *, trajectories: int = 10, length: int = 24, size=(480, 640), seed: int = 0
) -> Path:
    """A plain GNM folder as a real recording gives it: ``size`` JPEG frames, odometry
    poses, no language, no split files. Trajectories drive forward with turns and
    adjustments, at 0.25 m a step; frames are smooth textures that move with the pose."""
    from pijepa_trl.data.gnm import write_gnm_trajectory

    rng = np.random.default_rng(seed)
    h, w = size
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    for k in range(trajectories):
        rates = rng.choice([0.0, 0.0, 0.05, -0.05, 0.2, -0.2], size=-(-length // 8))
        omega = np.repeat(rates, 8)[:length]
        yaw = np.cumsum(omega) + rng.uniform(-np.pi, np.pi)
        xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], 1) * 0.25, 0)
        frames = np.empty((length, h, w, 3), np.uint8)
        for t in range(length):
            phase = 40 * xy[t, 0] + 60 * yaw[t]
            frames[t, ..., 0] = (128 + 100 * np.sin((xx + phase) / 37.0)).astype(np.uint8)
            frames[t, ..., 1] = (128 + 100 * np.sin((yy - 25 * xy[t, 1]) / 23.0)).astype(np.uint8)
            frames[t, ..., 2] = np.uint8(30 * k % 256)
        write_gnm_trajectory(root, f"traj_{k:03d}", frames, xy, yaw)
    return Path(root)
