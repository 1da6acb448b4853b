"""The closed-loop protocol on :class:`pijepa_trl.navworld.NavWorldEnv` (docs/architecture.md, "Evaluation").

Every method drives the same tasks (the env is re-seeded before each round of
tasks, so a round's tasks depend on the seed and the round only, never on how
the method drove the rounds before; rounds can also run in separate processes):
start at a pose, goal = the pose the expert reaches H steps later, replan
every step, stop at success (within the env's radius and heading tolerance of
the goal) or after ``max_steps``. Reported per method: the success rate and
the final distance to the goal, with 95% bootstrap intervals. How the failed
tasks missed (:func:`failure_summary`): each task's closest approach to the
goal and the heading error there, which tell a near miss (the goal passed by
a few decimetres, or reached with the wrong heading) from a wrong way.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModuleBase

from pijepa_trl import keys
from pijepa_trl.geometry import wrap_angle
from pijepa_trl.metrics import bootstrap_interval
from pijepa_trl.progress import progress_bar

#: Keys NavWorldEnv writes beside the standard ones.
SUCCESS_KEY = "success"
GOAL_DISTANCE_KEY = "goal_distance"


@dataclass
class ClosedLoopResult:
    """Per-episode outcomes of one method: success (E,) bool, final distance (E,) m, steps (E,),
    and each task's behaviour (E names; None when the env does not say).

    ``closest_distance`` (E,) m is the smallest distance to the goal over the poses the
    task reached, and ``closest_heading_deg`` (E,) the heading error at that pose (None
    when the env writes no poses, or for results read back from before they existed);
    ``success_radius`` (m) and ``success_heading_deg`` are the env's success test;
    :func:`failure_summary` bands the closest approaches by the radius.

    For the figure of the paths (:func:`~pijepa_trl.evaluation.figures.plot_closed_loop_paths`),
    when the env provides them: ``paths`` (E, T + 1, 3) the world poses each task drove
    through, its start first (NaN after the task ended), ``references`` (E, H + 1, 3) the
    expert's poses from the start to the goal, and ``world_seeds`` (E,) the NavWorld world
    of each task (``make_world(seed)``). None for results read back from before they existed.

    ``explored_share`` (E,): the share of each task's steps whose plan drew exploring
    candidates (``keys.PLAN_EXPLORED``; None for methods that do not explore).
    """

    success: torch.Tensor
    final_distance: torch.Tensor
    steps: torch.Tensor
    behaviour: list[str] | None = None
    closest_distance: torch.Tensor | None = None
    closest_heading_deg: torch.Tensor | None = None
    success_radius: float | None = None
    success_heading_deg: float | None = None
    paths: torch.Tensor | None = None
    references: torch.Tensor | None = None
    world_seeds: torch.Tensor | None = None
    explored_share: torch.Tensor | None = None

    def by_behaviour(self) -> dict[str, dict[str, float]]:
        """Tasks and success rate per behaviour (empty without behaviours), and the mean
        share of steps that explored when the method explores."""
        out = {}
        for name in sorted(set(self.behaviour or ())):
            mask = torch.tensor([b == name for b in self.behaviour])
            out[name] = {
                "tasks": int(mask.sum()),
                "success_rate": float(self.success[mask].float().mean()),
            }
            if self.explored_share is not None:
                out[name]["explored_share"] = float(self.explored_share[mask].mean())
        return out

    def summary(self, *, generator: torch.Generator | None = None) -> dict[str, float]:
        """Success rate and mean final distance with 95% bootstrap intervals."""
        rate, rate_lo, rate_hi = bootstrap_interval(self.success.float(), generator=generator)
        dist, dist_lo, dist_hi = bootstrap_interval(self.final_distance, generator=generator)
        return {
            "success_rate": rate,
            "success_rate_low": rate_lo,
            "success_rate_high": rate_hi,
            "final_distance": dist,
            "final_distance_low": dist_lo,
            "final_distance_high": dist_hi,
            "mean_steps": float(self.steps.float().mean()),
            "episodes": int(self.success.numel()),
            **(
                {}
                if self.explored_share is None
                else {"explored_share": float(self.explored_share.mean())}
            ),
        }


def first_episode_outcome(rollout) -> ClosedLoopResult:
    """Outcome of the first episode of every env of a ``(B, T)`` rollout TensorDict.

    torchrl resets finished sub-envs inside a rollout; only the steps up to
    each env's first ``done`` belong to the task that was drawn first.
    """
    done = rollout.get((keys.NEXT, keys.DONE)).reshape(*rollout.batch_size)  # (B, T)
    if not bool(done.any(-1).all()):
        raise ValueError(
            "closed-loop rollout: every env must finish within the rollout (truncation at the "
            "env's max_steps); roll out at least max_steps steps"
        )
    first = done.float().argmax(-1)  # (B,) index of the first done step
    rows = torch.arange(done.shape[0])
    success = rollout.get((keys.NEXT, SUCCESS_KEY)).reshape(*rollout.batch_size)[rows, first]
    distances = rollout.get((keys.NEXT, GOAL_DISTANCE_KEY)).reshape(*rollout.batch_size)  # (B, T)
    result = ClosedLoopResult(
        success=success.bool(), final_distance=distances[rows, first].float(), steps=first + 1
    )
    # the task's own steps only: those after its first done belong to a re-drawn task
    steps = torch.arange(done.shape[1])
    own_steps = steps <= first[:, None]  # (B, T)
    explored = rollout.get(keys.PLAN_EXPLORED, None)
    if explored is not None:
        explored = explored.reshape(done.shape).float()  # (B, T)
        result.explored_share = (explored * own_steps).sum(-1) / own_steps.sum(-1)
    nxt = rollout.get(keys.NEXT)
    present = nxt.keys()  # a TensorDict has no `in` of its own
    if keys.POSE in present and keys.GOAL_POSE in present:
        own = torch.where(own_steps, distances.float(), torch.inf)  # (B, T)
        closest = own.argmin(-1)  # (B,)
        yaw = nxt.get(keys.POSE)[rows, closest, 2] - nxt.get(keys.GOAL_POSE)[rows, closest, 2]
        result.closest_distance = own[rows, closest]
        result.closest_heading_deg = torch.rad2deg(wrap_angle(yaw).abs()).float()
        root = rollout.keys()
        if keys.POSE in root:
            start = rollout.get(keys.POSE)[:, :1]  # (B, 1, 3) before the first action
            driven = nxt.get(keys.POSE).float()  # (B, T, 3)
            driven = driven.masked_fill(~own_steps[..., None], float("nan"))
            result.paths = torch.cat((start.float(), driven), dim=1)  # (B, T + 1, 3)
    return result


def round_seed(seed: int, round_index: int) -> int:
    """The env's seed for round ``round_index`` of the tasks of ``seed`` (distinct per pair)."""
    return seed * 100_003 + round_index


