"""How far are the planners from a perfect world model? (NavWorld runs only.)

Reads a finished ``examples/plan_cast.py --out`` folder. On the same
validation windows as the main job, it runs Octo-WM and PiJEPA twice: scored
by the trained world model, and scored by an oracle that renders the frame at
each candidate's final pose and encodes it with the frozen encoder, i.e. the
latent a perfect world model would predict. It also reports the best of the
N_pi policy samples by true final error (what no cost can beat when choosing
among them) and Octo (the samples' mean).

* world model -> oracle: what world-model error costs each method;
* oracle -> ground truth: the limit of the encoder's latent distance as a
  proxy for position, and of the planner's search (sigma clamp, N, J);
* how the world model separates the policy's samples: the share of the
  differences between their true final latents that its predictions leave
  unexplained, and how often its pick is the true latents' pick.

Final poses come from integrating the actions freely, as the open-loop
protocol does (no wall collisions).

    python examples/oracle_ceiling.py --out runs/plan_cast --windows 200 --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.configuration import check_output_file, check_threads
from pijepa_trl.evaluation.jobs import EvaluationContext
from pijepa_trl.evaluation.open_loop import plan_to_poses, seeded_chunks
from pijepa_trl.evaluation.pipeline import PlanCastConfig, setup_of
from pijepa_trl.folder_lock import hold_for_script
from pijepa_trl.geometry import rotate
from pijepa_trl.io import atomic_write_json
from pijepa_trl.metrics import trajectory_errors
from pijepa_trl.navworld import renderer_of, world_of
from pijepa_trl.planners import OctoWMBaseline, PolicyPrior, PolicyPriorMPPIPlanner
from pijepa_trl.progress import progress_bar
from pijepa_trl.world_model import JEPAWorldModelEnv, candidate_separation, goal_cost


class OracleLatentEnv(JEPAWorldModelEnv):
    """A world-model env whose candidate costs use the TRUE final latents.

    ``candidate_costs(state, actions)`` integrates each candidate from the
    window's start pose, renders the frame there, encodes it and returns the
    paper's terminal cost against the goal latent. Row ``i`` of the state is
    window ``windows[i]`` of ``store`` (set ``windows`` to the planned rows).
    """

    def __init__(self, *, predictor, store, windows, encoder, normalizer, context: int) -> None:
        super().__init__(predictor=predictor)
        self.store, self.windows, self.encoder = store, windows, encoder
        self.normalizer, self.context = normalizer, context
        self.renderer = renderer_of(store.info(int(windows[0, 0]))["metadata"])

    def _world(self, episode: int):
        return world_of(self.store.info(episode)["metadata"])

    def true_latents(self, row: int, local_poses: torch.Tensor) -> torch.Tensor:
        """Encoded frames (M, n, d) at poses (M, 3) given in the start frame of window ``row``."""
        episode, start = (int(v) for v in self.windows[row])
        origin = torch.tensor(
            np.array(self.store.pose(episode)[start + self.context - 1]), dtype=torch.float32
        )  # (3,) world pose of the start frame
        heading = origin[2].expand(len(local_poses))
        xy = origin[:2] + rotate(local_poses[:, :2].float(), heading)  # (M, 2)
        world = torch.cat((xy, (heading + local_poses[:, 2])[:, None]), dim=1)  # (M, 3)
        pixels = self.renderer.render(self._world(episode), world.double().numpy())
        with torch.no_grad():
            out = self.encoder(TensorDict({keys.PIXELS: torch.from_numpy(pixels)}, [len(pixels)]))
        return out[keys.LATENT].float()

    def candidate_costs(self, state, actions: torch.Tensor) -> torch.Tensor:
        goal = state[keys.GOAL_LATENT]  # (W, n, d)
        finals = plan_to_poses(actions, self.normalizer)[..., -1, :]  # (W, N, 3)
        costs = [
            goal_cost(self.true_latents(row, finals[row]), goal[row])
            for row in range(finals.shape[0])
        ]
        return torch.stack(costs)  # (W, N)


def run(
    out: Path, windows: int, seeds: list[int], mppi: dict | None = None, progress: bool = True
) -> dict:
    config = PlanCastConfig.from_run(out)
    config.budget.windows, config.progress = windows, False
    config.budget.mppi = {**config.budget.mppi, **(mppi or {})}
    context = EvaluationContext(setup_of(config))
    chunk = config.budget.open_loop_batch  # the main job's chunks: the same random draws
    store, batch = context.store, context.open_loop_batch
    predictor, normalizer, policy = context.models
    w, horizon = context.context_frames, context.mppi.horizon
    wm_env = JEPAWorldModelEnv(predictor=predictor)
    oracle_env = OracleLatentEnv(
        predictor=predictor,
        store=store,
        windows=batch.windows,
        encoder=context.wm_encoder,
        normalizer=normalizer,
        context=w,
    )
    g = context.generator
    prior = PolicyPrior(policy, normalizer=normalizer)
    methods = {
        "Octo-WM (world model)": OctoWMBaseline(wm_env, prior=prior, horizon=horizon, generator=g),
        "Octo-WM (oracle)": OctoWMBaseline(oracle_env, prior=prior, horizon=horizon, generator=g),
        "PiJEPA (world model)": PolicyPriorMPPIPlanner(
            wm_env, prior=prior, config=context.mppi, generator=g
        ),
        "PiJEPA (oracle)": PolicyPriorMPPIPlanner(
            oracle_env, prior=prior, config=context.mppi, generator=g
        ),
    }
    chunks = [slice(i, i + chunk) for i in range(0, len(batch.windows), chunk)]

    def plan_all(method, seed: int) -> torch.Tensor:
        """Plans (W, H, A), batch by batch and seeded as the main job plans (the same draws)."""
        plans = []
        for sl in seeded_chunks(g, seed, len(batch.windows), chunk):
            oracle_env.windows = batch.windows[sl]
            with torch.no_grad():
                plans.append(method(batch.observations[sl].clone())[keys.PLAN])
        return torch.cat(plans)

    def draw_samples(seed: int) -> torch.Tensor:
        """The policy's samples (W, N_pi, H, A): those every method starts from."""
        with torch.no_grad():
            return torch.cat(
                [
                    prior.samples(batch.observations[sl].clone(), horizon=horizon, generator=g)
                    for sl in seeded_chunks(g, seed, len(batch.windows), chunk)
                ]
            )

    rows: dict[str, list[dict]] = {}
    separation: list[dict[str, float]] = []
    bar = progress_bar(total=len(seeds) * (len(methods) + 1), desc="oracle", disable=not progress)
    for seed in seeds:
        samples = draw_samples(seed)  # the samples every method below starts from
        poses = plan_to_poses(samples, normalizer)  # (W, N_pi, H, 3)
        gt = batch.gt_poses[:, None].expand_as(poses)
        final = (poses[..., -1, :2] - gt[..., -1, :2]).norm(dim=-1)  # (W, N_pi)
        best = final.argmin(-1)[:, None, None, None].expand(-1, 1, *poses.shape[-2:])
        oracle_env.windows = batch.windows
        separation.append(_separation(wm_env, oracle_env, batch, samples, poses, chunks))
        for name, picked in (
            ("Octo (mean of samples)", plan_to_poses(samples.mean(1), normalizer)),
            ("best sample by true error", poses.gather(1, best).squeeze(1)),
        ):
            rows.setdefault(name, []).append(_errors(picked, batch.gt_poses))
        bar.update()
        for name, method in methods.items():
            plan = plan_all(method, seed)
            rows.setdefault(name, []).append(
                _errors(plan_to_poses(plan, normalizer), batch.gt_poses)
            )
            bar.update()
    bar.close()
    table = {
        name: {k: float(np.mean([r[k] for r in per_seed])) for k in per_seed[0]}
        for name, per_seed in rows.items()
    }
    return {
        "windows": len(batch.windows),
        "seeds": seeds,
        "mppi": vars(context.mppi),
        "table": table,
        "recovery": recovery(table),
        "separation": {k: float(np.mean([s[k] for s in separation])) for k in separation[0]},
    }


