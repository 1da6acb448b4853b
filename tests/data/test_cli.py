from __future__ import annotations

import json

import numpy as np
import pytest

from pijepa_trl.cli import main
from pijepa_trl.data.gnm import write_gnm_trajectory
from tests.data.datahelpers import (
    cast_like_dataset,
    cast_mini_dir,
    random_walk,
)


def test_data_import_and_info_cast(tmp_path, capsys):
    cast_mini = cast_mini_dir()
    out = tmp_path / "store"
    imp = ["data", "import", "--format", "cast", str(cast_mini), "--out", str(out)]
    assert main([*imp, "--no-progress"]) == 0
    assert "wrote 10 episodes (229 steps)" in capsys.readouterr().out
    assert main(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 10 and info["steps"] == 229
    assert info["splits"]["train"] == {
        "episodes": 8,
        "steps": 5 * 0 + 22 + 24 + 18 + 31 + 27 + 26 + 20 + 16,
        "placeholder_frames": 18,
        "instructions": 3 + 3 + 2 + 2 + 3 + 2 + 1 + 3,
        "episodes_without_instruction": 0,
        "unique_instructions": 7,
        "behaviours": {},  # CAST has its own language: nothing labelled from poses
    }
    assert info["splits"]["val"]["episodes"] == 2 and info["splits"]["val"]["steps"] == 45
    stats = info["actions"]["local"]
    assert stats["count"] == 184 - 8 and stats["p01"][0] > 0 and len(stats["p99"]) == 4
    assert main(["data", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "train" in text and "placeholder" in text and "p99" in text


def test_data_import_gnm_and_errors(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for k in range(2):
        pose = random_walk(rng, 5)
        write_gnm_trajectory(
            tmp_path / "gnm",
            f"t{k}",
            np.full((5, 10, 12, 3), 90, np.uint8),
            pose[:, :2],
            pose[:, 2],
        )
    args = [
        "data",
        "import",
        "--format",
        "gnm",
        str(tmp_path / "gnm"),
        "--out",
        str(tmp_path / "s"),
    ]
    assert main([*args, "--dataset", "recon", "--image-size", "8", "8", "--no-progress"]) == 0
    assert "wrote 2 episodes (10 steps)" in capsys.readouterr().out
    assert main(["data", "info", str(tmp_path / "s"), "--json", "--no-actions"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["image_shapes"] == [[8, 8, 3]] and info["sources"] == {"recon": 2}
    assert main(["data", "info", str(tmp_path / "nothing")]) == 2  # checked before any work
    assert "not an episode store" in capsys.readouterr().err


def test_data_import_gnm_options_and_bad_values(tmp_path, capsys):
    rng = np.random.default_rng(1)
    for k in range(4):
        pose = random_walk(rng, 12)
        write_gnm_trajectory(
            tmp_path / "gnm",
            f"t{k}",
            np.full((12, 12, 16, 3), 90, np.uint8),
            pose[:, :2],
            pose[:, 2],
        )
    base = ["data", "import", "--format", "gnm", str(tmp_path / "gnm")]
    out = ["--out", str(tmp_path / "s")]
    # refused before any work: one error line, exit status 2, nothing written
    assert main([*base, *out, "--image-size", "0", "8"]) == 2
    assert "image_size: expected a positive int" in capsys.readouterr().err
    # a typo of a few more digits: refused, not met as a 615 GiB allocation mid-import
    assert main([*base, *out, "--image-size", "100000", "100000"]) == 2
    assert "image_size: expected sides of at most 4096 pixels" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
    assert main([*base, *out, "--holdout-fraction", "1.5"]) == 2
    assert "holdout_fraction: expected in (0, 1), found 1.5" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
    assert main([*base, *out, "--holdout-fraction", "0.5", "--image-size", "8", "8"]) == 0
    assert "held out 2 of 4 trajectories as 'val'" in capsys.readouterr().err
    assert main(["data", "info", str(tmp_path / "s"), "--no-actions"]) == 0
    text = capsys.readouterr().out
    assert "starts per labelled behaviour" in text
    assert "val = seeded hold-out (50%, seed 0); instructions labelled from poses" in text
    no_labels = ["--out", str(tmp_path / "s2"), "--no-label-instructions", "--no-progress"]
    assert main([*base, *no_labels, "--resize", "squash"]) == 0
    capsys.readouterr()
    assert main(["data", "info", str(tmp_path / "s2"), "--json", "--no-actions"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["splits"]["train"]["instructions"] == 0


def test_a_source_without_the_dataset_asked_is_refused_before_any_work(tmp_path, capsys):
    """`data import` and the main job read the source's listing first: a folder of the
    other format, an empty one, or dataset names it lacks give one line and exit 2, and
    no output folder is made (before, an exit 1 with a run.log in a new folder)."""
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "README.txt").write_text("not a dataset")
    cast_mini = cast_mini_dir()
    cases = [
        (["--format", "cast"], notes, [], "no TFDS dataset (dataset_info.json)"),
        (["--format", "gnm"], notes, [], "no GNM trajectory found"),
        (["--format", "gnm"], cast_mini, [], "no GNM trajectory found"),
        (["--format", "cast"], cast_mini, ["--datasets", "nope"], "datasets ['nope'] not found"),
    ]
    for k, (fmt, src, extra, expected) in enumerate(cases):
        store = tmp_path / f"store{k}"
        assert main(["data", "import", *fmt, str(src), "--out", str(store), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0], err
        assert not store.exists()
        if not extra:  # the main job imports every dataset of its --data
            run = tmp_path / f"run{k}"
            assert main(["plan", *fmt, "--data", str(src), "--out", str(run)]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and expected in err[0], err
            assert not run.exists()


def test_a_resumed_gnm_import_with_other_settings_is_refused_before_any_work(tmp_path, capsys):
    from tests.data.datahelpers import write_plain_gnm

    gnm = write_plain_gnm(tmp_path / "gnm", trajectories=3, length=8, size=(32, 40))
    args = ["data", "import", str(gnm), "--format", "gnm", "--out", str(tmp_path / "s")]
    args += ["--min-length", "2", "--no-progress"]
    assert main([*args, "--image-size", "16", "16"]) == 0
    assert main([*args, "--image-size", "16", "16"]) == 0  # the same settings resume
    capsys.readouterr()
    assert main([*args, "--image-size", "24", "24"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "image_size: saved=[16, 16] asked=[24, 24]" in err[0], err
    assert main([*args, "--image-size", "16", "16", "--metres-per-step", "0.5"]) == 2
    assert "metres_per_step: saved=" in capsys.readouterr().err


def test_the_main_job_refuses_to_resume_its_import_with_other_frames(tmp_path, capsys):
    """The main job's import stage resumes too: another --image-size on a run whose data/
    holds the source's episodes is refused before any work (it kept the stored frames)."""
    cast_mini = cast_mini_dir()
    run = tmp_path / "run"
    args = ["data", "import", str(cast_mini), "--format", "cast", "--out", str(run / "data")]
    assert main([*args, "--datasets", "cast_counterfactual_dataset", "--no-progress"]) == 0
    capsys.readouterr()
    plan = ["plan", "--smoke", "--format", "cast", "--data", str(cast_mini), "--out", str(run)]
    assert main([*plan, "--image-size", "32"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "image_size: saved=None asked=[32, 32]" in err[0], err
    assert "or delete that one to import again" in err[0]
    assert sorted(p.name for p in run.iterdir()) == ["data"]


@pytest.mark.parametrize("fmt", ["cast", "gnm"])
def test_data_import_skip_damaged_is_one_flag_for_both_formats(tmp_path, fmt, capsys):
    if fmt == "cast":
        src = cast_like_dataset(
            tmp_path / "src", "d", {"train": [3, 3]}, image=8, nan_states=(("train", 0),)
        )
    else:
        src = tmp_path / "src"
        for k in range(2):
            pose = random_walk(np.random.default_rng(k), 5)
            pose[2, 1] = np.nan if k == 0 else pose[2, 1]
            write_gnm_trajectory(
                src, f"t{k}", np.full((5, 8, 8, 3), 90, np.uint8), pose[:, :2], pose[:, 2]
            )
    args = [
        "data",
        "import",
        "--format",
        fmt,
        str(src),
        "--out",
        str(tmp_path / "s"),
        "--no-progress",
    ]
    assert main(args) == 1
    assert f"or the main job's --{fmt}.skip-damaged" in capsys.readouterr().err
    assert main([*args, "--skip-damaged"]) == 0
    out, err = capsys.readouterr()
    assert "wrote 1 episodes" in out and "left out 1 damaged" in err