def run_closed_loop(
    env,
    policies: Mapping[str, TensorDictModuleBase],
    *,
    rounds: int = 1,
    first_round: int = 0,
    seed: int = 0,
    generator: torch.Generator | None = None,
    progress: bool = True,
) -> dict[str, ClosedLoopResult]:
    """Drive ``env`` (B parallel tasks) with every policy for ``rounds`` batches of tasks.

    Args:
        env: a :class:`~pijepa_trl.navworld.NavWorldEnv` (or any env writing
            ``success`` and ``goal_distance`` and truncating at ``config.max_steps``).
        policies: ``{name: module}`` writing ``keys.ACTION`` (e.g. a ``ClosedLoopPlanner``).
        rounds: batches of B tasks per method; E = rounds * B episodes.
        first_round: index of the first round (rounds ``first_round .. first_round + rounds - 1``
            run; a split of the rounds over processes gives the tasks of one run).
        seed: task seed; every method sees the same tasks.
        generator: the generator the policies sample with, re-seeded per round.

    torchrl resets a sub-env that finishes inside a rollout, and that draw depends
    on when the method finished; only each env's first task is scored, and the env
    is re-seeded per round (:func:`round_seed`), so the scored tasks are the same
    for every method.
    """
    if rounds < 1 or first_round < 0:
        raise ValueError(
            f"rounds and first_round: expected >= 1 and >= 0, found {rounds}, {first_round}"
        )
    max_steps = int(env.config.max_steps)
    results = {}
    bar = progress_bar(
        total=len(policies) * rounds, desc="closed-loop", disable=not progress, leave=False
    )
    for name, policy in policies.items():
        outcomes = []
        for r in range(first_round, first_round + rounds):
            env.set_seed(round_seed(seed, r))
            if generator is not None:
                generator.manual_seed(seed * 1000 + r)
            with torch.no_grad():
                start = env.reset()  # what rollout's own reset would draw; the tasks are known
                tasks = list(getattr(env, "tasks", ()))
                behaviours = [getattr(t, "behaviour", None) for t in tasks]
                rollout = env.rollout(
                    max_steps, policy, auto_reset=False, tensordict=start, break_when_any_done=False
                )
            outcome = first_episode_outcome(rollout)
            outcome.success_radius = getattr(env.config, "success_radius", None)
            outcome.success_heading_deg = getattr(env.config, "success_heading_deg", None)
            if len(behaviours) == outcome.success.numel() and None not in behaviours:
                outcome.behaviour = behaviours
            if len(tasks) == outcome.success.numel() and all(
                hasattr(t, "reference") and hasattr(t, "world") for t in tasks
            ):
                outcome.references = torch.stack(
                    [torch.as_tensor(t.reference, dtype=torch.float32) for t in tasks]
                )
                outcome.world_seeds = torch.tensor([int(t.world.seed) for t in tasks])
            outcomes.append(outcome)
            bar.update()
        results[name] = join_outcomes(outcomes)
    bar.close()
    return results


