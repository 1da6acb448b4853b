"""A folder given with the wrong --format (or none) is refused with the format that reads it."""

from __future__ import annotations

import numpy as np
import pytest

from pijepa_trl.cli import main
from pijepa_trl.data.episodes import Episode, write_episode
from pijepa_trl.data.gnm import write_gnm_trajectory
from pijepa_trl.data.kinds import format_hint, source_kind
from tests.data.datahelpers import cast_like_dataset, cast_mini_dir


@pytest.fixture
def sources(tmp_path):
    write_gnm_trajectory(
        tmp_path / "gnm", "t0", np.zeros((3, 8, 8, 3), np.uint8), np.zeros((3, 2)), np.zeros(3)
    )
    write_episode(
        tmp_path / "store", Episode("e0", np.zeros((3, 8, 8, 3), np.uint8), np.zeros((3, 3)))
    )
    cast_like_dataset(tmp_path / "mixture", "d", {"train": [3]}, image=8)
    (tmp_path / "empty").mkdir()
    return tmp_path


def test_source_kind_tells_every_folder_from_its_listing(sources):
    assert source_kind(sources / "gnm") == "gnm"
    assert source_kind(sources / "store") == "store"
    assert source_kind(sources / "mixture") == "cast"  # a folder of datasets
    assert source_kind(sources / "mixture" / "d") == "cast"  # a dataset of version folders
    assert source_kind(cast_mini_dir()) == "cast"
    assert source_kind(sources / "empty") is None and source_kind(sources / "nowhere") is None
    assert (
        format_hint(sources / "gnm", "gnm") == "" and format_hint(sources / "empty", "cast") == ""
    )
    (sources / "run").mkdir()
    (sources / "store").rename(sources / "run" / "data")  # a main-job run's folder
    hint = format_hint(sources / "run", "store")
    assert hint == f"; it holds a run whose episode store is {sources / 'run' / 'data'}"


@pytest.mark.parametrize(
    "folder, argv, says",
    [
        ("gnm", [], "not an episode store (no store.json); it holds GNM trajectories"),
        ("mixture", ["--format", "gnm"], "it holds a CAST / TFDS dataset (dataset_info.json): "),
        ("gnm", ["--format", "cast"], "give the main job --format gnm"),
        ("store", ["--format", "cast"], "it is an episode store (store.json): read it as it is"),
    ],
)
def test_the_main_job_names_the_format_a_source_needs(sources, folder, argv, says, capsys):
    out = sources / "run"
    code = main(["plan", "--data", str(sources / folder), *argv, "--smoke", "--out", str(out)])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err
    assert not out.exists()


def test_data_import_and_the_trainings_name_it_too(sources, capsys):
    argv = [
        "data",
        "import",
        str(sources / "store"),
        "--format",
        "gnm",
        "--out",
        str(sources / "s"),
    ]
    assert main(argv) == 2
    assert "it is an episode store (store.json)" in capsys.readouterr().err
    argv = ["train-wm", "--data", str(sources / "gnm"), "--features", str(sources / "c")]
    assert main([*argv, "--out", str(sources / "wm")]) == 2
    assert "import the folder with `pijepa data import --format gnm`" in capsys.readouterr().err
