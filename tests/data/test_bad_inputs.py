"""Bad inputs found by probes: each is an error that names what was expected and found."""

from __future__ import annotations

import json
import shutil

import pytest

from pijepa_trl.data.cast import import_cast
from pijepa_trl.data.tfrecord import TFRecordError, write_records
from tests.data.datahelpers import cast_like_dataset


def _set_shard_lengths(folder, split, lengths):
    path = folder / "dataset_info.json"
    info = json.loads(path.read_text())
    for s in info["splits"]:
        if s["name"] == split:
            s["shardLengths"] = [str(n) for n in lengths]
    path.write_text(json.dumps(info))


def test_short_shard_is_an_error_naming_file_and_counts(tmp_path):
    src = cast_like_dataset(tmp_path / "src", "d", {"train": [3, 3, 3, 3]}, image=8, shards=2)
    _set_shard_lengths(src, "train", [2, 3])  # shard 1 holds 2 episodes, info says 3
    with pytest.raises(
        TFRecordError, match=r"shard 1 of split 'train' holds 2 episode\(s\) but"
    ) as e:
        import_cast(src, tmp_path / "store", progress=False)
    assert "d-train.tfrecord-00001-of-00002" in str(e.value) and "records 3" in str(e.value)


def test_empty_shard_is_an_error(tmp_path):
    src = cast_like_dataset(tmp_path / "src", "d", {"train": [3, 3]}, image=8, shards=2)
    write_records(src / "d-train.tfrecord-00000-of-00002", [])  # emptied by a failed copy
    with pytest.raises(TFRecordError, match=r"shard 0 of split 'train' holds 0 episode\(s\) but"):
        import_cast(src, tmp_path / "store", progress=False)


def test_mixture_folder_without_dataset_info_is_an_error(tmp_path):
    root = tmp_path / "cast"
    cast_like_dataset(root, "cast_filtered_dataset", {"train": [3]}, image=8)
    broken = root / "atomic_forward_dataset" / "1.0.0"
    broken.mkdir(parents=True)  # a download that never finished: shards, no dataset_info.json
    (broken / "atomic_forward_dataset-train.tfrecord-00000-of-00001").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="without dataset_info.json.*atomic_forward"):
        import_cast(root, tmp_path / "store", progress=False)
    # Naming the complete datasets explicitly is allowed.
    report = import_cast(
        root, tmp_path / "store", datasets=["cast_filtered_dataset"], progress=False
    )
    assert report.written == 1
    hidden = root / ".cache"
    hidden.mkdir()
    (broken.parent).rename(tmp_path / "moved")
    assert import_cast(root, tmp_path / "store2", progress=False).written == 1


def test_import_that_finds_no_episode_is_an_error(tmp_path):
    src = cast_like_dataset(tmp_path / "src", "d", {"train": []}, image=8)
    with pytest.raises(ValueError, match="found no episode"):
        import_cast(src, tmp_path / "store", progress=False)


def test_damaged_json_and_pickle_name_the_file(tmp_path):
    import numpy as np

    from pijepa_trl.data.episodes import EpisodeStore
    from pijepa_trl.data.gnm import import_gnm, load_traj_data, write_gnm_trajectory
    from pijepa_trl.data.rlds import RLDSDataset

    src = cast_like_dataset(tmp_path / "src", "d", {"train": [3]}, image=8)
    (src / "dataset_info.json").write_text('{"name": "d", "splits": [')  # cut short
    with pytest.raises(ValueError, match=r"dataset_info.json: not valid JSON"):
        RLDSDataset(src)
    folder = write_gnm_trajectory(
        tmp_path / "gnm", "t", np.zeros((3, 8, 8, 3), np.uint8), np.zeros((3, 2)), np.zeros(3)
    )
    raw = (folder / "traj_data.pkl").read_bytes()
    (folder / "traj_data.pkl").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match=r"traj_data.pkl: not a readable traj_data.pkl"):
        load_traj_data(folder / "traj_data.pkl")
    (tmp_path / "store").mkdir()
    (tmp_path / "store" / "store.json").write_text("{")
    with pytest.raises(ValueError, match=r"store.json: not valid JSON"):
        EpisodeStore(tmp_path / "store")
    with pytest.raises(ValueError, match=r"store.json: not valid JSON"):
        import_gnm(tmp_path / "gnm", tmp_path / "store", progress=False)


def test_short_gnm_trajectories_are_reported_not_dropped_silently(tmp_path, capsys):
    import numpy as np

    from pijepa_trl.data.gnm import import_gnm, write_gnm_trajectory

    for name, n in (("long", 6), ("one", 1)):
        write_gnm_trajectory(
            tmp_path / "gnm", name, np.zeros((n, 8, 8, 3), np.uint8), np.zeros((n, 2)), np.zeros(n)
        )
    report = import_gnm(tmp_path / "gnm", tmp_path / "store")
    assert report.written == 1
    assert "left out 1 trajectory(ies) shorter than min_length=2 steps: ['one']" in (
        capsys.readouterr().err
    )
    log = json.loads((tmp_path / "store" / "import.json").read_text())
    assert log["imports"][-1]["too_short"] == ["one"]


