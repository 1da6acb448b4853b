"""The closed-loop ceiling's perfect cost: the env's success test on each candidate's poses."""

import math

import pytest
import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.navworld import NavWorldEnv
from pijepa_trl.navworld.env import MAX_STEP, kinematic_action_normalizer
from tests.examples import load_example
from tests.world_model.conftest import make_predictor


def _example():
    return load_example("closed_loop_ceiling")


def test_true_pose_score_is_the_success_test_at_the_last_or_the_best_step():
    example = _example()
    normalizer = kinematic_action_normalizer()
    poses = example.CandidatePoses(normalizer)
    env = NavWorldEnv(normalizer=normalizer, batch_size=1)
    step = 0.9 * MAX_STEP
    # from (1, 2) facing +y, the goal is 3 steps straight ahead
    start = torch.tensor([[1.0, 2.0, math.pi / 2]])
    goal = torch.tensor([[1.0, 2.0 + 3 * step, math.pi / 2]])
    state = TensorDict({keys.POSE: start, keys.GOAL_POSE: goal}, [1])
    forward = torch.tensor([step, 0.0, 0.0, 1.0]).expand(8, 4)  # drives through the goal
    still = torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(8, 4)  # stays at the start
    actions = normalizer.normalize(torch.stack((forward, still))[None]).values  # (1, 2, 8, 4)
    world = poses(state, actions)
    torch.testing.assert_close(world[0, 0, 2], goal[0], atol=1e-5, rtol=0)
    costs = {}
    for plan_cost in ("terminal", "min"):
        score = example.TruePoseScore(
            predictor=make_predictor(), nav_env=env, poses=poses, plan_cost=plan_cost
        )
        costs[plan_cost] = score.candidate_costs(state, actions)[0]
    # the best step of "forward" passes the success test exactly; its last step is 5 steps past
    assert costs["min"][0] < 1e-4 < 1 < costs["terminal"][0]
    radius = env.config.success_radius
    assert math.isclose(float(costs["terminal"][0]), 5 * step / radius, rel_tol=1e-4)
    # standing still is 3 steps short at every step
    assert math.isclose(float(costs["min"][1]), 3 * step / radius, rel_tol=1e-4)
    assert math.isclose(float(costs["terminal"][1]), float(costs["min"][1]), rel_tol=1e-6)


def test_rows_that_cannot_gate_their_exploring_candidates_are_refused_up_front():
    """PiJEPA with one policy sample, or Default MPPI (no samples), under a gated exploring
    search: refused before any task runs."""
    import argparse

    import pytest

    from pijepa_trl.evaluation.config import Budget

    check = _example().check_exploring_gate

    def args(**kw):
        base = dict(closed_loop_mppi=None, pijepa=[], samples=[4], default_mppi=())
        return argparse.Namespace(**{**base, **kw})

    gated = Budget()  # the main job's closed loop gates; its Default MPPI does not explore
    check(args(), gated)
    check(args(default_mppi=("world model",)), gated)
    with pytest.raises(ValueError, match="needs N_pi >= 2, found 1"):
        check(args(samples=[1, 4]), gated)
    check(args(samples=[1], pijepa=None), gated)  # no PiJEPA row: N_pi 1 is fine
    check(args(samples=[1], closed_loop_mppi={"keep_previous_plan": True}), gated)  # no gate
    with pytest.raises(ValueError, match="--default-mppi: Default MPPI has no policy samples"):
        check(args(default_mppi=("world model",)), Budget(default_mppi={}))


@pytest.mark.parametrize(
    "args, message",
    [
        (["--samples", "4", "4"], "--samples: expected distinct values, found [4, 4]"),
        (["--behaviours", "stop", "stop"], "--behaviours: expected distinct values"),
        (["--dataset-seed", "-3"], "--dataset-seed: expected a generator seed >= 0, found -3"),
        (["--json", "{out}"], "--json: expected a file path, found the folder"),
        (["--tasks", "0"], "expected positive values"),
        (["--threads", "100000"], "--threads: expected none or 1 to"),
    ],
)
def test_bad_arguments_are_refused_before_any_work(tmp_path, capsys, args, message):
    """Checked before the run is even read: a duplicate would compute its rows twice, a
    folder given as --json would lose the whole table at the end."""
    with pytest.raises(SystemExit) as stop:
        _example().main(["--out", str(tmp_path), *[a.format(out=tmp_path) for a in args]])
    assert stop.value.code == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_the_runs_own_worlds_are_refused_as_its_tasks(tmp_path, capsys):
    """The default --dataset-seed 7 on a run of --seed 7 would have driven the run's own
    validation worlds, where no setting may be chosen."""
    import pytest

    from pijepa_trl.configuration import write_config
    from pijepa_trl.evaluation.config import PlanCastConfig

    write_config(tmp_path, {"plan": PlanCastConfig(seed=7, out=str(tmp_path))})
    (tmp_path / "summary.json").write_text("{}")
    with pytest.raises(SystemExit) as stop:
        _example().main(["--out", str(tmp_path)])
    assert stop.value.code == 2
    assert "--dataset-seed 7 is the run's own seed" in capsys.readouterr().err
