"""Planner benchmark: ratios measured side by side in one process.

For the embedded default (NavWorld encoder tokens n=16, d=64; the default
``PredictorConfig``, context w=3; the embedded policy preset) at the paper's
J=4, N=32, K=4, H=8, it prints:

* ``peak_fraction``: achieved FLOP/s of our MPPI stage (its FLOPs counted with
  ``torch.utils.flop_counter.FlopCounterMode``, over its measured time) / the
  machine's fp32 GEMM rate (a ``--gemm-size`` square matmul timed in the same
  rounds, same threads) (target >= 0.35 on the 2-core CPU);
* ``vs_torchrl``: torchrl's ``MPPIPlanner`` time / ours, same env (the
  ``JEPAWorldModelEnv``), same state, same J, N, K, H (target >= 3);
* ``vs_floor``: our MPPI stage / the predictor floor: the J rollouts of N
  candidates over H steps by the planning kernel alone
  (:meth:`FrameCausalPredictor.final_prediction`, cache prefilled outside the
  timer): what the planner adds around the world model (target <= 1.25);
* ``vs_matmul_floor``: our MPPI stage / its bare matmuls: every matmul
  (mm, addmm, bmm) one plan dispatches, recorded with its shapes and replayed
  alone on random operands: the compute floor of this predictor at these shapes
  (no target: it says how much is not matmul; on CUDA the attention runs in the
  fused ``scaled_dot_product_attention`` kernel, which the replay leaves out);
* ``fast_rollout_speedup``: our MPPI stage scoring through the per-step autograd
  rollout (``JEPAWorldModelEnv(fast_rollout=False)``, the path before the inference
  rollout) / the default inference rollout;
* ``kv_speedup``: an uncached rollout (every step re-runs the w-frame window) /
  the KV-cached rollout, both for N candidates from the same context;
* ``batch_speedup``: 16 calls planning one episode each / one call planning 16
  (target >= 3 on a GPU; ``--episodes`` changes 16);
* ``prior_over_mppi``: the policy prior (N_pi=4 diffusion samples, transform T,
  world-model normalisation) / the MPPI stage (target <= 1; the paper's ~6).

With ``--compile``, the same planner scoring through the compiled rollout
(``JEPAWorldModelEnv(compile_rollout=True)``) is timed beside the others and adds
``peak_fraction_compiled``, ``vs_torchrl_compiled`` (same targets) and
``compiled_speedup`` (eager MPPI stage / compiled); ``setup`` records the first
compiled plan's time (compilation included: cold, or from inductor's disk cache).
``--compile-steps K`` compiles graphs of K steps (``compile_rollout=K``; default 1,
8 = the plan's whole horizon in one graph, minutes to compile cold).
That the compiled plans equal the eager ones is tested
(``tests/world_model/test_compiled_rollout.py``), not measured here: the models
here are untrained.

``--latents 256x384 --predictor paper`` times one plan for DINOv2 ViT-S-sized
latents with a predictor of the size of the world models the paper builds on
(DINO-WM / JEPA-WMs: width 384, depth 6, 16 heads; the paper states no size);
``--device cuda`` runs everything on the GPU (and its GEMM rate).

Models are untrained (timing does not need weights). Every time is the best of
``--repeats`` rounds after ``--warmup`` rounds, the measured functions run
round-robin within each round so that background load hits them alike; on CUDA
the device is synchronised around each run. ``--clock cpu`` uses process CPU
time (meaningful with ``--threads 1``), for shared machines.

Usage:
    python benchmarks/bench_planner.py [--json PATH] [--repeats 5] [--threads N] [--device cpu]
        [--tiny] [--latents NxD] [--predictor {default,paper}] [--compile [--compile-steps K]]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode
from torchrl.modules import MPPIPlanner

from pijepa_trl import keys
from pijepa_trl.configuration import check_device, check_output_file, check_threads
from pijepa_trl.io import atomic_write_json
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.planners import GaussianPrior, MPPIConfig, PolicyPrior, PolicyPriorMPPIPlanner
from pijepa_trl.planners.testing import RolloutAdvantage
from pijepa_trl.policy import OctoPolicy, OctoPolicyModule
from pijepa_trl.policy.diffusion import DiffusionHeadConfig
from pijepa_trl.policy.model import OctoPolicyConfig
from pijepa_trl.policy.train import PolicyTrainingConfig
from pijepa_trl.policy.transformer import TransformerConfig
from pijepa_trl.world_model import FrameCausalPredictor, JEPAWorldModelEnv, PredictorConfig

TARGETS = {
    "peak_fraction": (">=", 0.35),
    "vs_torchrl": (">=", 3.0),
    "vs_floor": ("<=", 1.25),
    "batch_speedup": (">=", 3.0),
    "prior_over_mppi": ("<=", 1.0),
    "peak_fraction_compiled": (">=", 0.35),
    "vs_torchrl_compiled": (">=", 3.0),
}


def interleaved_times(
    fns: dict[str, Callable[[], object]],
    *,
    repeats: int,
    warmup: int,
    device: torch.device,
    clock: str,
) -> dict[str, float]:
    """Best time (s) of each function over ``repeats`` rounds, run round-robin.

    Interleaving exposes every function to the same background load, and the
    minimum discards the runs other processes slowed down. ``clock="cpu"``
    measures this process's CPU time (robust on a shared machine with
    ``--threads 1``); ``"wall"`` the elapsed time (synchronised on CUDA).
    """
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    now = time.process_time if clock == "cpu" else time.perf_counter
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for name, fn in fns.items():
            sync()
            start = now()
            fn()
            sync()
            best[name] = min(best[name], now() - start)
    return best


#: The matmul ops a plan's floor replays (what FlopCounterMode counts, less convolutions).
#: Under inference mode (the eager planning rollout) ``linear`` and ``matmul`` reach a
#: dispatch mode whole, not as the ``addmm`` and ``bmm`` they become under ``no_grad``.
_MATMULS = ("mm", "addmm", "bmm", "baddbmm", "linear", "matmul")


class MatmulRecorder(TorchDispatchMode):
    """Records every matmul dispatched inside it: (op, operand shapes, dtype, device)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        if name in _MATMULS:
            tensors = [a for a in args if isinstance(a, torch.Tensor)]
            self.calls.append(
                (name, [tuple(t.shape) for t in tensors], tensors[0].dtype, tensors[0].device)
            )
        return func(*args, **(kwargs or {}))


