from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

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
    with pytest.raises(ValueError, match="3 images but 4 poses"):
        list(iter_gnm_episodes(tmp_path / "ds"))

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    (folder / "traj_data.pkl").write_bytes(pickle.dumps({"position": Evil(), "yaw": 0}))
    with pytest.raises(pickle.UnpicklingError, match="refusing"):
        load_traj_data(folder / "traj_data.pkl")
    with pytest.raises(ValueError, match="test_as"):
        GNMConfig(test_as="holdout")


def _unicycle(n, turn_at=None, step=0.25, turn_deg=90.0):
    yaw = np.zeros(n)
    if turn_at is not None:
        yaw[turn_at:] = np.deg2rad(turn_deg)
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], 1) * step, 0)
    return np.concatenate([xy, yaw[:, None]], 1)


def _plain_gnm(root, n_traj=10, length=14, size=(48, 64)):
    """A plain GNM folder: no language, no split files, 4:3 frames."""
    for k in range(n_traj):
        pose = _unicycle(length, turn_at=6 if k % 2 else None)
        frames = np.full((length, *size, 3), 20 * k, np.uint8)
        write_gnm_trajectory(root, f"traj_{k:02d}", frames, pose[:, :2], pose[:, 2])


def test_gnm_without_split_files_holds_out_val_and_labels_instructions(tmp_path, capsys):
    _plain_gnm(tmp_path / "ds")
    report = import_gnm(tmp_path / "ds", tmp_path / "store", config=GNMConfig(dataset="d"))
    assert report.per_split == {"train": 9, "val": 1}
    err = capsys.readouterr().err
    assert "held out 1 of 10 trajectories as 'val'" in err
    store = EpisodeStore(tmp_path / "store")
    for info in store.infos:
        assert info["instructions"], info["episode_id"]
        labels = info["metadata"]["segment_labels"]
        assert labels["horizon"] == 8 and sum(labels["counts"].values()) == info["length"]
    turning = store.info(store.index_of("d/traj_01"))
    assert "turn_left" in turning["metadata"]["segment_labels"]["counts"]
    assert "turn left" in turning["instructions"]
    # The same hold-out on a second import (seeded, order independent).
    import_gnm(tmp_path / "ds", tmp_path / "store2", config=GNMConfig(dataset="d"), progress=False)
    again = EpisodeStore(tmp_path / "store2")
    assert [i["split"] for i in again.infos] == [i["split"] for i in store.infos]
    other = import_gnm(
        tmp_path / "ds",
        tmp_path / "store3",
        config=GNMConfig(dataset="d", holdout_fraction=0.3, label_instructions=False),
        progress=False,
    )
    assert other.per_split == {"train": 7, "val": 3}
    assert all(not i["instructions"] for i in EpisodeStore(tmp_path / "store3").infos)


def test_per_start_instructions_follow_the_labels(tmp_path):
    from pijepa_trl.data.windows import sample_instructions

    _plain_gnm(tmp_path / "ds", n_traj=2, length=30)
    import_gnm(tmp_path / "ds", tmp_path / "store", config=GNMConfig(dataset="d"), progress=False)
    store = EpisodeStore(tmp_path / "store")
    ep = store.index_of("d/traj_01")  # turns left at step 6
    g = torch.Generator().manual_seed(0)
    at_turn = sample_instructions(store, [ep] * 4, g, starts=[2, 3, 4, 5])
    straight = sample_instructions(store, [ep] * 3, g, starts=[10, 14, 18])
    from pijepa_trl.data.labels import PARAPHRASES

    assert all(t in PARAPHRASES["turn_left"] for t in at_turn)
    assert all(t in PARAPHRASES["forward"] for t in straight)


def test_gnm_image_count_mismatch_is_an_error_or_trimmed(tmp_path):
    pose = _unicycle(6)
    folder = write_gnm_trajectory(
        tmp_path / "ds", "t", np.zeros((6, 8, 8, 3), np.uint8), pose[:, :2], pose[:, 2]
    )
    extra = folder / "6.jpg"
    extra.write_bytes((folder / "0.jpg").read_bytes())  # 7 images, 6 poses
    with pytest.raises(ValueError, match="7 images but 6 poses"):
        import_gnm(tmp_path / "ds", tmp_path / "s", progress=False)
    extra.unlink()
    (folder / "5.jpg").unlink()  # 5 images, 6 poses
    with pytest.raises(ValueError, match="5 images but 6 poses"):
        import_gnm(tmp_path / "ds", tmp_path / "s", progress=False)
    (ep,) = iter_gnm_episodes(tmp_path / "ds", config=GNMConfig(trim_to_shorter=True))
    assert len(ep) == 5
    assert ep.metadata["trimmed"] == {"images": 5, "poses": 6, "kept": 5}
    (folder / "2.jpg").unlink()  # a gap: only 0, 1 precede it
    with pytest.raises(ValueError, match=r"frame 2\.jpg is missing"):
        list(iter_gnm_episodes(tmp_path / "ds"))
    (ep,) = iter_gnm_episodes(tmp_path / "ds", config=GNMConfig(trim_to_shorter=True))
    assert len(ep) == 2


def test_gnm_import_of_an_empty_folder_is_an_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no GNM trajectory found"):
        import_gnm(tmp_path / "empty", tmp_path / "s", progress=False)


@pytest.mark.parametrize("bad", [0, -3, (0, 4), (4,), (2.5, 4), True])
def test_bad_image_size_is_refused_up_front(bad):
    with pytest.raises(ValueError, match="image_size"):
        GNMConfig(image_size=bad)


