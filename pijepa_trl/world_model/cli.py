"""``pijepa train-wm``: train the JEPA world model on a feature cache."""

from __future__ import annotations

import argparse
import json


def _bptt(text: str) -> int | None:
    return None if text.lower() in ("none", "0", "full") else int(text)


def register(subparsers) -> None:
    """Add the ``train-wm`` subcommand."""
    from pijepa_trl.training import TrainerConfig
    from pijepa_trl.world_model.config import PredictorConfig
    from pijepa_trl.world_model.loss import WorldModelLossConfig

    pc, lc, tc = PredictorConfig(), WorldModelLossConfig(), TrainerConfig()
    p = subparsers.add_parser(
        "train-wm",
        help="train the JEPA world model (predictor) on a feature cache",
        description=(
            "Train the frame-causal AdaLN predictor on cached latents with the teacher-forced + "
            "multi-step rollout loss (truncated BPTT). Resumable: run again with the same --out. "
            "Under torchrun, trains data-parallel (gloo on CPU)."
        ),
    )
    p.add_argument("--data", required=True, help="episode store folder")
    p.add_argument("--cache", required=True, help="feature cache of that store (pijepa encode)")
    p.add_argument(
        "--out", required=True, help="output folder (checkpoint.pt, logs, action_normalizer.json)"
    )
    g = p.add_argument_group("predictor")
    g.add_argument("--width", type=int, default=pc.width)
    g.add_argument("--depth", type=int, default=pc.depth)
    g.add_argument("--heads", type=int, default=pc.heads)
    g.add_argument(
        "--window", type=int, default=pc.window, help="frames attended (also the context)"
    )
    g.add_argument("--mlp-ratio", type=float, default=pc.mlp_ratio)
    g.add_argument("--action-hidden", type=int, default=pc.action_hidden)
    g = p.add_argument_group("loss")
    g.add_argument(
        "--context", type=int, default=None, help="rollout context frames (default: --window)"
    )
    g.add_argument("--rollout-steps", type=int, default=lc.rollout_steps, help="K_roll")
    g.add_argument("--bptt", type=_bptt, default=None, help="truncation length (default: full)")
    g.add_argument("--one-step-weight", type=float, default=lc.one_step_weight)
    g.add_argument("--rollout-weight", type=float, default=lc.rollout_weight)
    g = p.add_argument_group("optimisation")
    g.add_argument("--steps", type=int, default=800)
    g.add_argument("--batch-size", type=int, default=32)
    g.add_argument("--lr", type=float, default=2e-3)
    g.add_argument("--weight-decay", type=float, default=tc.weight_decay)
    g.add_argument("--warmup-steps", type=int, default=50)
    g.add_argument("--grad-clip", type=float, default=tc.grad_clip)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--device", default="cpu")
    g.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch intra-op threads (default: torch's); 1 is much faster on a busy 2-core machine",
    )
    g.add_argument("--logger", default="csv", choices=("csv", "tensorboard", "none"))
    g.add_argument("--log-every", type=int, default=50)
    g.add_argument("--eval-every", type=int, default=0)
    g.add_argument("--ckpt-every", type=int, default=500)
    g.add_argument("--stop-after", type=int, default=None, help="stop (resumably) at this step")
    g = p.add_argument_group("validation")
    g.add_argument("--eval-horizon", type=int, default=8)
    g.add_argument("--eval-count", type=int, default=256)
    g.add_argument("--eval-split", default="val")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=run_train_wm)


def run_train_wm(args: argparse.Namespace) -> int:
    """Handler of ``pijepa train-wm``: prints the final validation metrics as JSON (rank 0)."""
    from pijepa_trl.encoders.cache import FeatureCache
    from pijepa_trl.training import TrainerConfig
    from pijepa_trl.training.distributed import process_rank, shutdown_distributed
    from pijepa_trl.world_model.config import PredictorConfig
    from pijepa_trl.world_model.loss import WorldModelLossConfig
    from pijepa_trl.world_model.train import WorldModelEvalConfig, train_world_model

    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    n, d = FeatureCache(args.cache).tokens_shape
    predictor = PredictorConfig(
        num_tokens=n,
        token_dim=d,
        width=args.width,
        depth=args.depth,
        heads=args.heads,
        window=args.window,
        mlp_ratio=args.mlp_ratio,
        action_hidden=args.action_hidden,
    )
    loss = WorldModelLossConfig(
        context=args.context or args.window,
        rollout_steps=args.rollout_steps,
        bptt=args.bptt,
        one_step_weight=args.one_step_weight,
        rollout_weight=args.rollout_weight,
    )
    trainer = TrainerConfig.from_cli(
        args,
        exp_name="world_model",
        progress=not args.quiet,
        stop_after=args.stop_after,
    )
    evalc = WorldModelEvalConfig(
        split=args.eval_split, horizon=args.eval_horizon, count=args.eval_count
    )
    try:
        summary = train_world_model(
            data=args.data,
            cache=args.cache,
            predictor_config=predictor,
            loss_config=loss,
            trainer_config=trainer,
            eval_config=evalc,
        )
        rank = process_rank()
    finally:
        shutdown_distributed()
    if rank != 0:  # under torchrun only rank 0 evaluates: one summary line, not one per rank
        return 0
    ev = summary["eval"]
    print(
        json.dumps(
            {
                "out": args.out,
                "step": summary["step"],
                "elapsed_s": round(summary["elapsed_s"], 1),
                "rollout_mse_final": ev.get("rollout_mse_final"),
                "copy_mse_final": ev.get("copy_mse_final"),
                "final_ratio_to_copy": ev.get("final_ratio_to_copy"),
                "rollout_mse_per_step": [
                    ev.get(f"rollout_mse_h{k}") for k in range(1, args.eval_horizon + 1)
                ],
                "copy_mse_per_step": [
                    ev.get(f"copy_mse_h{k}") for k in range(1, args.eval_horizon + 1)
                ],
            }
        )
    )
    return 0