def matmul_replay(calls: list[tuple]) -> Callable[[], None]:
    """A function running the recorded matmuls alone, on random operands of the same shapes."""
    ops = {
        "mm": torch.mm,
        "addmm": torch.addmm,
        "bmm": torch.bmm,
        "baddbmm": torch.baddbmm,
        "linear": torch.nn.functional.linear,
        "matmul": torch.matmul,
    }
    prepared = [
        (ops[name], [torch.randn(s, dtype=dtype, device=device) for s in shapes])
        for name, shapes, dtype, device in calls
    ]

    def replay() -> None:
        for op, operands in prepared:
            op(*operands)

    return replay


def predictor_config(args: argparse.Namespace, n: int, d: int) -> PredictorConfig:
    """The world model timed: the default ``PredictorConfig``, the paper-sized one, or a tiny one."""
    if args.predictor == "paper":
        # the size of the DINO-WM / JEPA-WMs ViT predictors PiJEPA builds on
        return PredictorConfig(
            num_tokens=n,
            token_dim=d,
            width=384,
            depth=6,
            heads=16,
            action_hidden=384,
            mlp_ratio=4.0,
            window=args.context,
        )
    if args.tiny:
        return PredictorConfig(
            num_tokens=n,
            token_dim=d,
            width=8,
            depth=1,
            heads=2,
            window=args.context,
            action_hidden=8,
        )
    return PredictorConfig(num_tokens=n, token_dim=d, window=args.context)


def candidate_chunk(args: argparse.Namespace, device: torch.device) -> int | None:
    """``--candidate-chunk``: "auto" is all candidates at once on a GPU, the env's default on CPU."""
    if args.candidate_chunk == "auto":
        return None if device.type == "cuda" else 64
    return None if args.candidate_chunk == "none" else int(args.candidate_chunk)


