import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from pijepa_trl import keys
from pijepa_trl.evaluation.closed_loop import (
    ClosedLoopResult,
    closed_loop_behaviour_table,
    closed_loop_table,
    failure_summary,
    failure_table,
    first_episode_outcome,
    join_outcomes,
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


def _small_env():
    """A NavWorld env of 3 small tasks at a time (32 px, 10 steps, 2 worlds), its normaliser."""
    norm = BoundsNormalizer(
        low=torch.tensor([-0.05, -0.05, -0.35, 0.9]), high=torch.tensor([0.3, 0.05, 0.35, 1.0])
    )
    config = NavWorldEnvConfig(resolution=32, max_steps=10, world_pool=2)
    return NavWorldEnv(normalizer=norm, batch_size=3, config=config, seed=0), norm


def _expert_and_still():
    """The expert and a robot standing still, on 2 rounds of 3 small NavWorld tasks."""
    env, norm = _small_env()
    results = run_closed_loop(
        env, {"expert": env.expert_policy(), "still": Still(norm)}, rounds=2, progress=False
    )
    return env.config, results


def test_expert_succeeds_and_standing_still_fails():
    config, results = _expert_and_still()
    expert, still = results["expert"].summary(), results["still"].summary()
    assert expert["episodes"] == still["episodes"] == 6
    assert expert["success_rate"] >= 5 / 6
    assert still["final_distance"] > expert["final_distance"] + 0.5
    # Standing still only succeeds on tasks whose goal is the start (e.g. "stop").
    assert still["success_rate"] < expert["success_rate"]
    table = closed_loop_table({"expert": expert, "still": still})
    assert "| expert |" in table
    # The closest approach: the expert's successes end within the radius, where they stop;
    # standing still never comes closer than the pose it ends at.
    ex, st = results["expert"], results["still"]
    assert ex.success_radius == st.success_radius == config.success_radius
    assert bool((ex.closest_distance[ex.success] <= config.success_radius).all())
    assert torch.allclose(st.closest_distance, st.final_distance)
    assert bool((ex.closest_distance <= ex.final_distance + 1e-6).all())
    assert ex.closest_heading_deg.shape == (6,) and bool((ex.closest_heading_deg <= 180).all())
    failed = failure_summary(st)
    assert failed["failed"] == int((~st.success).sum())
    bands = failed["reached_radius"] + failed["near"] + failed["mid"] + failed["far"]
    assert bands == failed["failed"]
    assert "| still |" in failure_table({"expert": failure_summary(ex), "still": failed})
    assert st.success_heading_deg == config.success_heading_deg


def test_the_closest_approach_figure_is_written_for_results_that_have_them(tmp_path):
    from pijepa_trl.evaluation.figures import plot_closest_approaches

    def result(closest):
        return ClosedLoopResult(
            success=torch.tensor([True, False, False]),
            final_distance=torch.ones(3),
            steps=torch.ones(3, dtype=torch.long),
            closest_distance=closest,
            closest_heading_deg=None if closest is None else torch.tensor([3.0, 40.0, 5.0]),
            success_radius=0.3,
            success_heading_deg=20.0,
        )

    path = tmp_path / "misses.png"
    plot_closest_approaches(
        path, {"Octo": result(torch.tensor([0.1, 0.2, 0.9])), "x": result(None)}
    )
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="closest approaches for at least one method"):
        plot_closest_approaches(tmp_path / "none.png", {"x": result(None)})
    assert not (tmp_path / "none.png").exists()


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
    env, norm = _small_env()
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


def _rollout(distances, yaw, goal_yaw, done, explored=None):
    """A (B, T) rollout TensorDict with what first_episode_outcome reads."""
    from tensordict import TensorDict

    B, T = distances.shape
    pose = torch.zeros(B, T, 3)
    pose[..., 2] = yaw
    goal = torch.zeros(B, T, 3)
    goal[..., 2] = goal_yaw
    nxt = TensorDict(
        {
            "goal_distance": distances[..., None],
            "success": torch.zeros(B, T, 1, dtype=torch.bool),
            keys.DONE: done[..., None],
            keys.POSE: pose,
            keys.GOAL_POSE: goal,
        },
        [B, T],
    )
    root = TensorDict({keys.NEXT: nxt}, [B, T])
    if explored is not None:
        root.set(keys.PLAN_EXPLORED, explored)
    return root


def test_the_closest_approach_counts_only_the_first_tasks_steps():
    # env 0 finishes at step 2, then a re-drawn task comes closer (0.05): not its own
    distances = torch.tensor([[0.9, 0.6, 0.8, 0.05, 0.4], [1.2, 0.7, 0.45, 0.5, 0.6]])
    done = torch.tensor([[False, False, True, False, True], [False, False, False, False, True]])
    yaw = torch.tensor([[0.0, 0.3, 0.0, 0.0, 0.0], [0.0, 0.0, 3.0, 0.0, 0.0]])
    goal_yaw = torch.tensor([[0.0] * 5, [-3.0] * 5])
    out = first_episode_outcome(_rollout(distances, yaw, goal_yaw, done))
    assert out.closest_distance.tolist() == [0.6000000238418579, 0.44999998807907104]
    # heading errors wrap: 3.0 - (-3.0) rad is 0.283 rad the short way round
    expected = torch.rad2deg(torch.tensor([0.3, 2 * torch.pi - 6.0]))
    assert torch.allclose(out.closest_heading_deg, expected, atol=1e-4)
    assert out.final_distance.tolist() == [0.800000011920929, 0.6000000238418579]