def _separation(wm_env, oracle_env, batch, samples, poses, chunks) -> dict[str, float]:
    """How the world model separates the policy's samples (:func:`candidate_separation`)."""
    with torch.no_grad():
        predicted = torch.cat(
            [
                wm_env.final_latents(wm_env.reset(batch.observations[sl].clone()), samples[sl])
                for sl in chunks
            ]
        )  # (W, N_pi, n, d)
    finals = poses[..., -1, :]  # (W, N_pi, 3) end poses in each window's start frame
    true = torch.stack([oracle_env.true_latents(row, finals[row]) for row in range(len(finals))])
    return candidate_separation(predicted, true, batch.observations[keys.GOAL_LATENT])


def recovery(table: dict) -> dict[str, float]:
    """Share of the best-of-N_pi gain over the samples' mean that each method recovers.

    ``(e(mean of samples) - e(method)) / (e(mean of samples) - e(best sample))`` on
    ATE XY Final: 0 is Octo, 1 the best policy sample every time. The oracle rows
    are the limit of the cost itself; the world-model rows add its prediction error.
    """
    base = table["Octo (mean of samples)"]["ate_xy_final"]
    gain = base - table["best sample by true error"]["ate_xy_final"]
    return {
        name: (base - r["ate_xy_final"]) / gain
        for name, r in table.items()
        if name.startswith(("Octo-WM", "PiJEPA")) and gain > 0
    }