def test_resumed_import_refuses_other_content_under_the_same_ids(tmp_path):
    from pijepa_trl.data.gnm import GNMConfig, import_gnm
    from tests.data.datahelpers import write_plain_gnm

    write_plain_gnm(tmp_path / "a", trajectories=2, length=4, size=(16, 16), seed=0)
    write_plain_gnm(tmp_path / "b", trajectories=2, length=4, size=(16, 16), seed=1)
    assert import_gnm(tmp_path / "a", tmp_path / "s", progress=False).written == 2
    assert import_gnm(tmp_path / "a", tmp_path / "s", progress=False).skipped == 2  # resume
    with pytest.raises(ValueError, match="already in the store with other frames or poses"):
        import_gnm(tmp_path / "b", tmp_path / "s", progress=False)  # same names, other data
    report = import_gnm(tmp_path / "b", tmp_path / "s", overwrite=True, progress=False)
    assert report.written == 2
    with pytest.raises(ValueError, match="these subfolders hold trajectories: \\['a', 'b'\\]"):
        import_gnm(tmp_path, tmp_path / "s2", config=GNMConfig(), progress=False)


def test_resumed_import_with_other_options_is_refused(tmp_path):
    from pijepa_trl.data.gnm import GNMConfig, import_gnm
    from tests.data.datahelpers import write_plain_gnm

    write_plain_gnm(tmp_path / "a", trajectories=4, length=10, size=(16, 16))
    import_gnm(tmp_path / "a", tmp_path / "s", progress=False)
    # refused before any episode is read (import.json); each episode's own check is below
    with pytest.raises(ValueError, match=r"other settings \(labels: saved=\{'adjust_deg'"):
        import_gnm(
            tmp_path / "a",
            tmp_path / "s",
            config=GNMConfig(label_instructions=False),
            progress=False,
        )
    # the same trajectories from another folder: each episode's own check refuses them
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    with pytest.raises(ValueError, match="other instructions, metadata"):
        import_gnm(
            tmp_path / "b",
            tmp_path / "s",
            config=GNMConfig(label_instructions=False),
            progress=False,
        )


def test_unrelated_folders_beside_cast_datasets_are_ignored(tmp_path):
    root = tmp_path / "tfds_data_dir"
    cast_like_dataset(root, "cast_filtered_dataset", {"train": [3]}, image=8)
    (root / "downloads" / "extracted").mkdir(parents=True)  # TFDS's own folder
    (root / "downloads" / "cast.tar.gz").write_bytes(b"x")
    assert import_cast(root, tmp_path / "store", progress=False).written == 1


def test_shards_not_listed_in_dataset_info_are_an_error(tmp_path):
    src = cast_like_dataset(tmp_path / "src", "d", {"train": [3, 3]}, image=8, shards=1)
    stray = src / "d-train.tfrecord-00001-of-00002"  # left over from another build
    stray.write_bytes((src / "d-train.tfrecord-00000-of-00001").read_bytes())
    with pytest.raises(ValueError, match=r"1 shard file\(s\) that dataset_info.json does not list"):
        import_cast(src, tmp_path / "store", progress=False)


def test_requested_split_that_no_dataset_has_is_an_error(tmp_path):
    src = cast_like_dataset(tmp_path / "src", "d", {"train": [3], "val": [3]}, image=8)
    with pytest.raises(ValueError, match=r"splits \['validation'\] are in no dataset"):
        import_cast(src, tmp_path / "store", splits=["train", "validation"], progress=False)
    assert import_cast(src, tmp_path / "store", splits=["val"], progress=False).written == 1


def test_a_damaged_episode_array_names_the_episode_and_the_repair(tmp_path):
    """An episode's pixels cut short (from outside: stores are written atomically) is named
    when read; deleting its folder and importing again writes it back."""
    import numpy as np

    from pijepa_trl.data.episodes import EpisodeStore

    src = cast_like_dataset(tmp_path / "src", "d", {"train": [3, 3]}, image=8, shards=1)
    import_cast(src, tmp_path / "store", progress=False)
    store = EpisodeStore(tmp_path / "store")
    good = np.array(store.pixels(0))
    folder = tmp_path / "store" / "episodes" / store._names[0]
    path = folder / "pixels.npy"
    path.write_bytes(path.read_bytes()[:90])
    with pytest.raises(ValueError, match=r"pixels.npy of episode .* is damaged") as e:
        EpisodeStore(tmp_path / "store").pixels(0)
    assert f"delete {folder}" in str(e.value)
    import shutil

    shutil.rmtree(folder)
    import_cast(src, tmp_path / "store", progress=False)
    np.testing.assert_array_equal(EpisodeStore(tmp_path / "store").pixels(0), good)


def test_a_cast_episode_with_nan_states_stops_the_import_or_is_left_out_and_listed(
    tmp_path, capsys
):
    from pijepa_trl.data.cast import CastConfig
    from pijepa_trl.data.episodes import EpisodeStore

    src = cast_like_dataset(
        tmp_path / "src", "d", {"train": [3, 3, 3]}, image=8, nan_states=(("train", 1),)
    )
    with pytest.raises(ValueError, match=r"pose holds NaN/inf at steps \[1\] \(set skip_damaged"):
        import_cast(src, tmp_path / "store", progress=False)
    assert len(EpisodeStore(tmp_path / "store")) == 1  # the one before it stays
    config = CastConfig(skip_damaged=True)
    report = import_cast(src, tmp_path / "store", config=config, progress=False)
    assert (report.written, report.skipped) == (1, 1)
    assert "left out 1 damaged episode (skip_damaged): " in capsys.readouterr().err
    (entry,) = json.loads((tmp_path / "store" / "import.json").read_text())["imports"][-1][
        "damaged"
    ]
    shard, offset = entry["episode"].split("@")  # where the record starts
    assert shard.endswith("d-train.tfrecord-00000-of-00001") and int(offset) > 0
    assert (
        entry["error"] == f"{shard}@{offset}: episode 'd/train_1': pose holds NaN/inf at steps [1]"
    )
    ids = [i["episode_id"] for i in EpisodeStore(tmp_path / "store").infos]
    assert ids == ["d/train_0", "d/train_2"]
