from __future__ import annotations

import pickle

import numpy as np
import pytest

from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.gnm import (
    GNMConfig,
    import_gnm,
    iter_gnm_episodes,
    load_traj_data,
    write_gnm_trajectory,
)
from tests.data.datahelpers import random_walk


def _write_dataset(root, lengths, size=(24, 32), seed=0):
    rng = np.random.default_rng(seed)
    truth = {}
    for k, n in enumerate(lengths):
        pose = random_walk(rng, n)
        # Smooth images survive JPEG well: a gradient plus a per-frame offset.
        yy, xx = np.mgrid[: size[0], : size[1]]
        frames = np.stack(
            [
                np.stack([(xx * 7 + t * 5) % 256, (yy * 9) % 256, np.full_like(xx, 40 * k)], -1)
                for t in range(n)
            ]
        ).astype(np.uint8)
        write_gnm_trajectory(root, f"traj_{k:02d}", frames, pose[:, :2], pose[:, 2])
        truth[f"traj_{k:02d}"] = (frames, pose)
    return truth


def test_gnm_roundtrip(tmp_path):
    truth = _write_dataset(tmp_path / "recon", [6, 9, 4])
    splits = tmp_path / "splits"
    (splits / "train").mkdir(parents=True)
    (splits / "test").mkdir()
    (splits / "train" / "traj_names.txt").write_text("traj_00\ntraj_02\n")
    (splits / "test" / "traj_names.txt").write_text("traj_01\n")
    config = GNMConfig(dataset="recon", metres_per_step=0.25, test_as="val")
    report = import_gnm(
        tmp_path / "recon", tmp_path / "store", config=config, splits_dir=splits, progress=False
    )
    assert report.written == 3
    store = EpisodeStore(tmp_path / "store")
    assert [store.info(i)["split"] for i in range(3)] == ["train", "val", "train"]
    for i in range(3):
        info = store.info(i)
        frames, pose = truth[info["metadata"]["traj_name"]]
        assert info["source"] == "recon" and info["metadata"]["metres_per_step"] == 0.25
        assert np.allclose(store.pose(i), pose, atol=0, rtol=0)
        px = np.asarray(store.pixels(i))
        assert px.shape == frames.shape
        assert np.abs(px.astype(int) - frames.astype(int)).mean() < 4  # JPEG, channel order RGB
        assert not np.asarray(store.placeholder(i)).any()


def test_gnm_resize_and_yaw_column(tmp_path):
    rng = np.random.default_rng(1)
    pose = random_walk(rng, 5)
    frames = rng.integers(0, 255, (5, 30, 40, 3), dtype=np.uint8)
    write_gnm_trajectory(tmp_path / "ds", "t", frames, pose[:, :2], pose[:, 2:3])  # yaw (T, 1)
    (ep,) = iter_gnm_episodes(tmp_path / "ds", config=GNMConfig(image_size=(12, 16)))
    assert ep.pixels.shape == (5, 12, 16, 3) and np.allclose(ep.pose[:, 2], pose[:, 2])


def test_gnm_errors(tmp_path):
    rng = np.random.default_rng(2)
    pose = random_walk(rng, 4)
    folder = write_gnm_trajectory(
        tmp_path / "ds", "t", np.zeros((4, 8, 8, 3), np.uint8), pose[:, :2], pose[:, 2]
    )
    (folder / "3.jpg").unlink()
    with pytest.raises(ValueError, match="missing"):
        list(iter_gnm_episodes(tmp_path / "ds"))

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    (folder / "traj_data.pkl").write_bytes(pickle.dumps({"position": Evil(), "yaw": 0}))
    with pytest.raises(pickle.UnpicklingError, match="refusing"):
        load_traj_data(folder / "traj_data.pkl")
    with pytest.raises(ValueError, match="test_as"):
        GNMConfig(test_as="holdout")