def _errors(poses: torch.Tensor, gt: torch.Tensor) -> dict[str, float]:
    errs = trajectory_errors(poses, gt)
    return {k: float(errs[k].mean()) for k in ("ate_xy_rmse", "ate_xy_final", "ate_hdg_rmse")}


def main(argv: list[str] | None = None) -> int:
    with ExitStack() as held:  # the run folder's lock, held to the end (folder_lock)
        return _main(argv, held)


def _main(argv: list[str] | None, held: ExitStack) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", default="runs/plan_cast", help="a finished plan_cast.py output folder")
    p.add_argument("--windows", type=int, default=200, help="validation windows (the main job's)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument(
        "--mppi",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="MPPIConfig overrides for PiJEPA, e.g. std_max=0.2 num_samples=64",
    )
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument(
        "--json", default=None, help="also write the table here (default: OUT/oracle.json)"
    )
    p.add_argument("--no-progress", "--quiet", dest="quiet", action="store_true")
    a = p.parse_args(argv)
    out = Path(a.out)
    if not (out / "summary.json").is_file():
        p.error(f"{out} holds no trained world model: run examples/plan_cast.py --out {out} first")
    hold_for_script(p, out, held)  # a run still being written is not read
    if a.windows < 1:
        p.error(f"--windows: expected >= 1, found {a.windows}")
    if len(set(a.seeds)) != len(a.seeds):
        p.error(f"--seeds: expected distinct seeds, found {a.seeds}")
    try:
        check_threads(a.threads, "--threads")
        check_output_file(a.json, "--json")
    except ValueError as e:
        p.error(str(e))
    torch.set_num_threads(a.threads)
    mppi = {}
    for item in a.mppi:
        field, sep, value = item.partition("=")
        if not sep:
            p.error(f"--mppi: expected FIELD=VALUE, found {item!r}")
        mppi[field] = json.loads(value) if value[:1] in "-.0123456789tfn[{" else value
    try:
        budget = PlanCastConfig.from_run(out).budget
    except (TypeError, ValueError, FileNotFoundError) as e:
        p.error(f"{out}: its config.json no longer describes a usable run ({e})")
    try:  # merged into the run's own settings, as run() does, and checked like them
        dataclasses.replace(budget, mppi={**budget.mppi, **mppi})
    except (TypeError, ValueError) as e:
        p.error(f"--mppi: {e}")
    result = run(out, a.windows, a.seeds, mppi=mppi, progress=not a.quiet)
    print(f"{result['windows']} windows x {len(a.seeds)} seeds (mean over windows, then seeds)")
    print("| Method | ATE XY RMSE (m) | ATE XY Final (m) | ATE Hdg RMSE (deg) |")
    print("|---|---|---|---|")
    for name, r in result["table"].items():
        print(
            f"| {name} | {r['ate_xy_rmse']:.4f} | {r['ate_xy_final']:.4f} | "
            f"{r['ate_hdg_rmse']:.2f} |"
        )
    print("\nShare of the best-of-N_pi gain recovered (ATE XY Final):")
    for name, share in result["recovery"].items():
        print(f"- {name}: {share:.2f}")
    sep = result["separation"]
    print(
        "\nHow the world model separates the policy's samples (their true final latents: the "
        "frames rendered at their end poses):\n"
        f"- terminal latent MSE: {sep['terminal_mse']:.4f}\n"
        f"- share of the samples' differences left unexplained: {sep['unexplained_difference']:.3f}"
        " (0: exact, 1: one outcome predicted for all)\n"
        f"- their predicted size (mean square, true = 1): {sep['difference_power']:.3f}, "
        f"cosine with the true ones: {sep['difference_cosine']:.3f}\n"
        f"- its pick agrees with the true latents' pick: {sep['pick_agreement']:.3f}\n"
        f"- Spearman of its costs against the true ones: {sep['rank_correlation']:.3f}"
    )
    atomic_write_json(a.json or out / "oracle.json", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