def join_outcomes(outcomes: list[ClosedLoopResult]) -> ClosedLoopResult:
    """One result of several batches of tasks, in order (behaviours kept when all have them)."""
    behaviours = [o.behaviour for o in outcomes]

    def joined(name: str) -> torch.Tensor | None:
        parts = [getattr(o, name) for o in outcomes]
        return None if any(p is None for p in parts) else torch.cat(parts)

    return ClosedLoopResult(
        success=torch.cat([o.success for o in outcomes]),
        final_distance=torch.cat([o.final_distance for o in outcomes]),
        steps=torch.cat([o.steps for o in outcomes]),
        behaviour=None if None in behaviours else [b for bs in behaviours for b in bs],
        closest_distance=joined("closest_distance"),
        closest_heading_deg=joined("closest_heading_deg"),
        paths=joined("paths"),
        references=joined("references"),
        world_seeds=joined("world_seeds"),
        explored_share=joined("explored_share"),
        success_radius=outcomes[0].success_radius if outcomes else None,
        success_heading_deg=outcomes[0].success_heading_deg if outcomes else None,
    )


def exploring_methods(by_behaviour: Mapping[str, Mapping[str, Mapping]]) -> list[str]:
    """The methods of ``{method: ClosedLoopResult.by_behaviour()}`` that report an
    exploring share."""
    return [
        n for n, rows in by_behaviour.items() if any("explored_share" in r for r in rows.values())
    ]


def closed_loop_behaviour_table(by_behaviour: Mapping[str, Mapping[str, Mapping]]) -> str:
    """Markdown: success rate per behaviour (rows) and method (columns), on the same tasks,
    then for each method that explores the share of its steps that did.

    ``by_behaviour``: ``{method: ClosedLoopResult.by_behaviour()}``.
    """
    with_behaviour = {n: rows for n, rows in by_behaviour.items() if rows}
    if not with_behaviour:
        return ""
    names = list(with_behaviour)
    first = with_behaviour[names[0]]
    explorers = exploring_methods(with_behaviour)
    columns = [(n, "success_rate") for n in names] + [(n, "explored_share") for n in explorers]
    headers = names + [f"{n}: steps exploring" for n in explorers]
    lines = [
        "| Behaviour | tasks | " + " | ".join(headers) + " |",
        "|---|---|" + "---|" * len(headers),
    ]
    for behaviour, row in first.items():
        values = [with_behaviour[n].get(behaviour, {}).get(key) for n, key in columns]
        cells = " | ".join("" if v is None else f"{v:.2f}" for v in values)
        lines.append(f"| {behaviour} | {row['tasks']} | {cells} |")
    return "\n".join(lines) + "\n"


def paired_closed_loop(
    results: Mapping[str, ClosedLoopResult],
    *,
    reference: str = "PiJEPA",
    generator: torch.Generator | None = None,
) -> dict[str, dict[str, float]]:
    """``reference``'s success and final distance minus each other method's, task by task.

    Every method drives the same tasks, so the per-task difference has a paired 95%
    bootstrap interval (success: > 0, ``reference`` succeeds more often).
    """
    if reference not in results:
        return {}
    ref = results[reference]
    out = {}
    for name, other in results.items():
        if name == reference or other.success.shape != ref.success.shape:
            continue
        state = None if generator is None else generator.get_state()
        success = bootstrap_interval(
            ref.success.float() - other.success.float(), generator=generator
        )
        if state is not None:
            generator.set_state(state)
        distance = bootstrap_interval(
            ref.final_distance - other.final_distance, generator=generator
        )
        out[name] = {
            "success_diff": success[0],
            "success_diff_low": success[1],
            "success_diff_high": success[2],
            "final_distance_diff": distance[0],
            "final_distance_diff_low": distance[1],
            "final_distance_diff_high": distance[2],
            "tasks": int(ref.success.numel()),
        }
    return out


