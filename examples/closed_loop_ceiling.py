"""What limits planning in the closed loop? (NavWorld runs only.)

Reads a finished ``examples/plan_cast.py --out`` folder and drives NavWorld
closed-loop tasks with Octo-WM (pick the best of the policy's N_pi samples,
replan every step) under three scores of a candidate:

* ``world model``: the trained world model's latents (what the main job does);
* ``true latents``: the frame rendered at each candidate pose, encoded by the
  frozen encoder (a perfect world model);
* ``true poses``: how near the candidate comes to passing the env's success
  test, ``max(distance / radius, heading error / tolerance)`` (a perfect cost).

each with the paper's terminal cost (the H-th step only) and with ``"min"``
(the best of the H steps, ``JEPAWorldModelEnv(plan_cost="min")``), for every
``--samples`` N_pi. Octo (the policy alone) is the reference row; ``--pijepa``
adds PiJEPA itself per N_pi (the run's closed-loop MPPI settings and plan cost;
``--compile-rollout`` scores through the compiled rollout), searching the world
model's cost or, named after the flag, any of the three scores (``--pijepa
"true latents"``: PiJEPA's search with a perfect world model); ``--default-mppi
SCORE ...`` adds Default MPPI (the same search from a zero-mean Gaussian, no
policy; the run's Default MPPI settings with the closed loop's overrides) under
those scores, which tells what the policy's samples add to the search.
``--no-octo-wm`` leaves out the Octo-WM rows. Tasks come
from the validation worlds of ``--dataset-seed``: by default 7, worlds no
model of the run trained on and no table of the run reports, so that choices
made from this table are not made on the validation split.

    python examples/closed_loop_ceiling.py --out runs/plan_cast --tasks 96 \\
        --behaviours follow_wall_left follow_wall_right towards_landmark
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from contextlib import ExitStack
from pathlib import Path

import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.configuration import check_output_file, check_threads
from pijepa_trl.evaluation.closed_loop import run_closed_loop
from pijepa_trl.evaluation.jobs import CLOSED_LOOP_ROUND, EvaluationContext
from pijepa_trl.evaluation.methods import DEFAULT_MPPI, build_methods
from pijepa_trl.evaluation.pipeline import PlanCastConfig, setup_of
from pijepa_trl.folder_lock import hold_for_script
from pijepa_trl.geometry import actions_to_poses, wrap_angle
from pijepa_trl.io import atomic_write_json
from pijepa_trl.navworld import NavWorldEnv
from pijepa_trl.navworld.instructions import BEHAVIOURS
from pijepa_trl.planners import OctoBaseline, OctoWMBaseline, PolicyPrior
from pijepa_trl.planners.closed_loop import ClosedLoopPlanner
from pijepa_trl.progress import progress_bar
from pijepa_trl.world_model import JEPAWorldModelEnv, goal_cost
from pijepa_trl.world_model.env import PLAN_COSTS

SOURCES = ("world model", "true latents", "true poses")


class CandidatePoses:
    """World poses (B, N, H, 3) of candidates (B, N, H, A) from each task's current pose."""

    def __init__(self, normalizer) -> None:
        self.normalizer = normalizer

    def __call__(self, state, actions: torch.Tensor) -> torch.Tensor:
        start = state[keys.POSE].to(actions)[:, None].expand(*actions.shape[:2], 3)  # (B, N, 3)
        metric = self.normalizer.unnormalize(actions)
        return actions_to_poses(metric, "local", start=start, circle_tol=None)[..., 1:, :]