@pytest.mark.parametrize(("shape", "policy"), [((480, 640), "crop"), ((720, 1280), "squash")])
def test_real_frame_sizes_resize_policies(tmp_path, shape, policy):
    h, w = shape
    frames = np.zeros((3, h, w, 3), np.uint8)
    frames[:, :, : w // 8] = 255  # a white band on the left edge
    pose = _unicycle(3)
    write_gnm_trajectory(tmp_path / "ds", "t", frames, pose[:, :2], pose[:, 2])
    (ep,) = iter_gnm_episodes(tmp_path / "ds", config=GNMConfig(image_size=32, resize=policy))
    assert ep.pixels.shape == (3, 32, 32, 3)
    left = ep.pixels[:, :, 0].mean()
    # crop removes the band (640 -> centre 480 wide); squash keeps it.
    assert (left < 40) if policy == "crop" else (left > 200)
    with pytest.raises(ValueError, match="resize"):
        GNMConfig(resize="stretch")


def test_gnm_train_test_split_files_and_test_as_val(tmp_path, capsys):
    _plain_gnm(tmp_path / "ds", n_traj=4)
    splits = tmp_path / "splits"
    for name, trajs in (("train", "traj_00\ntraj_01\ntraj_02\n"), ("test", "traj_03\n")):
        (splits / name).mkdir(parents=True)
        (splits / name / "traj_names.txt").write_text(trajs)
    report = import_gnm(tmp_path / "ds", tmp_path / "s1", config=GNMConfig(splits=str(splits)))
    assert report.per_split == {"train": 3, "test": 1}
    assert "give no 'val' trajectory" in capsys.readouterr().err
    report = import_gnm(
        tmp_path / "ds", tmp_path / "s2", config=GNMConfig(splits=str(splits), test_as="val")
    )
    assert report.per_split == {"train": 3, "val": 1}
    assert "no 'val'" not in capsys.readouterr().err


def test_split_files_listing_absent_trajectories_is_an_error(tmp_path):
    _plain_gnm(tmp_path / "ds", n_traj=2)
    (tmp_path / "splits" / "train").mkdir(parents=True)
    (tmp_path / "splits" / "train" / "traj_names.txt").write_text("traj_00\ntraj_01\ntraj_09\n")
    config = GNMConfig(splits=str(tmp_path / "splits"))
    with pytest.raises(ValueError, match=r"list 1 trajectory\(ies\) that .* does not hold"):
        import_gnm(tmp_path / "ds", tmp_path / "s", config=config, progress=False)
    config = GNMConfig(splits=str(tmp_path / "splits"), ignore_missing_listed=True)
    assert import_gnm(tmp_path / "ds", tmp_path / "s", config=config, progress=False).written == 2


def _damage_three(root):
    """Six plain trajectories; 02 with a NaN position, 03 with a truncated frame, 04 with
    a traj_data.pkl that holds a list."""
    _plain_gnm(root, n_traj=6, length=10, size=(16, 16))
    data = load_traj_data(root / "traj_02" / "traj_data.pkl")
    data["position"][5, 0] = np.nan
    (root / "traj_02" / "traj_data.pkl").write_bytes(pickle.dumps(data))
    (root / "traj_03" / "4.jpg").write_bytes(b"\xff\xd8\xff")
    (root / "traj_04" / "traj_data.pkl").write_bytes(pickle.dumps([1, 2, 3]))


def test_a_damaged_trajectory_stops_the_import_naming_it_and_the_way_past(tmp_path):
    _damage_three(tmp_path / "ds")
    with pytest.raises(ValueError, match=r"pose holds NaN/inf at steps \[5\] \(set skip_damaged"):
        import_gnm(tmp_path / "ds", tmp_path / "store", progress=False)
    # what was written before it stays and is resumed
    assert len(EpisodeStore(tmp_path / "store")) == 2


def test_skip_damaged_leaves_out_and_lists_them_and_keeps_the_others_splits(tmp_path, capsys):
    _damage_three(tmp_path / "ds")
    _plain_gnm(tmp_path / "clean", n_traj=6, length=10, size=(16, 16))
    config = GNMConfig(dataset="d", skip_damaged=True)
    report = import_gnm(tmp_path / "ds", tmp_path / "store", config=config, progress=False)
    assert report.written == 3
    err = capsys.readouterr().err
    folder = tmp_path / "ds" / "traj_02"
    assert (
        f"left out 3 damaged trajectories (skip_damaged): {folder}: episode 'd/traj_02': "
        "pose holds NaN/inf at steps [5]; "
    ) in err
    log = json.loads((tmp_path / "store" / "import.json").read_text())
    damaged = log["imports"][-1]["damaged"]
    assert [d["trajectory"] for d in damaged] == ["traj_02", "traj_03", "traj_04"]
    assert "4.jpg: not a readable image" in damaged[1]["error"]
    assert "expected a dict with 'position' and 'yaw', found list" in damaged[2]["error"]
    # the others keep the split they get without the damaged ones' damage
    import_gnm(tmp_path / "clean", tmp_path / "clean_store", config=config, progress=False)
    clean = EpisodeStore(tmp_path / "clean_store")
    kept = EpisodeStore(tmp_path / "store")
    split_of = {i["episode_id"]: i["split"] for i in clean.infos}
    assert {i["episode_id"]: i["split"] for i in kept.infos} == {
        k: v for k, v in split_of.items() if k.split("/")[1] in ("traj_00", "traj_01", "traj_05")
    }