def paired_closed_loop_table(paired: Mapping[str, Mapping[str, float]], reference: str) -> str:
    """Markdown of :func:`paired_closed_loop`."""
    lines = [
        f"| {reference} minus | success rate [95%] | final distance (m) [95%] | tasks |",
        "|---|---|---|---|",
    ]
    for name, d in paired.items():
        lines.append(
            f"| {name} | {d['success_diff']:+.3f} [{d['success_diff_low']:+.3f}, "
            f"{d['success_diff_high']:+.3f}] | {d['final_distance_diff']:+.3f} "
            f"[{d['final_distance_diff_low']:+.3f}, {d['final_distance_diff_high']:+.3f}] | "
            f"{d['tasks']} |"
        )
    return "\n".join(lines) + "\n"


def closed_loop_table(summaries: Mapping[str, Mapping[str, float]]) -> str:
    """Markdown table: success rate and final distance per method, with intervals."""
    lines = [
        "| Method | Success rate | Final distance (m) | Steps |",
        "|---|---|---|---|",
    ]
    for name, s in summaries.items():
        lines.append(
            f"| {name} | {s['success_rate']:.2f} [{s['success_rate_low']:.2f}, "
            f"{s['success_rate_high']:.2f}] | {s['final_distance']:.2f} "
            f"[{s['final_distance_low']:.2f}, {s['final_distance_high']:.2f}] | "
            f"{s['mean_steps']:.1f} |"
        )
    return "\n".join(lines) + "\n"


#: Bands of a failed task's closest approach to the goal (m) past the success radius.
NEAR_MISS_M, FAR_MISS_M = 0.5, 1.0


def failure_summary(result: ClosedLoopResult) -> dict[str, float] | None:
    """How the failed tasks of ``result`` missed, by their closest approach to the goal.

    ``reached_radius``: the position came within the env's success radius but the
    heading was off there; ``near``: the closest approach lies between the radius and
    ``NEAR_MISS_M``; ``mid``: up to ``FAR_MISS_M``; ``far``: never within ``FAR_MISS_M``.
    None when ``result`` holds no closest approaches or no radius.

    Example:
        >>> r = ClosedLoopResult(success=torch.tensor([True, False, False, False]),
        ...     final_distance=torch.tensor([0.1, 0.9, 0.6, 1.5]), steps=torch.tensor([3, 16, 16, 16]),
        ...     closest_distance=torch.tensor([0.1, 0.2, 0.4, 1.2]),
        ...     closest_heading_deg=torch.tensor([2.0, 35.0, 5.0, 90.0]), success_radius=0.3)
        >>> s = failure_summary(r)
        >>> s["failed"], s["reached_radius"], s["near"], s["mid"], s["far"]
        (3, 1, 1, 0, 1)
    """
    if result.closest_distance is None or result.success_radius is None:
        return None
    success_radius = result.success_radius
    failed = ~result.success
    closest = result.closest_distance[failed]
    heading = result.closest_heading_deg[failed]
    n = int(failed.sum())
    return {
        "failed": n,
        "reached_radius": int((closest <= success_radius).sum()),
        "near": int(((closest > success_radius) & (closest <= NEAR_MISS_M)).sum()),
        "mid": int(((closest > NEAR_MISS_M) & (closest <= FAR_MISS_M)).sum()),
        "far": int((closest > FAR_MISS_M).sum()),
        "closest_median": float(closest.float().quantile(0.5)) if n else None,
        "heading_median_deg": float(heading.float().quantile(0.5)) if n else None,
        "success_radius": float(success_radius),
    }


def failure_table(summaries: Mapping[str, Mapping[str, float] | None]) -> str:
    """Markdown: how each method's failed tasks missed (:func:`failure_summary`)."""
    rows = {name: s for name, s in summaries.items() if s}
    if not rows:
        return ""
    radius = next(iter(rows.values()))["success_radius"]
    lines = [
        "| Method | failed tasks | closest approach, median (m) | heading error there, median "
        f"(deg) | within {radius:g} m, heading off | {radius:g}-{NEAR_MISS_M:g} m | "
        f"{NEAR_MISS_M:g}-{FAR_MISS_M:g} m | never within {FAR_MISS_M:g} m |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, s in rows.items():
        if not s["failed"]:
            lines.append(f"| {name} | 0 | | | | | | |")
            continue
        lines.append(
            f"| {name} | {s['failed']} | {s['closest_median']:.2f} | "
            f"{s['heading_median_deg']:.0f} | {s['reached_radius']} | {s['near']} | "
            f"{s['mid']} | {s['far']} |"
        )
    return "\n".join(lines) + "\n"
