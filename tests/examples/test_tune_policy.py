"""examples/tune_policy.py: arguments checked before any work, and its table."""

import json

import pytest

from tests.examples import load_example


def _example():
    return load_example("tune_policy")


@pytest.mark.parametrize(
    "args, message",
    [
        (["--guidance", "-1"], "--guidance: expected finite weights >= 0"),
        (["--policy", "no-equals-sign"], "expected NAME=PATH, found 'no-equals-sign'"),
        (["--episodes", "1"], "--episodes: expected >= 2, found 1"),
        (["--variance", "fixed"], "invalid choice: 'fixed'"),
        (["--tuning-seed", "-3"], "--tuning-seed: expected a generator seed >= 0, found -3"),
        (["--json", "{out}"], "--json: expected a file path, found the folder"),
        (["--threads", "0"], "--threads: expected none or 1 to"),
        (["--threads", "100000"], "--threads: expected none or 1 to"),
    ],
)
def test_bad_arguments_are_refused_before_any_work(tmp_path, capsys, args, message):
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(SystemExit) as stop:
        _example().main(["--out", str(tmp_path), *[a.format(out=tmp_path) for a in args]])
    assert stop.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "tuning").exists()


def test_a_policy_folder_without_a_checkpoint_is_one_error_line(tmp_path, capsys):
    from pijepa_trl.configuration import write_config
    from pijepa_trl.evaluation.config import PlanCastConfig

    write_config(tmp_path, {"plan": PlanCastConfig(out=str(tmp_path))})
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as stop:  # was a FileNotFoundError's traceback
        _example().main(
            ["--out", str(tmp_path), "--no-run-policy", "--policy", f"x={tmp_path}/empty"]
        )
    assert stop.value.code == 2
    assert f"no checkpoint at {tmp_path}/empty/checkpoint.pt" in capsys.readouterr().err
    assert not (tmp_path / "tuning").exists()


def test_a_folder_without_a_run_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        _example().main(["--out", str(tmp_path)])
    assert stop.value.code == 2
    assert "expected a finished plan_cast run (config.json)" in capsys.readouterr().err


def test_table_has_a_row_per_behaviour_and_a_column_per_variant():
    def row(behaviour, accuracy):
        return {
            "behaviour": behaviour,
            "accuracy": accuracy,
            "accuracy_low": accuracy - 0.1,
            "accuracy_high": min(1.0, accuracy + 0.1),
            "episodes": 12,
        }

    results = {
        "run": [row("follow_wall_left", 0.64), row("stop", 1.0)],
        "guided, guidance 2": [row("follow_wall_left", 0.83), row("stop", 0.997)],
    }
    text = _example().table(results)
    lines = text.splitlines()
    assert lines[0] == "| behaviour | episodes | run | guided, guidance 2 |"
    assert lines[2] == "| follow_wall_left | 12 | 0.640 [0.54, 0.74] | 0.830 [0.73, 0.93] |"
    assert lines[3] == "| stop | 12 | 1.000 [0.90, 1.00] | 0.997 [0.90, 1.00] |"
    json.dumps(results)  # what --json writes


def test_each_tuning_size_keeps_a_store_of_its_own():
    """The planners' default (256 episodes) and the policy's (2048) used to share one folder,
    so whichever ran second was refused by the other's store."""
    from pathlib import Path

    from pijepa_trl.evaluation.tuning import tuning_root

    run = Path("runs/x")
    small, large = (tuning_root(run, seed=7, episodes=n) for n in (256, 2048))
    assert small != large and small.parent == large.parent == run / "tuning" / "seed-7"
    assert tuning_root(run, seed=21, episodes=256).parent.name == "seed-21"