def build(args: argparse.Namespace):
    """Untrained world-model env, policy module and normalisers for the benchmark."""
    torch.manual_seed(0)
    device = torch.device(args.device)
    n, d, text_dim, text_tokens = 16, 64, 64, 16
    if args.tiny:
        n, d, text_dim, text_tokens = 4, 8, 8, 4
    if args.latents is not None:
        n, d = args.latents
    wm_cfg = predictor_config(args, n, d)
    if args.tiny:
        pol_cfg = OctoPolicyConfig(
            latent_tokens=n,
            latent_dim=d,
            text_dim=text_dim,
            text_tokens=text_tokens,
            horizon=8,
            transformer=TransformerConfig(dim=8, depth=1, heads=2),
            head=DiffusionHeadConfig(hidden_dim=8, num_blocks=1, diffusion_steps=4),
        )
    else:
        pol_cfg = PolicyTrainingConfig().model_config(
            latent_tokens=n, latent_dim=d, text_dim=text_dim, text_tokens=text_tokens
        )
    predictor = FrameCausalPredictor(config=wm_cfg).to(device).eval()
    env = JEPAWorldModelEnv(
        predictor=predictor, device=device, candidate_chunk=candidate_chunk(args, device)
    )
    policy_norm = BoundsNormalizer(
        low=-torch.ones(8, 4) * 0.5, high=torch.ones(8, 4) * 0.5, per_step=True
    )
    wm_norm = BoundsNormalizer(
        low=torch.tensor([0.0, -0.2, -0.3, 0.9]), high=torch.tensor([0.4, 0.2, 0.3, 1.0])
    )
    policy = OctoPolicyModule(
        policy=OctoPolicy(config=pol_cfg).to(device).eval(), normalizer=policy_norm, num_samples=4
    )
    return env, policy, wm_norm, (n, d, text_dim, text_tokens)


def torchrl_planner(env: JEPAWorldModelEnv, cfg: MPPIConfig) -> MPPIPlanner:
    """torchrl's ``MPPIPlanner`` over ``env`` with the paper's J, N, K, H and lambda of ``cfg``,
    scored by the terminal reward (the paper's cost)."""
    return MPPIPlanner(
        env,
        RolloutAdvantage(terminal=True),
        temperature=cfg.temperature,
        planning_horizon=cfg.horizon,
        optim_steps=cfg.iterations,
        num_candidates=cfg.num_samples,
        top_k=cfg.num_elites,
    )


#: Mean squared goal distance per token of the benchmark's goals: the order of the main
#: job's plan costs (``summary.json``'s planner_search, 5-12). A goal drawn independently of
#: the context would cost about 2 d (128 at d = 64); torchrl's ``MPPIPlanner`` weighs its
#: elites by exp(lambda * reward) without subtracting the best, so there its weights
#: underflow to denormals or to 0 and some of its plans come out NaN.
GOAL_COST = 5.0


def observation(batch: int, dims, w: int, device: torch.device, seed: int = 0) -> TensorDict:
    """Random latent context, actions and instruction; the goal a small offset from the last frame."""
    n, d, text_dim, text_tokens = dims
    g = torch.Generator().manual_seed(seed)
    ctx = torch.randn(batch, w, n, d, generator=g)
    goal_offset = torch.randn(batch, n, d, generator=g) * (GOAL_COST / d) ** 0.5
    return TensorDict(
        {
            keys.LATENT_CONTEXT: ctx,
            keys.ACTION_CONTEXT: torch.rand(batch, w, 4, generator=g) * 2 - 1,
            keys.GOAL_LATENT: ctx[:, -1] + goal_offset,
            keys.LATENT: ctx[:, -1],
            keys.INSTRUCTION_TOKENS: torch.randn(batch, text_tokens, text_dim, generator=g),
        },
        [batch],
        device=device,
    )


def uncached_rollout(predictor: FrameCausalPredictor, ctx, act_ctx, actions) -> torch.Tensor:
    """Rollout without a KV cache: every step re-runs the whole w-frame window (B, n, d)."""
    z, a = ctx, act_ctx  # (B, w, n, d), (B, w, A): a[:, j] led to frame j
    for h in range(actions.shape[1]):
        taken = torch.cat((a[:, 1:], actions[:, h : h + 1]), dim=1)  # actions taken at the frames
        nxt = predictor.predict(z, taken)  # (B, n, d)
        z = torch.cat((z[:, 1:], nxt[:, None]), dim=1)
        a = taken
    return z[:, -1]


