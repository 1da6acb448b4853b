"""Swap planners over one JEPAWorldModelEnv without touching anything else.

The same env (a trained world model, or an untrained one for a dry run) is
planned over by torchrl's own ``CEMPlanner`` and ``MPPIPlanner`` and by
pijepa_trl's ``PolicyPriorMPPIPlanner`` (Default MPPI prior here): each is a
TensorDict -> TensorDict module writing ``"action"``. For each planner the
script prints the planning time and the paper's terminal cost (eq. plan_cost)
of the action sequence it ends with, scored by ``env.candidate_costs``.

Usage:
    python examples/swap_planners.py                      # untrained model, synthetic latents
    python examples/swap_planners.py --wm RUN --data DATA --cache CACHE   # trained WM, NavWorld val windows
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from torchrl.modules import CEMPlanner, MPPIPlanner, ValueOperator
from torchrl.objectives.value import TDLambdaEstimator

from pijepa_trl import keys
from pijepa_trl.planners import GaussianPrior, MPPIConfig, PolicyPriorMPPIPlanner
from pijepa_trl.world_model import FrameCausalPredictor, JEPAWorldModelEnv, PredictorConfig


def observations_from_data(args, predictor, normalizer, count):
    """(count,) observation TensorDict: context latents + actions, goal = the frame H steps later."""
    from pijepa_trl.data.episodes import EpisodeStore
    from pijepa_trl.data.windows import eval_windows
    from pijepa_trl.encoders.cache import FeatureCache
    from pijepa_trl.world_model import LatentWindows

    w, H = predictor.config.window, args.horizon
    store = EpisodeStore(args.data)
    cache = FeatureCache(args.cache, store=store)
    cache.check_aligned(store)
    # one more leading frame so that the first context frame's incoming action is known
    windows = eval_windows(store, split="val", context=w + 1, horizon=H, count=count, seed=0)
    batch = LatentWindows(
        store=store, cache=cache, split="val", context=w + 1, horizon=H, normalizer=normalizer
    ).gather(windows)
    z, a = batch[keys.LATENT], batch[keys.ACTION]  # (B, w+1+H, n, d), (B, w+H, 4)
    return (
        TensorDict(
            {
                keys.LATENT_CONTEXT: z[:, 1 : w + 1],
                keys.ACTION_CONTEXT: a[:, :w],  # action_context[j] led to context frame j
                keys.GOAL_LATENT: z[:, w + H],
            },
            [len(windows)],
        ),
        a[:, w : w + H],
    )


def load_world_model_or_exit(parser, path):
    """The world model at ``path``, or one ``error:`` line naming why it cannot be loaded."""
    from pijepa_trl.world_model import load_world_model

    try:
        return load_world_model(path)
    except (FileNotFoundError, ValueError, KeyError) as e:
        parser.error(f"--wm: {e}")


def synthetic_observations(predictor, count, generator):
    cfg = predictor.config
    w, n, d = cfg.window, cfg.num_tokens, cfg.token_dim
    return TensorDict(
        {
            keys.LATENT_CONTEXT: torch.randn(count, w, n, d, generator=generator),
            keys.ACTION_CONTEXT: torch.rand(count, w, cfg.action_dim, generator=generator) * 2 - 1,
            keys.GOAL_LATENT: torch.randn(count, n, d, generator=generator),
        },
        [count],
    ), None


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--wm", default=None, help="world-model checkpoint or train-wm --out folder"
    )
    parser.add_argument("--data", default=None, help="episode store (with --wm)")
    parser.add_argument("--cache", default=None, help="feature cache of --data (with --wm)")
    parser.add_argument(
        "--episodes", type=int, default=4, help="observations planned at once (batch)"
    )
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--candidates", type=int, default=32)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--top-k", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for name in ("episodes", "horizon", "candidates", "iterations"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}: expected >= 1, found {getattr(args, name)}")
    try:  # the planners' own checks (top-k among the candidates...), before any work
        MPPIConfig(
            horizon=args.horizon,
            iterations=args.iterations,
            num_samples=args.candidates,
            num_elites=args.top_k,
        )
    except ValueError as e:
        parser.error(str(e))

    gen = torch.Generator().manual_seed(args.seed)
    if args.wm is not None:
        if args.data is None or args.cache is None:
            parser.error("--wm needs --data and --cache")
        predictor = load_world_model_or_exit(parser, args.wm)
        normalizer = predictor.normalizer
        try:
            obs, true_actions = observations_from_data(args, predictor, normalizer, args.episodes)
        except (FileNotFoundError, ValueError) as e:  # a store, a cache or windows that miss
            parser.error(str(e))
    else:
        torch.manual_seed(args.seed)
        predictor = FrameCausalPredictor(config=PredictorConfig(mlp_ratio=2.0)).eval()
        with (
            torch.no_grad()
        ):  # an untrained model copies the last frame: perturb it so actions matter
            for module in (predictor.modulation[-1], predictor.out_proj):
                module.weight.normal_(0, 0.05, generator=gen)
        obs, true_actions = synthetic_observations(predictor, args.episodes, gen)
    for p in predictor.parameters():
        p.requires_grad_(False)

    env = JEPAWorldModelEnv(predictor=predictor)
    state = env.reset(obs)
    H, N, J, K = args.horizon, args.candidates, args.iterations, args.top_k

    value = ValueOperator(lambda z: torch.zeros(*z.shape[:-2], 1), in_keys=[keys.GOAL_LATENT])
    planners = {
        "torchrl CEMPlanner": CEMPlanner(
            env, planning_horizon=H, optim_steps=J, num_candidates=N, top_k=K
        ),
        "torchrl MPPIPlanner": MPPIPlanner(
            env,
            TDLambdaEstimator(gamma=1.0, lmbda=1.0, value_network=value),
            # torchrl's MPPI weights exp(temperature * advantage) without subtracting the
            # max: with returns of ~ -1e3 (H steps of latent distances) a temperature of
            # 0.8 underflows to 0/0 = NaN actions (our env rejects them). A small one works.
            temperature=1e-3,
            planning_horizon=H,
            optim_steps=J,
            num_candidates=N,
            top_k=K,
        ),
        "pijepa PolicyPriorMPPIPlanner (Default MPPI)": PolicyPriorMPPIPlanner(
            env,
            prior=GaussianPrior(),
            config=MPPIConfig(horizon=H, iterations=J, num_samples=N, num_elites=K),
            generator=gen,
        ),
    }
    results = {}
    with torch.no_grad():
        if true_actions is not None:
            gt = env.candidate_costs(state, true_actions[:, None])[:, 0]
            print(f"{'ground-truth actions':48s} terminal cost {gt.mean():.4f}")
            results["ground truth"] = float(gt.mean())
        zero = env.candidate_costs(state, torch.zeros(args.episodes, 1, H, 4))[:, 0]
        print(f"{'all-zero actions':48s} terminal cost {zero.mean():.4f}")
        for name, planner in planners.items():
            torch.manual_seed(args.seed)
            td = state.clone()
            start = time.perf_counter()
            out = planner(td)
            elapsed = time.perf_counter() - start
            action = out[keys.ACTION]  # (B, 4): the first action of the plan
            assert action.shape == (args.episodes, 4) and torch.isfinite(action).all()
            # terminal cost of "repeat the first action H times" (torchrl planners return one action)
            plan = out.get(keys.PLAN, None)
            seq = plan if plan is not None else action[:, None].expand(-1, H, -1)
            cost = env.candidate_costs(state, seq[:, None])[:, 0]
            label = "plan" if plan is not None else "first action x H"
            print(f"{name:48s} {elapsed * 1000:8.1f} ms  terminal cost ({label}) {cost.mean():.4f}")
            results[name] = float(cost.mean())
    return results


if __name__ == "__main__":
    main()
