"""The episode store's index: created, trusted only when fresh, repaired when stale."""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from pijepa_trl.data import episodes as episodes_module
from pijepa_trl.data import store_index
from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode
from pijepa_trl.data.store_index import INDEX_FILE, open_index, rebuild_index

# Files opened by this process while _OPENED is a list (an audit hook cannot be removed,
# so it stays installed and does nothing outside `count_opens`).
_OPENED: list[str] | None = None


def _audit(event: str, args: tuple) -> None:
    if _OPENED is not None and event == "open" and isinstance(args[0], (str, bytes, os.PathLike)):
        _OPENED.append(os.fsdecode(args[0]))


sys.addaudithook(_audit)


@contextmanager
def count_opens():
    """Collect the paths of every file opened inside the block."""
    global _OPENED
    _OPENED = []
    try:
        yield _OPENED
    finally:
        _OPENED = None


def _episode(k: int, length: int = 4, split: str = "train") -> Episode:
    rng = np.random.default_rng(k)
    return Episode(
        f"ep{k:03d}",
        rng.integers(0, 255, (length, 2, 2, 3), dtype=np.uint8),
        np.cumsum(rng.normal(size=(length, 3)), 0),
        [f"instr {k}", f"alt {k}"],
        split=split,
        source="synthetic",
        metadata={"behaviour": "forward", "group": k // 2},
    )


def _write(root: Path, ks, **kw) -> None:
    for k in ks:
        write_episode(root, _episode(k, length=3 + k % 4, split=("train", "val", "test")[k % 3]))


def _episode_jsons(root: Path) -> list[dict]:
    folders = sorted(
        p
        for p in (root / "episodes").iterdir()
        if not p.name.startswith(".") and (p / "episode.json").exists()
    )
    return [json.loads((f / "episode.json").read_text()) for f in folders]


def _check_matches_disk(store: EpisodeStore) -> None:
    """Everything the store answers equals what a reader of every episode.json would get."""
    truth = _episode_jsons(store.root)
    assert [store.info(i) for i in range(len(store))] == truth
    assert list(store.lengths()) == [t["length"] for t in truth]
    for split in ("train", "val", "test"):
        assert store.indices(split) == [i for i, t in enumerate(truth) if t["split"] == split]
    for i, t in enumerate(truth):
        assert store.index_of(t["episode_id"]) == i
        assert store.pose(i).shape == (t["length"], 3)


def _index_lines(root: Path) -> list[str]:
    return (root / INDEX_FILE).read_text().splitlines()


def test_write_episode_creates_and_appends_the_index(tmp_path):
    _write(tmp_path, range(5))
    lines = _index_lines(tmp_path)
    assert json.loads(lines[0]) == {"format": store_index.INDEX_FORMAT}
    assert len(lines) == 6
    heads = [json.loads(line.split("\t")[0]) for line in lines[1:]]
    bodies = [json.loads(line.split("\t")[1]) for line in lines[1:]]
    assert bodies == _episode_jsons(tmp_path)
    for h, info in zip(heads, bodies):
        assert h["inode"] == os.stat(tmp_path / "episodes" / h["folder"]).st_ino
        assert (h["episode_id"], h["length"], h["split"]) == (
            info["episode_id"],
            info["length"],
            info["split"],
        )
    store = EpisodeStore(tmp_path)
    assert (store.index_stats.indexed, store.index_stats.read) == (5, 0)
    assert not store.index_stats.rewritten
    _check_matches_disk(store)


def test_fresh_index_opens_without_reading_any_episode_json(tmp_path, monkeypatch):
    _write(tmp_path, range(6))
    calls = []
    monkeypatch.setattr(store_index, "_read_info", lambda f: calls.append(f))
    with count_opens() as opened:
        store = EpisodeStore(tmp_path)
    assert calls == []
    assert sorted(Path(p).name for p in opened) == [INDEX_FILE, "store.json"]
    assert len(store) == 6


def test_store_without_index_is_indexed_on_first_open(tmp_path):
    _write(tmp_path, range(4))
    (tmp_path / INDEX_FILE).unlink()
    first = EpisodeStore(tmp_path)
    assert (first.index_stats.read, first.index_stats.rewritten) == (4, True)
    second = EpisodeStore(tmp_path)
    assert (second.index_stats.indexed, second.index_stats.read) == (4, 0)
    _check_matches_disk(second)


def test_episode_added_behind_the_index_is_read_and_indexed(tmp_path):
    _write(tmp_path, range(3))
    other = tmp_path / "other"
    _write(other, [7])
    shutil.copytree(other / "episodes" / "ep007", tmp_path / "episodes" / "ep007")
    store = EpisodeStore(tmp_path)
    st = store.index_stats
    assert (len(store), st.indexed, st.read, st.rewritten) == (4, 3, 1, True)
    _check_matches_disk(store)
    assert EpisodeStore(tmp_path).index_stats.read == 0


def test_episode_removed_behind_the_index_is_dropped(tmp_path):
    _write(tmp_path, range(4))
    shutil.rmtree(tmp_path / "episodes" / "ep001")
    store = EpisodeStore(tmp_path)
    st = store.index_stats
    assert (len(store), st.dropped, st.read, st.rewritten) == (3, 1, 0, True)
    assert "ep001" not in [store.info(i)["episode_id"] for i in range(len(store))]
    _check_matches_disk(store)
    assert len(_index_lines(tmp_path)) == 4


def test_episode_replaced_behind_the_index_is_detected_by_inode(tmp_path):
    _write(tmp_path, range(3))
    # Rewrite ep001 with another length, as write_episode would, but without the index line.
    other = tmp_path / "other"
    write_episode(other, _episode(1, length=9))
    ep_dir = tmp_path / "episodes"
    # New folder in before the old one goes (else ext4 may hand the freed inode straight back).
    shutil.copytree(other / "episodes" / "ep001", ep_dir / ".new")
    os.replace(ep_dir / "ep001", ep_dir / ".old")
    os.replace(ep_dir / ".new", ep_dir / "ep001")
    shutil.rmtree(ep_dir / ".old")
    store = EpisodeStore(tmp_path)
    assert store.index_stats.read == 1
    assert store.info(1)["length"] == 9
    _check_matches_disk(store)


def test_copied_store_is_reindexed_once(tmp_path):
    _write(tmp_path / "a", range(3))
    shutil.copytree(tmp_path / "a", tmp_path / "b")  # new inodes: the index no longer vouches
    first = EpisodeStore(tmp_path / "b")
    assert (first.index_stats.read, first.index_stats.rewritten) == (3, True)
    _check_matches_disk(first)
    assert EpisodeStore(tmp_path / "b").index_stats.read == 0


def test_overwrite_appends_and_the_last_line_wins(tmp_path):
    _write(tmp_path, range(3))
    write_episode(tmp_path, _episode(1, length=11), overwrite=True)
    assert len(_index_lines(tmp_path)) == 5  # header + 3 + the overwrite
    store = EpisodeStore(tmp_path)
    assert (store.index_stats.read, store.info(1)["length"]) == (0, 11)
    assert store.index_stats.rewritten  # compacted: the superseded line is gone
    assert len(_index_lines(tmp_path)) == 4
    _check_matches_disk(store)


@pytest.mark.parametrize(
    "damage",
    ["garbage_line", "torn_append", "truncated", "binary", "other_format", "wrong_schema"],
)
def test_corrupt_index_is_ignored_where_broken_and_rebuilt(tmp_path, damage):
    _write(tmp_path, range(4))
    path = tmp_path / INDEX_FILE
    text = path.read_text()
    if damage == "garbage_line":
        path.write_text(text + "{not json\n")
    elif damage == "torn_append":
        # A crash mid-append, then another writer appends onto the torn line.
        path.write_text(text[: len(text) - 20])
        _write(tmp_path, [5])
    elif damage == "truncated":
        path.write_text(text[: len(text) // 2])
    elif damage == "binary":
        path.write_bytes(b"\xff\xfe\x00garbage")
    elif damage == "other_format":
        path.write_text(json.dumps({"format": "pijepa_trl.episodes.index/999"}) + "\n" + text)
    else:
        path.write_text(text + json.dumps({"folder": "ep000", "inode": "x", "info": {}}) + "\n")
    store = EpisodeStore(tmp_path)
    st = store.index_stats
    assert st.corrupt >= 1 and st.rewritten
    _check_matches_disk(store)
    again = EpisodeStore(tmp_path)
    assert (again.index_stats.read, again.index_stats.corrupt) == (0, 0)
    assert again.index_stats.indexed == len(again)


def test_crash_inside_write_keeps_written_episodes(tmp_path, monkeypatch):
    _write(tmp_path, range(3))
    real_save = np.save

    def failing_save(path, arr):
        if "pose" in str(path):
            raise OSError("disk full")
        real_save(path, arr)

    monkeypatch.setattr(episodes_module.np, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        write_episode(tmp_path, _episode(9))
    monkeypatch.undo()
    store = EpisodeStore(tmp_path)
    assert (len(store), store.index_stats.read, store.index_stats.rewritten) == (3, 0, False)
    _check_matches_disk(store)


def test_crash_between_rename_and_index_append_is_repaired(tmp_path, monkeypatch):
    _write(tmp_path, range(2))
    monkeypatch.setattr(episodes_module, "append_entry", lambda *a, **k: None)
    _write(tmp_path, [2, 3])
    monkeypatch.undo()
    store = EpisodeStore(tmp_path)
    assert (len(store), store.index_stats.read) == (4, 2)
    _check_matches_disk(store)


def test_unwritable_index_still_opens(tmp_path, monkeypatch):
    _write(tmp_path, range(3))
    (tmp_path / INDEX_FILE).unlink()

    def refuse(*args, **kwargs):
        raise PermissionError("read-only file system")

    monkeypatch.setattr(store_index, "atomic_write_text", refuse)
    store = EpisodeStore(tmp_path)
    assert (len(store), store.index_stats.read, store.index_stats.rewritten) == (3, 3, False)
    _check_matches_disk(store)


def test_folder_without_episode_json_is_skipped_and_not_indexed(tmp_path):
    _write(tmp_path, range(2))
    (tmp_path / "episodes" / "half_copied").mkdir()
    (tmp_path / "episodes" / ".tmp-ep009-x").mkdir()
    store = EpisodeStore(tmp_path)
    assert (len(store), store.index_stats.incomplete, store.index_stats.rewritten) == (2, 1, False)
    _check_matches_disk(store)


def test_rebuild_index_rereads_episode_json_edited_in_place(tmp_path):
    _write(tmp_path, range(2))
    path = tmp_path / "episodes" / "ep000" / "episode.json"
    info = json.loads(path.read_text())
    info["instructions"] = ["edited by hand"]
    path.write_text(json.dumps(info))
    assert EpisodeStore(tmp_path).info(0)["instructions"] != ["edited by hand"]  # documented
    assert rebuild_index(tmp_path).read == 2
    assert EpisodeStore(tmp_path).info(0)["instructions"] == ["edited by hand"]


def test_empty_store_and_missing_episodes_folder(tmp_path):
    store_json = {"format": episodes_module.STORE_FORMAT}
    (tmp_path / "store.json").write_text(json.dumps(store_json))
    store = EpisodeStore(tmp_path)
    assert len(store) == 0 and store.lengths().shape == (0,)
    assert not (tmp_path / INDEX_FILE).exists()


def _writer(root: str, ks: list[int]) -> None:
    _write(Path(root), ks)


def test_concurrent_writers_all_land_in_the_index(tmp_path):
    ctx = multiprocessing.get_context("fork")
    procs = [
        ctx.Process(target=_writer, args=(str(tmp_path), list(range(j, 40, 2)))) for j in (0, 1)
    ]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    lines = _index_lines(tmp_path)
    assert sum(1 for line in lines if '"format"' in line and '"folder"' not in line) >= 1
    store = EpisodeStore(tmp_path)
    assert (len(store), store.index_stats.indexed, store.index_stats.read) == (40, 40, 0)
    _check_matches_disk(store)


def test_twenty_thousand_entries_open_from_two_file_reads(tmp_path, monkeypatch):
    """Scale check on empty episode folders: the listing and one index file, nothing else."""
    n = 20_000
    ep_dir = tmp_path / "episodes"
    ep_dir.mkdir()
    names = [f"navworld-{k:06d}" for k in range(n)]
    for name in names:
        (ep_dir / name).mkdir()
    (tmp_path / "store.json").write_text(json.dumps({"format": episodes_module.STORE_FORMAT}))
    with os.scandir(ep_dir) as it:
        inode = {e.name: e.inode() for e in it}
    infos = [
        {
            "episode_id": name,
            "length": 5 + k % 7,
            "split": ("train", "val", "test")[k % 3],
            "instructions": ["go forward"],
            "source": "navworld",
            "metadata": {"group": k // 4},
        }
        for k, name in enumerate(names)
    ]
    # Written in shuffled order: the store order is the folder order, not the index order.
    lines = [
        store_index._entry_line(
            names[k],
            inode[names[k]],
            names[k],
            infos[k]["length"],
            infos[k]["split"],
            json.dumps(infos[k]),
        )
        for k in np.random.default_rng(0).permutation(n)
    ]
    (tmp_path / INDEX_FILE).write_text(store_index._HEADER + "".join(lines))
    loads = []
    real_loads = json.loads
    monkeypatch.setattr(json, "loads", lambda *a, **k: loads.append(1) or real_loads(*a, **k))
    calls = []
    monkeypatch.setattr(store_index, "_read_info", lambda f: calls.append(f))
    with count_opens() as opened:
        store = EpisodeStore(tmp_path)
    assert calls == []
    assert len(opened) == 2
    assert len(loads) == 2  # store.json, then every index head at once; no info parsed yet
    assert len(store) == n and store.index_stats.indexed == n
    assert not store.index_stats.rewritten
    assert list(store.lengths()[:8]) == [5, 6, 7, 8, 9, 10, 11, 5]
    assert store.indices("val")[:3] == [1, 4, 7]
    assert store.info(n - 1) == infos[n - 1]
    assert store.index_of(names[12345]) == 12345


def test_open_index_returns_sorted_folders(tmp_path):
    _write(tmp_path, [3, 1, 2])
    names, infos, stats = open_index(tmp_path)
    assert names == ["ep001", "ep002", "ep003"]
    assert [i["episode_id"] for i in infos] == names
    assert stats.indexed == 3


def test_infos_are_parsed_lazily_and_fall_back_to_episode_json(tmp_path, monkeypatch, caplog):
    _write(tmp_path, range(3))
    path = tmp_path / INDEX_FILE
    lines = path.read_text().splitlines(keepends=True)
    head, body = lines[2].rstrip("\n").split("\t")
    lines[2] = head + "\t" + "#" * len(body) + "\n"  # unparsable info of the right length
    path.write_text("".join(lines))
    store = EpisodeStore(tmp_path)
    assert (store.index_stats.indexed, store.index_stats.corrupt) == (3, 0)
    assert store.episode_ids() == ["ep000", "ep001", "ep002"]
    assert [type(x) for x in store._infos._items] == [str, str, str]
    with caplog.at_level("WARNING"):
        assert store.info(1) == _episode_jsons(tmp_path)[1]
    assert "bad index entry" in caplog.text
    assert [type(x) for x in store._infos._items] == [str, dict, str]
    assert store.infos[-1] == _episode_jsons(tmp_path)[2]
    assert store.infos[0:2] == _episode_jsons(tmp_path)[0:2]
    with pytest.raises(IndexError):
        store.info(3)


def test_index_head_disagreeing_with_its_info_is_a_clear_error(tmp_path):
    _write(tmp_path, range(2))
    path = tmp_path / INDEX_FILE
    path.write_text(path.read_text().replace('"length":3,', '"length":30,', 1))
    store = EpisodeStore(tmp_path)
    assert store.lengths()[0] == 30  # the head is trusted at opening ...
    with pytest.raises(ValueError, match="rebuild_index"):
        store.info(0)  # ... and caught when the info is read
    rebuild_index(tmp_path)
    _check_matches_disk(EpisodeStore(tmp_path))
