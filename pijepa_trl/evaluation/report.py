"""Writing the main job's results: tables, CSVs, the trajectory figure, a JSON summary."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path

import torch

from pijepa_trl.configuration import to_dict
from pijepa_trl.evaluation.cases import (
    CLOSED_LOOP_CASES,
    OPEN_LOOP_CASES,
    write_closed_loop_cases,
    write_open_loop_cases,
)
from pijepa_trl.evaluation.closed_loop import (
    ClosedLoopResult,
    closed_loop_behaviour_table,
    closed_loop_table,
    exploring_methods,
    failure_table,
    paired_closed_loop_table,
)
from pijepa_trl.evaluation.diagnostics import (
    BEHAVIOUR_PAIR,
    behaviour_rows,
    behaviour_table,
    search_rows,
    search_table,
)
from pijepa_trl.evaluation.figures import (
    can_draw_paths,
    plot_action_use,
    plot_closed_loop_paths,
    plot_closest_approaches,
    plot_token_errors,
    plot_trajectories,
)
from pijepa_trl.evaluation.open_loop import paired_differences
from pijepa_trl.evaluation.tables import (
    csv_rows,
    latency_table,
    markdown_table,
    paired_table,
    planner_settings,
    policy_settings,
    sampling_settings,
    world_model_actions_table,
    world_model_table,
    world_model_token_table,
    write_csv,
)
from pijepa_trl.io import atomic_write_json, atomic_write_text
from pijepa_trl.policy.report import InstructionFollowingRow, write_instruction_following_csv

FIGURE_WINDOWS = 8
#: The closed loop's closest approaches, task by task (``plot_closest_approaches``).
MISSES_FIGURE = "closed_loop_misses.png"
#: The failed closed-loop tasks' paths from above (``plot_closed_loop_paths``).
PATHS_FIGURE = "closed_loop_paths.png"
#: The world model's per-token error figure (``plot_token_errors``).
TOKEN_FIGURE = "world_model_error.png"
#: What the world model acts on, per rollout step (``plot_action_use``).
ACTION_USE_FIGURE = "world_model_actions.png"
#: The method every other one is compared with, window by window.
PAIRED_REFERENCE = "PiJEPA"


def _instruction_rows(rows) -> list[dict]:
    return [dataclasses.asdict(r) if dataclasses.is_dataclass(r) else dict(r) for r in rows]


def instruction_following_table(rows: list[dict]) -> str:
    """Markdown table of the policy's instruction following per behaviour, beside driving
    straight ahead from the same starts and the policy's accuracy where that is not enough."""
    lines = [
        "| Behaviour | n (episodes) | Accuracy [95%, by episode] | Straight ahead "
        "| n, straight fails | Accuracy there |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        turn_n, episodes = r.get("turn_n"), r.get("episodes")
        interval = (
            ""
            if r.get("accuracy_low") is None
            else f" [{r['accuracy_low']:.2f}, {r['accuracy_high']:.2f}]"
        )
        lines.append(
            f"| {r['behaviour']} | {r['n']}{'' if episodes is None else f' ({episodes})'} "
            f"| {r['accuracy']:.2f}{interval} "
            f"| {_cell(r.get('straight_accuracy'))} | {'-' if turn_n is None else turn_n} "
            f"| {_cell(r.get('turn_accuracy'))} |"
        )
    return "\n".join(lines) + "\n"


def _cell(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def policy_inputs_table(r: dict) -> str:
    """Markdown table of :func:`~pijepa_trl.policy.report.input_reliance`'s losses."""
    base = r["loss"]
    lines = ["| Inputs | Diffusion loss | vs as drawn |", "|---|---|---|"]
    for name, key in (
        ("as drawn", "loss"),
        ("frames swapped", "loss_latents_swapped"),
        ("instructions swapped", "loss_instructions_swapped"),
    ):
        lines.append(f"| {name} | {r[key]:.4f} | {r[key] / base:.3f}x |")
    return "\n".join(lines) + f"\n\n{r['windows']} windows.\n"


def schedule_line(schedule: dict) -> str:
    """One line on how busy the workers of the job's graph were."""
    busy = ", ".join(f"{b:.0f} s" for b in schedule["busy_s"])
    return (
        f"- workers: {schedule['workers']}, busy {schedule['utilisation']:.0%} of the "
        f"graph's {schedule['wall_s']:.1f} s ({busy})"
    )


def write_reports(
    out: Path,
    *,
    open_loop,
    batch,
    latency: dict,
    extra: dict,
    stage_times: dict,
    config,
    behaviours: list[str] | None = None,
    closed_loop_results: Mapping[str, ClosedLoopResult] | None = None,
) -> dict:
    """Write results.md, results.csv, trajectories.png and the extra reports into ``out``.

    ``behaviours`` (one per window) adds the per-behaviour table; planners that
    wrote their search (``open_loop.diagnostics``) get the search table. Every
    open-loop window and closed-loop task (``closed_loop_results``) is also
    written case by case (:mod:`pijepa_trl.evaluation.cases`), for pooling runs.
    """
    summary = open_loop.summary(generator=torch.Generator().manual_seed(0))
    n_windows, n_seeds = next(iter(open_loop.errors.values()))["ate_xy_rmse"].shape
    rows = csv_rows(summary, latency)
    write_csv(out / "results.csv", rows)
    write_open_loop_cases(out / OPEN_LOOP_CASES, open_loop.errors, behaviours)
    if closed_loop_results:
        write_closed_loop_cases(out / CLOSED_LOOP_CASES, closed_loop_results)

    # Figure: the first windows, seed 0, every method against the ground truth.
    k = min(FIGURE_WINDOWS, n_windows)
    plot_trajectories(
        out / "trajectories.png",
        batch.gt_poses[:k],
        {name: poses[0, :k] for name, poses in open_loop.poses.items()},
        titles=batch.instructions[:k],
    )

    md = [
        "# PiJEPA on the validation split\n",
        f"Open loop: {n_windows} windows x {n_seeds} seeds; mean over windows with a 95% "
        "bootstrap interval. All lower is better; best in bold.\n",
        markdown_table(summary),
        "\n## Latency per plan (ms, after warm-up)\n",
        latency_table(latency),
    ]
    if "closed_loop" in extra:
        cl = extra["closed_loop"]
        md += ["\n## Closed loop on NavWorldEnv\n", closed_loop_table(cl)]
        if extra.get("closed_loop_paired"):
            md += [
                f"\nTask by task (the same tasks for every method), {PAIRED_REFERENCE} minus "
                "each method, paired 95% bootstrap interval:\n\n"
                + paired_closed_loop_table(extra["closed_loop_paired"], PAIRED_REFERENCE)
            ]
        by_behaviour = extra.get("closed_loop_by_behaviour", {})
        table = closed_loop_behaviour_table(by_behaviour)
        if table:
            note = (
                " (and, for a planner with an exploring Gaussian, the share of its steps whose "
                "plan drew from it)"
                if exploring_methods(by_behaviour)
                else ""
            )
            md += [f"\nSuccess rate per behaviour of the task{note}:\n\n" + table]
        table = failure_table(extra.get("closed_loop_failures", {}))
        if table:
            plot_closest_approaches(out / MISSES_FIGURE, closed_loop_results)
            md += [
                "\nHow the failed tasks missed: each one's closest approach to the goal over "
                "the poses it reached, and its heading error there (a task succeeds within the "
                f"radius and the heading tolerance at once; every task in `{MISSES_FIGURE}`):"
                "\n\n" + table
            ]
            if can_draw_paths(closed_loop_results):
                drawn = plot_closed_loop_paths(
                    out / PATHS_FIGURE, closed_loop_results, focus=PAIRED_REFERENCE
                )
                md += [
                    f"\nThe paths of tasks {', '.join(map(str, drawn))} (numbered as in "
                    f"`closed_loop_tasks.csv`), seen from above: `{PATHS_FIGURE}`.\n"
                ]
        write_csv(out / "closed_loop.csv", [{"method": m, **s} for m, s in cl.items()])
    if "instruction_following" in extra:
        inst = _instruction_rows(extra["instruction_following"])
        extra = {**extra, "instruction_following": inst}  # JSON-ready rows, caller's dict untouched
        md += ["\n## Policy instruction following (counterfactual starts)\n"]
        md += [instruction_following_table(inst)]
        write_instruction_following_csv(
            out / "instruction_following.csv", [InstructionFollowingRow(**r) for r in inst]
        )
    paired = None
    if PAIRED_REFERENCE in open_loop.errors and len(open_loop.errors) > 1:
        paired = paired_differences(
            open_loop.errors,
            reference=PAIRED_REFERENCE,
            generator=torch.Generator().manual_seed(0),
        )
        md.insert(
            3,
            f"\n## {PAIRED_REFERENCE} against each method, window by window\n\n"
            f"Mean over windows of (method - {PAIRED_REFERENCE}) with a paired 95% bootstrap "
            f"interval (> 0: {PAIRED_REFERENCE} is better), and the share of windows where "
            f"{PAIRED_REFERENCE} is better.\n\n" + paired_table(paired, PAIRED_REFERENCE),
        )
    by_behaviour = None
    if behaviours is not None:
        by_behaviour = behaviour_rows(
            open_loop, behaviours, generator=torch.Generator().manual_seed(0)
        )
        md += [
            "\n## ATE XY Final (m) per behaviour\n\n"
            f"Last column: {BEHAVIOUR_PAIR[0]} - {BEHAVIOUR_PAIR[1]} on the windows of that "
            "behaviour (< 0: "
            f"{BEHAVIOUR_PAIR[0]} is better), paired 95% bootstrap interval.\n",
            behaviour_table(by_behaviour, list(open_loop.errors)),
        ]
    search = search_rows(open_loop) if open_loop.diagnostics else None
    if search:
        md += [
            "\n## The planners' search\n\n"
            "Costs are the planner's own (terminal latent distance to the goal, by the world "
            "model); the shift is the mean |plan - prior mean| in normalised action units; the "
            "last column is the share of window x seed where the plan ends closer to the true "
            "goal than the prior mean alone.\n",
            search_table(search),
        ]
    if extra.get("policy_inputs"):
        md += [
            "\n## What the policy acts on (validation windows)\n\n"
            "The policy's diffusion loss with the same noise, as drawn and with each input "
            "swapped between windows. A loss that barely rises when the frames are swapped "
            "belongs to a policy that acts on the words alone, or to data whose chunks the "
            "words already decide.\n",
            policy_inputs_table(extra["policy_inputs"]),
        ]
    if extra.get("world_model_quality"):
        md += [
            "\n## The world model on validation windows\n\n"
            "Latent MSE of an open-loop rollout from the true context with the true actions, "
            "per step, against copying the last context frame (ratio < 1: better than "
            "copying).\n",
            world_model_table(extra["world_model_quality"]),
        ]
    if extra.get("world_model_actions"):
        md += [
            "\n## What the world model acts on\n\n"
            "Its rollout MSE over copying the last context frame, per step, from the same true "
            "context: with the true planned actions, with another window's and with the mean "
            "action at every step (validation windows), and with the true actions on as many "
            "windows of the training split (the worlds it trained on). A model that errs no "
            "more with another window's actions ignores them, and no planner can steer it; "
            "the gap between training and validation windows is what it learnt of the "
            f"training worlds themselves (`{ACTION_USE_FIGURE}`; `world_model_actions` in "
            "`summary.json`).\n",
            world_model_actions_table(extra["world_model_actions"]),
        ]
        plot_action_use(out / ACTION_USE_FIGURE, extra["world_model_actions"])
    tokens = extra.get("world_model_tokens")
    if tokens:
        plot_token_errors(out / TOKEN_FIGURE, tokens)
        md += [
            f"\n## Where in the frame the world model errs (step {tokens['step']})\n\n"
            "Its latent MSE per token of the encoder's grid on the same windows, and in "
            "brackets its ratio to copying the last context frame "
            f"(`{TOKEN_FIGURE}`; `world_model_tokens` in `summary.json`).\n",
            world_model_token_table(tokens),
        ]
    budget = getattr(config, "budget", None)
    if budget is not None:
        md += [
            "\n## Planner settings\n\n"
            + planner_settings(
                budget.mppi,
                budget.closed_loop_mppi,
                budget.closed_loop_plan_cost,
                budget.default_mppi,
            )
            + "\n- "
            + sampling_settings(
                budget.sampling_variance(),
                budget.sampling_variance(closed_loop=True),
                budget.policy_guidance,
            )
            + "\n\nThe departures were chosen on tuning worlds of another NavWorld generator "
            "seed, never on these validation windows (README, \"The main job's departures "
            "from the paper\"); `--mppi '{}' --closed-loop-mppi '{}' --default-mppi '{}' "
            "--closed-loop-plan-cost terminal --policy-variance beta` runs the paper's planner."
        ]
    policy = getattr(config, "policy", None)
    if hasattr(policy, "diffusion_prediction"):  # a PolicyTrainingConfig
        md += [
            "\n## Policy settings\n\n"
            + policy_settings(policy.diffusion_prediction, policy.readout_regression)
        ]
    md += ["\n## Stage times (s)\n", "\n".join(f"- {k}: {v:.1f}" for k, v in stage_times.items())]
    if extra.get("schedule"):
        md += [schedule_line(extra["schedule"])]
    atomic_write_text(out / "results.md", "\n".join(md) + "\n")

    result = {
        "open_loop": summary,
        "open_loop_paired": paired,
        "open_loop_by_behaviour": by_behaviour,
        "planner_search": search,
        "latency_ms": latency,
        "stage_times_s": stage_times,
        "windows": n_windows,
        "seeds": n_seeds,
        "config": to_dict(config),
        **extra,
    }
    atomic_write_json(out / "summary.json", json.loads(json.dumps(result, default=float)))
    return result
