import subprocess
import sys

import numpy as np
import pytest

from pijepa_trl.cli import main
from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode
from pijepa_trl.io import atomic_path, atomic_write_json


def test_console_script_help_runs():
    out = subprocess.run(
        [sys.executable, "-m", "pijepa_trl.cli", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "usage: pijepa" in out.stdout


def test_main_without_command_prints_help(capsys):
    assert main([]) == 0
    assert "pijepa" in capsys.readouterr().out


def test_atomic_path_keeps_old_content_on_failure(tmp_path):
    target = tmp_path / "state.json"
    atomic_write_json(target, {"step": 1})
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text('{"step": 2, "trunc')
        raise RuntimeError("interrupted")
    assert target.read_text().strip().startswith("{") and '"step": 1' in target.read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


def make_episode(eid, length=6, split="train"):
    rng = np.random.default_rng(0)
    return Episode(
        eid,
        rng.integers(0, 255, (length, 4, 4, 3), dtype=np.uint8),
        rng.normal(size=(length, 3)),
        ["go forward"],
        split=split,
        source="test",
    )


def test_episode_store_round_trip_and_interrupted_writes(tmp_path):
    write_episode(tmp_path, make_episode("a"))
    write_episode(tmp_path, make_episode("b", split="val"))
    # An interrupted writer leaves at most a hidden temporary folder, never a loadable episode.
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "episodes" / "c") as tmp:
        tmp.mkdir()
        raise RuntimeError("killed")
    store = EpisodeStore(tmp_path)
    assert len(store) == 2 and store.indices("val") == [1]
    ep = store[0]
    np.testing.assert_array_equal(ep.pixels, make_episode("a").pixels)
    assert isinstance(store.pixels(0), np.memmap)
    with pytest.raises(FileExistsError):
        write_episode(tmp_path, make_episode("a"))
    with pytest.raises(IndexError, match="outside"):
        store.frames(0, 4, 9)


def test_episode_validation_messages():
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\)"):
        Episode("x", np.zeros((3, 4, 4), np.uint8), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="3 frames but 2 poses"):
        Episode("x", np.zeros((3, 4, 4, 3), np.uint8), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="split"):
        Episode("x", np.zeros((3, 4, 4, 3), np.uint8), np.zeros((3, 3)), split="dev")


@pytest.mark.parametrize("rank", ["0", "1"])
def test_a_rank_other_than_0_says_its_refusal_only_after_rank_0_had_time_to(
    tmp_path, monkeypatch, capsys, rank
):
    """Under torchrun (the launch itself: tests/world_model/test_torchrun_cli.py)."""
    import pijepa_trl.cli as cli

    waited = []
    monkeypatch.setattr(cli.time, "sleep", waited.append)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", rank)
    bad_value = ["train-wm", "--data", str(tmp_path), "--features", str(tmp_path)]
    bad_value += ["--out", str(tmp_path / "wm"), "--steps", "0"]
    assert main(bad_value) == 2
    with pytest.raises(SystemExit):  # argparse's own refusal
        main(["train-wm", "--nope"])
    err = capsys.readouterr().err
    assert "error: steps: expected a positive int, found 0" in err
    assert "error: the following arguments are required" in err
    assert waited == ([] if rank == "0" else [cli.RANK_0_FIRST_S] * 2)
    assert main(["navworld"]) == 2  # its help: no refusal, nothing held back, no wait
    assert len(waited) == (0 if rank == "0" else 2)