def test_the_share_of_exploring_steps_counts_only_the_first_tasks_steps():
    distances = torch.ones(2, 5)
    done = torch.tensor([[False, False, True, False, True], [False, False, False, False, True]])
    explored = torch.tensor([[True, False, False, True, True], [True, True, False, True, False]])
    zeros = torch.zeros(2, 5)
    out = first_episode_outcome(_rollout(distances, zeros, zeros, done, explored))
    # env 0: 1 of its 3 own steps (the re-drawn task's 2 exploring steps do not count)
    assert torch.allclose(out.explored_share, torch.tensor([1 / 3, 3 / 5]))
    assert first_episode_outcome(_rollout(distances, zeros, zeros, done)).explored_share is None
    out.behaviour = ["follow_wall_left", "forward"]
    rows = out.by_behaviour()
    assert rows["forward"]["explored_share"] == pytest.approx(0.6)
    assert out.summary()["explored_share"] == pytest.approx((1 / 3 + 3 / 5) / 2)
    octo = ClosedLoopResult(
        success=out.success,
        final_distance=out.final_distance,
        steps=out.steps,
        behaviour=out.behaviour,
    )
    assert "explored_share" not in octo.summary()
    table = closed_loop_behaviour_table({"Octo": octo.by_behaviour(), "PiJEPA": rows})
    assert (
        table.splitlines()[0] == "| Behaviour | tasks | Octo | PiJEPA | PiJEPA: steps exploring |"
    )
    assert "| forward | 1 | 0.00 | 0.00 | 0.60 |" in table
    joined = join_outcomes([out, out])
    assert joined.explored_share.tolist() == out.explored_share.tolist() * 2
    assert join_outcomes([out, octo]).explored_share is None


def test_failure_bands_follow_the_radius_and_skip_results_without_them():
    r = ClosedLoopResult(
        success=torch.tensor([False, False, False, True]),
        final_distance=torch.ones(4),
        steps=torch.ones(4, dtype=torch.long),
        closest_distance=torch.tensor([0.25, 0.45, 2.0, 0.1]),
        closest_heading_deg=torch.tensor([40.0, 5.0, 90.0, 1.0]),
        success_radius=0.3,
    )
    s = failure_summary(r)
    assert (s["failed"], s["reached_radius"], s["near"], s["mid"], s["far"]) == (3, 1, 1, 0, 1)
    assert s["closest_median"] == pytest.approx(0.45) and s["heading_median_deg"] == 40.0
    r.success_radius = 0.5
    s = failure_summary(r)
    assert (s["reached_radius"], s["near"]) == (2, 0)
    assert "| m | 3 | 0.45 | 40 | 2 | 0 | 0 | 1 |" in failure_table({"m": s})
    r.success = torch.ones(4, dtype=torch.bool)
    s = failure_summary(r)
    assert s["failed"] == 0 and s["closest_median"] is None  # JSON-safe: no NaN
    assert "| m | 0 | | | | | | |" in failure_table({"m": s})
    r.closest_distance = None
    assert failure_summary(r) is None and failure_table({"m": None}) == ""


def test_paths_start_at_the_start_follow_the_poses_and_end_with_the_task(tmp_path):
    """Each task's path: its start pose, then a pose per step up to its first done (NaN after);
    the expert's reference from the start; the world it ran in. The figure draws the failed
    tasks of the focus first, then the others', and needs what it draws."""
    from pijepa_trl.evaluation.figures import (
        can_draw_paths,
        closed_loop_figure_tasks,
        plot_closed_loop_paths,
    )
    from pijepa_trl.navworld import make_world

    config, results = _expert_and_still()
    for r in results.values():
        assert r.paths.shape == (6, config.max_steps + 1, 3)
        assert r.references.shape == (6, config.horizon + 1, 3)
        ended = torch.arange(config.max_steps + 1)[None] > r.steps[:, None]  # (6, T + 1)
        assert bool(r.paths[ended].isnan().all()) and not bool(r.paths[~ended].isnan().any())
        # the start is the reference's first pose; the last pose is where the task ended
        assert torch.allclose(r.paths[:, 0], r.references[:, 0], atol=1e-5)
        last = r.paths[torch.arange(6), r.steps]  # (6, 3)
        goal = r.references[:, -1]
        assert torch.allclose((last[:, :2] - goal[:, :2]).norm(dim=-1), r.final_distance, atol=1e-4)
        for seed, path in zip(r.world_seeds.tolist(), r.paths, strict=True):
            world = make_world(seed)
            assert bool(world.is_free(path[0, :2].double().numpy()[None], 0.0)[0])
    still = results["still"]
    # the focus's failures first (the expert's, if any), then the others' in task order
    failed = (~still.success).nonzero().flatten().tolist()
    order = closed_loop_figure_tasks(results, "expert", 8)
    mine = (~results["expert"].success).nonzero().flatten().tolist()
    assert order == (mine + [t for t in failed if t not in mine])[:8]
    assert can_draw_paths(results)
    drawn = plot_closed_loop_paths(tmp_path / "paths.png", results, focus="expert", panels=2)
    assert drawn == order[:2] and (tmp_path / "paths.png").stat().st_size > 1000
    still.paths = None
    assert not can_draw_paths(results)
    with pytest.raises(ValueError, match="paths"):
        plot_closed_loop_paths(tmp_path / "none.png", results)
    assert not (tmp_path / "none.png").exists()
