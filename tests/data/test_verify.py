"""pijepa data verify: every episode checked against what was written; the damaged ones
deleted on request and written back by the generation (or import) run again."""

from __future__ import annotations

import json

import numpy as np

from pijepa_trl.cli import main
from pijepa_trl.data.episodes import EpisodeStore


def _generate(out):
    argv = ["navworld", "generate", "--out", str(out), "--episodes", "12", "--workers", "1"]
    assert main([*argv, "--no-progress"]) == 0


def test_a_whole_store_passes(tmp_path, capsys):
    _generate(tmp_path / "s")
    capsys.readouterr()
    assert main(["data", "verify", str(tmp_path / "s"), "--no-progress"]) == 0
    assert "12 episodes checked, 0 damaged found" in capsys.readouterr().out


def test_damage_of_each_kind_is_found_deleted_on_request_and_written_back(tmp_path, capsys):
    _generate(tmp_path / "s")
    store = EpisodeStore(tmp_path / "s")
    folders = [store.episode_folder(i) for i in (1, 4, 7)]
    written = {store.info(i)["episode_id"]: store.fingerprint(i) for i in (1, 4, 7)}
    pose = np.load(folders[0] / "pose.npy")
    pose[2, 1] = np.inf
    np.save(folders[0] / "pose.npy", pose)
    pixels = np.load(folders[1] / "pixels.npy")
    pixels[0, 0, 0, 0] ^= 1  # one bit of one frame: only the fingerprint sees it
    np.save(folders[1] / "pixels.npy", pixels)
    (folders[2] / "placeholder.npy").write_bytes(b"")
    capsys.readouterr()

    argv = ["data", "verify", str(tmp_path / "s"), "--no-progress"]
    assert main([*argv, "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert [d["folder"] for d in report["damaged"]] == [str(f) for f in folders]
    problems = [d["problem"] for d in report["damaged"]]
    assert problems[0] == "pose.npy holds NaN/inf at 1 step(s), the first [2]"
    assert problems[1] == "its frames, poses or placeholder flags differ from what was written"
    assert problems[2].startswith("placeholder.npy is damaged or missing")
    assert all(f.is_dir() for f in folders) and not report["deleted"]  # only on request

    assert main([*argv, "--delete-damaged"]) == 1
    assert "12 episodes checked, 3 damaged deleted" in capsys.readouterr().out
    assert not any(f.exists() for f in folders) and len(EpisodeStore(tmp_path / "s")) == 9
    _generate(tmp_path / "s")  # resumes: writes the missing ones
    assert main(argv) == 0
    store = EpisodeStore(tmp_path / "s")
    for episode_id, fingerprint in written.items():  # the same episodes as before
        assert store.fingerprint(store.index_of(episode_id)) == fingerprint
