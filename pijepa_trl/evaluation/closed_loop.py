"""The closed-loop protocol on :class:`pijepa_trl.navworld.NavWorldEnv` (docs/architecture.md, "Evaluation").

Every method drives the same tasks (the env is re-seeded before each round of
tasks, so a round's tasks depend on the seed and the round only, never on how
the method drove the rounds before; rounds can also run in separate processes):
start at a pose, goal = the pose the expert reaches H steps later, replan
every step, stop at success (within the env's radius and heading tolerance of
the goal) or after ``max_steps``. Reported per method: the success rate and
the final distance to the goal, with 95% bootstrap intervals.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModuleBase

from pijepa_trl import keys
from pijepa_trl.metrics import bootstrap_interval
from pijepa_trl.progress import progress_bar

#: Keys NavWorldEnv writes beside the standard ones.
SUCCESS_KEY = "success"
GOAL_DISTANCE_KEY = "goal_distance"


@dataclass
class ClosedLoopResult:
    """Per-episode outcomes of one method: success (E,) bool, final distance (E,) m, steps (E,),
    and each task's behaviour (E names; None when the env does not say)."""

    success: torch.Tensor
    final_distance: torch.Tensor
    steps: torch.Tensor
    behaviour: list[str] | None = None

    def by_behaviour(self) -> dict[str, dict[str, float]]:
        """Tasks and success rate per behaviour (empty without behaviours)."""
        out = {}
        for name in sorted(set(self.behaviour or ())):
            mask = torch.tensor([b == name for b in self.behaviour])
            out[name] = {
                "tasks": int(mask.sum()),
                "success_rate": float(self.success[mask].float().mean()),
            }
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
    dist = rollout.get((keys.NEXT, GOAL_DISTANCE_KEY)).reshape(*rollout.batch_size)[rows, first]
    return ClosedLoopResult(success=success.bool(), final_distance=dist.float(), steps=first + 1)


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
                behaviours = [getattr(t, "behaviour", None) for t in getattr(env, "tasks", ())]
                rollout = env.rollout(
                    max_steps, policy, auto_reset=False, tensordict=start, break_when_any_done=False
                )
            outcome = first_episode_outcome(rollout)
            if len(behaviours) == outcome.success.numel() and None not in behaviours:
                outcome.behaviour = behaviours
            outcomes.append(outcome)
            bar.update()
        results[name] = join_outcomes(outcomes)
    bar.close()
    return results


def join_outcomes(outcomes: list[ClosedLoopResult]) -> ClosedLoopResult:
    """One result of several batches of tasks, in order (behaviours kept when all have them)."""
    behaviours = [o.behaviour for o in outcomes]
    return ClosedLoopResult(
        success=torch.cat([o.success for o in outcomes]),
        final_distance=torch.cat([o.final_distance for o in outcomes]),
        steps=torch.cat([o.steps for o in outcomes]),
        behaviour=None if None in behaviours else [b for bs in behaviours for b in bs],
    )


def closed_loop_behaviour_table(by_behaviour: Mapping[str, Mapping[str, Mapping]]) -> str:
    """Markdown: success rate per behaviour (rows) and method (columns), on the same tasks.

    ``by_behaviour``: ``{method: ClosedLoopResult.by_behaviour()}``.
    """
    with_behaviour = {n: rows for n, rows in by_behaviour.items() if rows}
    if not with_behaviour:
        return ""
    names = list(with_behaviour)
    first = with_behaviour[names[0]]
    lines = [
        "| Behaviour | tasks | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for behaviour, row in first.items():
        rates = [with_behaviour[n].get(behaviour, {}).get("success_rate") for n in names]
        cells = " | ".join("" if r is None else f"{r:.2f}" for r in rates)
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