@torch.no_grad()
def run(args: argparse.Namespace) -> dict:
    device = torch.device(args.device)
    env, policy, wm_norm, dims = build(args)
    cfg = MPPIConfig()  # the paper's J, N, K, H, lambda, sigma bounds
    J, N, H = cfg.iterations, cfg.num_samples, cfg.horizon
    w = env.predictor.config.window
    timer = dict(repeats=args.repeats, warmup=args.warmup, device=device, clock=args.clock)

    obs1 = observation(1, dims, w, device)
    state1 = env.reset(obs1.select(keys.LATENT_CONTEXT, keys.ACTION_CONTEXT, keys.GOAL_LATENT))
    episodes = args.episodes
    obs16 = observation(episodes, dims, w, device, seed=1)
    state16 = env.reset(obs16.select(keys.LATENT_CONTEXT, keys.ACTION_CONTEXT, keys.GOAL_LATENT))
    states = [state16[i : i + 1] for i in range(episodes)]

    def our_planner(**rollout) -> PolicyPriorMPPIPlanner:
        """Our planner, seed 0, on the benchmark's env or on one scoring through ``rollout``
        (``JEPAWorldModelEnv`` options: the autograd or the compiled rollout)."""
        scorer = env
        if rollout:
            scorer = JEPAWorldModelEnv(
                predictor=env.predictor,
                device=device,
                candidate_chunk=env.candidate_chunk,
                **rollout,
            )
        generator = torch.Generator(device).manual_seed(0)
        return PolicyPriorMPPIPlanner(
            scorer, prior=GaussianPrior(), config=cfg, generator=generator
        )

    ours = our_planner()
    # the same planner scoring through the per-step autograd rollout (the path before the
    # inference rollout): what the fast path gains, same seed, same plans
    ours_autograd = our_planner(fast_rollout=False)
    theirs = torchrl_planner(env, cfg)
    # compute floor: J x H batched predictor steps on N candidates, cache prefilled outside
    pc = env.predictor.config
    last = state1[keys.LATENT_CONTEXT][:, -1].expand(N, pc.num_tokens, pc.token_dim).contiguous()
    cache = state1[keys.WM_CACHE].expand(N, *pc.cache_shape).contiguous()
    cand = torch.rand(N, H, 4, generator=torch.Generator().manual_seed(0)).to(device) * 2 - 1

    def floor():
        for _ in range(J):
            env.predictor.final_prediction(last, cand, cache)

    with FlopCounterMode(display=False) as counter:
        ours(state1.clone(False))
    plan_flops = counter.get_total_flops()
    with MatmulRecorder() as recorder:
        ours(state1.clone(False))
    matmul_floor = matmul_replay(recorder.calls)
    S = args.gemm_size
    ga = torch.randn(S, S, device=device)
    gb = torch.randn(S, S, device=device)

    fns = {}
    compiled = {}
    if args.compile:
        ours_compiled = our_planner(compile_rollout=args.compile_steps)
        start = time.perf_counter()
        ours_compiled(state1.clone(False))
        compiled["first_compiled_plan_s"] = time.perf_counter() - start
        fns["ours_compiled"] = lambda: ours_compiled(state1.clone(False))

    ctx = obs1[keys.LATENT_CONTEXT].expand(N, *obs1[keys.LATENT_CONTEXT].shape[1:]).contiguous()
    act = obs1[keys.ACTION_CONTEXT].expand(N, w, 4).contiguous()
    prior = PolicyPrior(policy, normalizer=wm_norm, num_samples=4)
    gen = torch.Generator(device).manual_seed(0)
    t = interleaved_times(
        {
            "ours": lambda: ours(state1.clone(False)),
            "ours_autograd": lambda: ours_autograd(state1.clone(False)),
            "torchrl": lambda: theirs(state1.clone()),
            "floor": floor,
            "matmul_floor": matmul_floor,
            "gemm": lambda: torch.mm(ga, gb),
            "cached": lambda: env.predictor.rollout(ctx, cand, past_actions=act[:, 1:]),
            "uncached": lambda: uncached_rollout(env.predictor, ctx, act, cand),
            "prior": lambda: prior(
                obs1, horizon=H, action_dim=4, dtype=torch.float32, generator=gen
            ),
            **fns,
        },
        **timer,
    )
    few = dict(timer, repeats=max(1, min(3, args.repeats)), warmup=min(1, args.warmup))
    t.update(
        interleaved_times(
            {
                "calls": lambda: [ours(s.clone(False)) for s in states],
                "one_call": lambda: ours(state16.clone(False)),
            },
            **few,
        )
    )
    t_ours, t_torchrl, t_floor = t["ours"], t["torchrl"], t["floor"]
    t_cached, t_uncached, t_prior = t["cached"], t["uncached"], t["prior"]
    t_16_calls, t_one_call = t["calls"], t["one_call"]
    gemm_flops = 2.0 * S**3 / t["gemm"]  # FLOP/s of the large fp32 matmul
    achieved = plan_flops / t_ours  # FLOP/s of our MPPI stage

    # a sanity check that the kv and uncached rollouts agree
    diff = (
        (
            env.predictor.rollout(ctx, cand, past_actions=act[:, 1:])[:, -1]
            - uncached_rollout(env.predictor, ctx, act, cand)
        )
        .abs()
        .max()
    )

    ratios = {
        "peak_fraction": achieved / gemm_flops,
        "vs_torchrl": t_torchrl / t_ours,
        "vs_floor": t_ours / t_floor,
        "vs_matmul_floor": t_ours / t["matmul_floor"],
        "kv_speedup": t_uncached / t_cached,
        "fast_rollout_speedup": t["ours_autograd"] / t_ours,
        "batch_speedup": t_16_calls / t_one_call,
        "prior_over_mppi": t_prior / t_ours,
    }
    times_compiled = {}
    if args.compile:
        t_compiled = t["ours_compiled"]
        ratios["peak_fraction_compiled"] = plan_flops / t_compiled / gemm_flops
        ratios["vs_torchrl_compiled"] = t_torchrl / t_compiled
        ratios["compiled_speedup"] = t_ours / t_compiled
        times_compiled["ours_mppi_compiled"] = 1e3 * t_compiled
    return {
        "ratios": ratios,
        "flops": {
            "plan_gflop": plan_flops / 1e9,
            "plan_matmuls": len(recorder.calls),
            "achieved_gflops": achieved / 1e9,
            "gemm_gflops": gemm_flops / 1e9,
            "gemm_size": S,
        },
        "times_ms": {
            "ours_mppi": 1e3 * t_ours,
            "torchrl_mppi": 1e3 * t_torchrl,
            "ours_mppi_autograd_rollout": 1e3 * t["ours_autograd"],
            "floor_J_rollouts": 1e3 * t_floor,
            "matmul_floor": 1e3 * t["matmul_floor"],
            f"gemm_{S}": 1e3 * t["gemm"],
            "rollout_kv_cached": 1e3 * t_cached,
            "rollout_uncached": 1e3 * t_uncached,
            "ours_16_calls": 1e3 * t_16_calls,
            "ours_one_call_16": 1e3 * t_one_call,
            "policy_prior": 1e3 * t_prior,
            **times_compiled,
        },
        "setup": {
            "J": J,
            "N": N,
            "K": cfg.num_elites,
            "H": H,
            "context_w": w,
            "tokens": list(dims[:2]),
            "predictor": {
                "preset": args.predictor,
                "width": pc.width,
                "depth": pc.depth,
                "heads": pc.heads,
                "mlp_ratio": pc.mlp_ratio,
            },
            "policy_diffusion_steps": policy.policy.config.head.diffusion_steps,
            "device": str(device),
            "device_name": device_name(device),
            "threads": torch.get_num_threads(),
            "repeats": args.repeats,
            "clock": args.clock,
            "warmup": args.warmup,
            "tiny": args.tiny,
            "episodes": episodes,
            "candidate_chunk": env.candidate_chunk,
            "kv_vs_uncached_max_abs_diff": float(diff),
            "compile": args.compile,
            "compile_steps": args.compile_steps if args.compile else None,
            **compiled,
        },
    }