class TrueLatentScore(JEPAWorldModelEnv):
    """Scores candidates with the encoded frames rendered at their poses (a perfect model)."""

    def __init__(self, *, predictor, nav_env: NavWorldEnv, encoder, poses, plan_cost) -> None:
        super().__init__(predictor=predictor, plan_cost=plan_cost)
        self.nav_env, self.encoder, self.poses = nav_env, encoder, poses

    def candidate_costs(self, state, actions: torch.Tensor) -> torch.Tensor:
        poses = self.poses(state, actions)  # (B, N, H, 3)
        if self.plan_cost == "terminal":
            poses = poses[..., -1:, :]
        B, N, H = poses.shape[:3]
        costs = []
        for row in range(B):
            world = self.nav_env.tasks[row].world
            pixels = self.nav_env.renderer.render(world, poses[row].reshape(-1, 3).double().numpy())
            td = TensorDict({keys.PIXELS: torch.from_numpy(pixels)}, [N * H])
            latents = self.encoder(td)[keys.LATENT].float()  # (N*H, n, d)
            goal = state[keys.GOAL_LATENT][row].float()
            per_step = goal_cost(latents, goal).reshape(N, H)
            costs.append(per_step.min(-1).values)
        return torch.stack(costs)


class TruePoseScore(JEPAWorldModelEnv):
    """Scores candidates by the env's success test on their poses (a perfect cost)."""

    def __init__(self, *, predictor, nav_env: NavWorldEnv, poses, plan_cost) -> None:
        super().__init__(predictor=predictor, plan_cost=plan_cost)
        self.poses = poses
        self.radius = nav_env.config.success_radius
        self.heading = nav_env.config.success_heading_deg * torch.pi / 180

    def candidate_costs(self, state, actions: torch.Tensor) -> torch.Tensor:
        poses = self.poses(state, actions)  # (B, N, H, 3)
        goal = state[keys.GOAL_POSE].to(poses)[:, None, None]  # (B, 1, 1, 3)
        distance = (poses[..., :2] - goal[..., :2]).norm(dim=-1) / self.radius
        heading = wrap_angle(poses[..., 2] - goal[..., 2]).abs() / self.heading
        per_step = torch.maximum(distance, heading)  # <= 1: the step would succeed
        return per_step[..., -1] if self.plan_cost == "terminal" else per_step.min(-1).values


def _method_and_score(source) -> tuple[str, str]:
    """A row's method and score: None is Octo (no score), a (method, score) pair that
    method's search, a bare score Octo-WM's pick."""
    if source is None:
        return "Octo", ""
    return source if isinstance(source, tuple) else ("Octo-WM", source)


