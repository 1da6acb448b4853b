import torch
from tensordict.nn import TensorDictModuleBase

from pijepa_trl import keys
from pijepa_trl.evaluation.closed_loop import (
    closed_loop_behaviour_table,
    closed_loop_table,
    run_closed_loop,
)
from pijepa_trl.navworld import NavWorldEnv, NavWorldEnvConfig
from pijepa_trl.navworld.env import STEP_COUNT
from pijepa_trl.navworld.instructions import BEHAVIOURS
from pijepa_trl.normalization import BoundsNormalizer


class Still(TensorDictModuleBase):
    in_keys = [keys.PIXELS]
    out_keys = [keys.ACTION]

    def __init__(self, normalizer):
        super().__init__()
        self.rest = normalizer.normalize(torch.tensor([0.0, 0.0, 0.0, 1.0])).values

    def forward(self, td):
        td.set(keys.ACTION, self.rest.expand(*td.batch_size, 4).clone())
        return td


def test_expert_succeeds_and_standing_still_fails():
    norm = BoundsNormalizer(
        low=torch.tensor([-0.05, -0.05, -0.35, 0.9]), high=torch.tensor([0.3, 0.05, 0.35, 1.0])
    )
    config = NavWorldEnvConfig(resolution=32, max_steps=10, world_pool=2)
    env = NavWorldEnv(normalizer=norm, batch_size=3, config=config, seed=0)
    results = run_closed_loop(
        env, {"expert": env.expert_policy(), "still": Still(norm)}, rounds=2, progress=False
    )
    expert, still = results["expert"].summary(), results["still"].summary()
    assert expert["episodes"] == still["episodes"] == 6
    assert expert["success_rate"] >= 5 / 6
    assert still["final_distance"] > expert["final_distance"] + 0.5
    # Standing still only succeeds on tasks whose goal is the start (e.g. "stop").
    assert still["success_rate"] < expert["success_rate"]
    table = closed_loop_table({"expert": expert, "still": still})
    assert "| expert |" in table


def test_paired_closed_loop_compares_the_same_tasks():
    from pijepa_trl.evaluation.closed_loop import (
        ClosedLoopResult,
        paired_closed_loop,
        paired_closed_loop_table,
    )

    ours = ClosedLoopResult(
        success=torch.tensor([True, True, True, False]),
        final_distance=torch.tensor([0.1, 0.1, 0.1, 0.5]),
        steps=torch.ones(4, dtype=torch.long),
    )
    theirs = ClosedLoopResult(
        success=torch.tensor([True, False, False, False]),
        final_distance=torch.tensor([0.1, 0.4, 0.4, 0.5]),
        steps=torch.ones(4, dtype=torch.long),
    )
    paired = paired_closed_loop(
        {"Octo": theirs, "PiJEPA": ours}, generator=torch.Generator().manual_seed(0)
    )
    assert abs(paired["Octo"]["success_diff"] - 0.5) < 1e-6
    assert paired["Octo"]["final_distance_diff"] < 0 and paired["Octo"]["tasks"] == 4
    assert "| Octo | +0.500" in paired_closed_loop_table(paired, "PiJEPA")
    assert paired_closed_loop({"Octo": theirs}) == {}


class RoundStarts(TensorDictModuleBase):
    """Wraps a policy; records the goal poses the envs show at the start of each rollout
    (every ``max_steps``-th call: a rollout is max_steps steps, one call each)."""

    def __init__(self, policy, max_steps: int):
        super().__init__()
        self.policy, self.in_keys, self.out_keys = policy, policy.in_keys, policy.out_keys
        self.max_steps, self.calls, self.starts = max_steps, 0, []

    def forward(self, td):
        if self.calls % self.max_steps == 0:
            assert bool((td.get(STEP_COUNT) == 0).all())
            self.starts.append(td.get(keys.GOAL_POSE).clone())
        self.calls += 1
        return self.policy(td)


def test_every_round_gives_every_method_the_same_tasks():
    """Sub-envs that finish early are reset inside a rollout; the next round's tasks must
    not depend on when that happened (the env is re-seeded per round)."""
    norm = BoundsNormalizer(
        low=torch.tensor([-0.05, -0.05, -0.35, 0.9]), high=torch.tensor([0.3, 0.05, 0.35, 1.0])
    )
    config = NavWorldEnvConfig(resolution=32, max_steps=10, world_pool=2)
    env = NavWorldEnv(normalizer=norm, batch_size=3, config=config, seed=0)
    expert, still = RoundStarts(env.expert_policy(), 10), RoundStarts(Still(norm), 10)
    results = run_closed_loop(env, {"expert": expert, "still": still}, rounds=3, progress=False)
    # each task's behaviour is recorded, the same for every method
    behaviours = results["expert"].behaviour
    assert behaviours == results["still"].behaviour and len(behaviours) == 9
    assert set(behaviours) <= set(BEHAVIOURS)
    table = closed_loop_behaviour_table({n: r.by_behaviour() for n, r in results.items()})
    assert table.startswith("| Behaviour | tasks | expert | still |")
    assert sum(r["tasks"] for r in results["expert"].by_behaviour().values()) == 9
    assert len(expert.starts) == len(still.starts) == 3
    for a, b in zip(expert.starts, still.starts):
        torch.testing.assert_close(a, b)
    assert not torch.equal(expert.starts[0], expert.starts[1])
    # a split of the rounds gives the same tasks as one run
    late = RoundStarts(Still(norm), 10)
    run_closed_loop(env, {"late": late}, rounds=2, first_round=1, progress=False)
    for a, b in zip(late.starts, still.starts[1:]):
        torch.testing.assert_close(a, b)