def device_name(device: torch.device) -> str:
    """The card's name on CUDA, the CPU model elsewhere (for the report)."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return platform.processor() or platform.machine()


def parse_latents(text: str) -> tuple[int, int]:
    """``"256x384"`` -> (256, 384): tokens per frame and their dimension."""
    try:
        n, d = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected NxD with positive ints (e.g. 256x384), found {text!r}"
        ) from None
    if n < 1 or d < 1:
        raise argparse.ArgumentTypeError(f"expected NxD with positive ints, found {text!r}")
    return n, d


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="also write the results as JSON to this path")
    parser.add_argument(
        "--repeats",
        type=int,
        default=5,
        help="timed runs per measurement (median; at most 3 for the 16-episode ones)",
    )
    parser.add_argument("--warmup", type=int, default=1, help="untimed runs before timing")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's own)"
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=16,
        help="episodes for batch_speedup (one call vs this many)",
    )
    parser.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="wall time, or this process's CPU time (for a shared machine, with --threads 1)",
    )
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    parser.add_argument(
        "--context", type=int, default=3, help="world-model context w (>= 3 for the target)"
    )
    parser.add_argument(
        "--tiny",
        action="store_true",
        help="tiny policy and predictor (smoke test; --latents and --predictor paper still apply)",
    )
    parser.add_argument(
        "--latents",
        type=parse_latents,
        default=None,
        help="latent tokens NxD per frame (e.g. 256x384 for DINOv2 ViT-S; default 16x64)",
    )
    parser.add_argument(
        "--predictor",
        choices=("default", "paper"),
        default="default",
        help="the default PredictorConfig, or a paper-sized one (width 384, depth 6, 16 heads)",
    )
    parser.add_argument(
        "--gemm-size",
        type=int,
        default=1024,
        help="side of the square fp32 matmul that measures the machine's GEMM rate",
    )
    parser.add_argument(
        "--candidate-chunk",
        default="auto",
        help="JEPAWorldModelEnv candidate_chunk: an int, 'none' (all at once) or 'auto' "
        "(none on CUDA, 64 on CPU)",
    )
    parser.add_argument(
        "--compile",
        action="store_true",
        help="also time the planner on the torch.compile'd rollout (compiles on first use)",
    )
    parser.add_argument(
        "--compile-steps",
        type=int,
        default=1,
        help="with --compile: steps per compiled graph (1: seconds to compile; 8: the "
        "whole plan, faster, minutes to compile)",
    )
    args = parser.parse_args(argv)
    if args.compile_steps < 1:
        parser.error(f"--compile-steps: expected >= 1, found {args.compile_steps}")
    if args.compile_steps != 1 and not args.compile:
        parser.error("--compile-steps: only with --compile (it sets the compiled graphs)")
    if args.candidate_chunk not in ("auto", "none") and not (
        args.candidate_chunk.isdigit() and int(args.candidate_chunk) > 0
    ):
        parser.error(
            f"--candidate-chunk: expected a positive int, 'none' or 'auto', found {args.candidate_chunk!r}"
        )
    if args.gemm_size < 1:
        parser.error(f"--gemm-size: expected a positive int, found {args.gemm_size}")
    if args.repeats < 1 or args.warmup < 0 or args.context < 1 or args.episodes < 1:
        parser.error("expected --repeats >= 1, --warmup >= 0, --context >= 1, --episodes >= 1")
    try:
        check_threads(args.threads, "--threads")
        check_device(args.device)
        check_output_file(args.json, "--json")
    except ValueError as e:
        parser.error(str(e))
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    result = run(args)
    print(
        f"planner benchmark ({result['setup']['device']}: {result['setup']['device_name']}, {result['setup']['threads']} threads, "
        f"{result['setup']['clock']} clock, "
        f"J={result['setup']['J']} N={result['setup']['N']} K={result['setup']['K']} "
        f"H={result['setup']['H']} w={result['setup']['context_w']})"
    )
    for name, value in result["ratios"].items():
        target = TARGETS.get(name)
        note = ""
        if target is not None:
            op, bound = target
            ok = value >= bound if op == ">=" else value <= bound
            note = f"  (target {op} {bound}: {'met' if ok else 'MISSED'})"
        print(f"  {name:16s} {value:8.2f}{note}")
    for name, value in result["flops"].items():
        print(f"  {name:20s} {value:9.2f}")
    for name, value in result["times_ms"].items():
        print(f"  {name:20s} {value:9.2f} ms")
    if args.compile:
        setup = result["setup"]
        print(
            f"  first compiled plan {setup['first_compiled_plan_s']:.1f} s (compilation included)"
        )
    if args.json:
        atomic_write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