def run(
    out: Path,
    *,
    tasks: int,
    samples: list[int],
    behaviours: list[str] | None,
    dataset_seed: int,
    pijepa: tuple[str, ...] = (),
    default_mppi: tuple[str, ...] = (),
    octo_wm: bool = True,
    compile_rollout: bool = False,
    closed_loop_mppi: dict | None = None,
    progress: bool = True,
) -> dict:
    config = PlanCastConfig.from_run(out)
    config.progress = False
    if closed_loop_mppi is not None:  # instead of the run's own
        config.budget = dataclasses.replace(config.budget, closed_loop_mppi=closed_loop_mppi)
    context = EvaluationContext(setup_of(config))
    predictor, normalizer, policy = context.models
    horizon, generator = context.mppi.horizon, context.generator
    nav_env = context.closed_loop_env(
        CLOSED_LOOP_ROUND, dataset_seed=dataset_seed, behaviours=behaviours
    )
    poses = CandidatePoses(normalizer)

    def score(source: str, plan_cost: str, compiled: bool = False) -> JEPAWorldModelEnv:
        if source == "world model":
            return JEPAWorldModelEnv(
                predictor=predictor, plan_cost=plan_cost, compile_rollout=compiled
            )
        if source == "true latents":
            return TrueLatentScore(
                predictor=predictor,
                nav_env=nav_env,
                encoder=context.wm_encoder,
                poses=poses,
                plan_cost=plan_cost,
            )
        return TruePoseScore(predictor=predictor, nav_env=nav_env, poses=poses, plan_cost=plan_cost)

    rows = [(n, None, None) for n in samples]  # Octo, per N_pi
    rows += [(n, s, c) for n in samples for s in SOURCES for c in PLAN_COSTS] if octo_wm else []
    closed_loop_cost = context.setup.budget.closed_loop_plan_cost
    rows += [(n, ("PiJEPA", s), closed_loop_cost) for n in samples for s in pijepa]
    rows += [(samples[0], (DEFAULT_MPPI, s), closed_loop_cost) for s in default_mppi]
    table = []
    bar = progress_bar(total=len(rows), desc="closed-loop ceiling", disable=not progress)
    for n_pi, source, plan_cost in rows:
        method, scored_by = _method_and_score(source)
        policy.num_samples = n_pi
        prior = PolicyPrior(policy, normalizer=normalizer)
        if method == "Octo":
            planner = OctoBaseline(prior=prior, horizon=horizon, generator=generator)
        elif method == "Octo-WM":
            planner = OctoWMBaseline(
                score(scored_by, plan_cost), prior=prior, horizon=horizon, generator=generator
            )
        else:  # PiJEPA's or Default MPPI's search, over this score
            built, _ = build_methods(  # as the main job builds them, over this score
                wm_env=score(scored_by, plan_cost, compiled=compile_rollout),
                policy=policy,
                wm_normalizer=normalizer,
                generator=generator,
                mppi=context.closed_loop_mppi,
                default_mppi=context.default_mppi(closed_loop=True),
                names=(method,),
            )
            planner = built[method]
        module = ClosedLoopPlanner(
            planner=planner,
            encoder=context.wm_encoder,
            normalizer=normalizer,
            context=context.context_frames,
        )
        result = run_closed_loop(
            nav_env,
            {"method": module},
            rounds=-(-tasks // CLOSED_LOOP_ROUND),
            seed=dataset_seed,
            generator=generator,
            progress=False,
        )["method"]
        table.append(
            {
                "method": method,
                "score": scored_by,
                "plan_cost": plan_cost or "",
                "samples": n_pi,
                "success_rate": float(result.success.float().mean()),
                "by_behaviour": {b: r["success_rate"] for b, r in result.by_behaviour().items()},
                "success": result.success.int().tolist(),  # task by task, for paired tests
            }
        )
        bar.update()
    bar.close()
    return {
        "tasks": -(-tasks // CLOSED_LOOP_ROUND) * CLOSED_LOOP_ROUND,
        "dataset_seed": dataset_seed,
        "behaviours": behaviours,
        "closed_loop_mppi": vars(context.closed_loop_mppi),
        "table": table,
    }


def markdown(result: dict) -> str:
    names = sorted({b for row in result["table"] for b in row["by_behaviour"]})
    lines = [
        "| method | score | plan cost | N_pi | success | " + " | ".join(names) + " |",
        "|---|---|---|---|---|" + "---|" * len(names),
    ]
    for row in result["table"]:
        cells = " | ".join(f"{row['by_behaviour'].get(b, float('nan')):.2f}" for b in names)
        lines.append(
            f"| {row['method']} | {row['score']} | {row['plan_cost']} | {row['samples']} | "
            f"{row['success_rate']:.3f} | {cells} |"
        )
    return "\n".join(lines) + "\n"


def check_exploring_gate(a: argparse.Namespace, budget) -> None:
    """Raise ValueError where a row's planner would gate its exploring candidates on the
    spread of prior samples it does not have (PiJEPA with N_pi = 1, Default MPPI)."""
    if a.closed_loop_mppi is not None:
        budget = dataclasses.replace(budget, closed_loop_mppi=a.closed_loop_mppi)
    closed = budget.mppi_config(closed_loop=True)
    if a.pijepa is not None and closed.gates_exploring and min(a.samples) < 2:
        raise ValueError(
            f"--samples: PiJEPA's closed loop explores where its N_pi samples disagree "
            f"(explore_min_sample_std {closed.explore_min_sample_std}), which needs N_pi >= 2, "
            f"found {min(a.samples)}"
        )
    if a.default_mppi and budget.mppi_config(closed_loop=True, default_mppi=True).gates_exploring:
        raise ValueError(
            "--default-mppi: Default MPPI has no policy samples to gate exploring on; expected "
            "the run's default_mppi to set explore_fraction 0"
        )


def main(argv: list[str] | None = None) -> int:
    with ExitStack() as held:  # the run folder's lock, held to the end (folder_lock)
        return _main(argv, held)


def _main(argv: list[str] | None, held: ExitStack) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", default="runs/plan_cast", help="a finished plan_cast.py output folder")
    p.add_argument("--tasks", type=int, default=96, help="closed-loop tasks (rounds of 16)")
    p.add_argument("--samples", type=int, nargs="+", default=[4, 16], help="N_pi values")
    p.add_argument(
        "--behaviours", nargs="*", default=None, choices=BEHAVIOURS, help="task behaviours"
    )
    p.add_argument("--dataset-seed", type=int, default=7, help="generator seed of the worlds")
    p.add_argument(
        "--pijepa",
        nargs="*",
        choices=SOURCES,
        default=None,
        metavar="SCORE",
        help="add PiJEPA's own closed loop per N_pi, searching these scores (bare: "
        "'world model'; also 'true latents', 'true poses')",
    )
    p.add_argument(
        "--default-mppi",
        nargs="+",
        choices=SOURCES,
        default=(),
        metavar="SCORE",
        help="add Default MPPI's closed loop (no policy) searching these scores",
    )
    p.add_argument(
        "--no-octo-wm", dest="octo_wm", action="store_false", help="leave out the Octo-WM rows"
    )
    p.add_argument(
        "--compile-rollout", action="store_true", help="PiJEPA scores through the compiled rollout"
    )
    p.add_argument(
        "--closed-loop-mppi",
        type=json.loads,
        default=None,
        help="PiJEPA rows: overrides of the run's MPPI settings, as JSON, instead of the "
        "run's closed-loop ones (e.g. '{}': the open loop's)",
    )
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--json", default=None, help="default: OUT/closed_loop_ceiling.json")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    a = p.parse_args(argv)
    out = Path(a.out)
    if a.tasks < 1 or min(a.samples) < 1:
        p.error(f"--tasks and --samples: expected positive values, found {a.tasks}, {a.samples}")
    if a.dataset_seed < 0:
        p.error(f"--dataset-seed: expected a generator seed >= 0, found {a.dataset_seed}")
    for name in ("samples", "behaviours", "pijepa", "default_mppi"):
        values = list(getattr(a, name) or ())
        if len(set(values)) != len(values):  # the same rows twice, computed twice
            p.error(f"--{name.replace('_', '-')}: expected distinct values, found {values}")
    try:
        check_threads(a.threads, "--threads")
        check_output_file(a.json, "--json")
    except ValueError as e:
        p.error(str(e))
    if a.closed_loop_mppi is not None and not isinstance(a.closed_loop_mppi, dict):
        p.error(f"--closed-loop-mppi: expected a JSON object, found {a.closed_loop_mppi!r}")
    if not (out / "summary.json").is_file():
        p.error(f"{out} holds no finished run: run examples/plan_cast.py --out {out} first")
    hold_for_script(p, out, held)  # a run still being written is not read
    try:
        config = PlanCastConfig.from_run(out)
        check_exploring_gate(a, config.budget)
    except ValueError as err:
        p.error(str(err))
    if a.dataset_seed == config.seed and config.data_format == "navworld":
        p.error(  # a run of --seed 7 once had its own validation worlds as the default
            f"--dataset-seed {a.dataset_seed} is the run's own seed: its worlds are the run's "
            "validation worlds; give another"
        )
    torch.set_num_threads(a.threads)
    result = run(
        out,
        tasks=a.tasks,
        samples=a.samples,
        behaviours=a.behaviours,
        dataset_seed=a.dataset_seed,
        pijepa=() if a.pijepa is None else tuple(a.pijepa or ["world model"]),
        default_mppi=tuple(a.default_mppi),
        octo_wm=a.octo_wm,
        compile_rollout=a.compile_rollout,
        closed_loop_mppi=a.closed_loop_mppi,
        progress=a.progress,
    )
    print(f"{result['tasks']} tasks, worlds of generator seed {a.dataset_seed}")
    print(markdown(result), end="")
    atomic_write_json(a.json or out / "closed_loop_ceiling.json", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
