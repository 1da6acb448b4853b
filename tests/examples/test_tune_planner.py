"""The tuning worlds are rendered like the run's own store."""

import pytest

from pijepa_trl.navworld import generate_dataset, generator_config_of
from tests.examples import load_example


def _example():
    return load_example("tune_planner")


def test_tuning_store_takes_the_runs_camera_under_its_own_seed(tmp_path):
    run_store = tmp_path / "run" / "data"
    generate_dataset(
        run_store, episodes=2, seed=0, resolution=32, fov_deg=120.0, progress=False, workers=1
    )
    root = _example().tuning_store(
        tmp_path / "run", seed=7, episodes=2, progress=False, like=run_store
    )
    made = generator_config_of(root)
    assert (made.seed, made.episodes) == (7, 2)
    assert (made.fov_deg, made.resolution) == (120.0, 32)
    run = generator_config_of(run_store).to_dict()
    tuned = made.to_dict()
    for config in (run, tuned):
        del config["seed"]
    assert tuned == run
    # a store that NavWorld did not generate (an import): the generator's defaults
    other = _example().tuning_store(
        tmp_path / "cast", seed=7, episodes=2, progress=False, like=tmp_path / "cast" / "data"
    )
    assert generator_config_of(other).fov_deg == 90.0


def test_a_bad_policy_variance_is_refused_before_any_work(tmp_path, capsys):
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(SystemExit) as stop:
        _example().main(["--out", str(tmp_path), "--policy-variance", "fixed"])
    assert stop.value.code == 2
    assert "invalid choice: 'fixed'" in capsys.readouterr().err
    assert not (tmp_path / "tuning").exists()
