"""``pijepa train-policy``: train the Octo-style policy on cached features."""

from __future__ import annotations

import argparse
import json

from pijepa_trl.policy.train import PRESETS, PolicyTrainingConfig


def register(subparsers) -> None:
    """Add ``train-policy`` to the ``pijepa`` console script."""
    p = subparsers.add_parser(
        "train-policy",
        help="train the language-conditioned diffusion policy (the action prior)",
        description=(
            "Train the Octo-style diffusion policy on an episode store and its feature cache "
            "(`pijepa encode`). Checkpoints go to OUT/checkpoint.pt (resumable)."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--data", required=True, help="episode store folder")
    p.add_argument("--features", required=True, help="feature cache folder of that store")
    p.add_argument("--out", required=True, help="output folder (checkpoint, logs)")
    p.add_argument("--preset", choices=PRESETS, default="embedded", help="model size")
    p.add_argument("--horizon", type=int, default=8, help="action chunk length H")
    p.add_argument("--history", type=int, default=1, help="latent frames per observation")
    p.add_argument("--obs-pool", type=int, default=None, help="pool encoder tokens to this many")
    p.add_argument("--diffusion-steps", type=int, default=20, help="DDPM steps")
    p.add_argument(
        "--pooled-normalizer",
        action="store_true",
        help="one (4,) bound set for all chunk steps instead of per-step (H, 4) bounds",
    )
    p.add_argument("--original-weight", type=float, default=1.0, help="dataset weight, original")
    p.add_argument(
        "--counterfactual-weight", type=float, default=1.0, help="dataset weight, counterfactual"
    )
    p.add_argument("--loss-repeats", type=int, default=2, help="noise draws per observation")
    p.add_argument("--text-encoder", default="navworld", help="'navworld' or 't5'")
    p.add_argument("--text-weights", default=None, help="local T5 folder (for --text-encoder t5)")
    p.add_argument(
        "--no-preload",
        action="store_true",
        help="read latents from the memory-mapped cache per batch instead of loading them once",
    )
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--warmup-steps", type=int, default=100)
    p.add_argument("--grad-clip", type=float, default=1.0)
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--eval-every", type=int, default=0)
    p.add_argument("--ckpt-every", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)"
    )
    p.add_argument("--logger", choices=("csv", "tensorboard", "none"), default="csv")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument(
        "--no-resume", action="store_true", help="start over even if OUT has a checkpoint"
    )
    p.set_defaults(handler=_train_policy)


def _train_policy(args: argparse.Namespace) -> int:
    from pijepa_trl.data.episodes import EpisodeStore
    from pijepa_trl.encoders.cache import FeatureCache
    from pijepa_trl.policy.train import train_policy
    from pijepa_trl.training import TrainerConfig

    if args.threads is not None:
        import torch

        if args.threads < 1:
            raise ValueError(f"--threads: expected >= 1, found {args.threads}")
        torch.set_num_threads(args.threads)
    store = EpisodeStore(args.data)
    cache = FeatureCache(args.features, store=store)
    config = PolicyTrainingConfig(
        preset=args.preset,
        horizon=args.horizon,
        history=args.history,
        obs_pool=args.obs_pool,
        diffusion_steps=args.diffusion_steps,
        per_step_normalizer=not args.pooled_normalizer,
        original_weight=args.original_weight,
        counterfactual_weight=args.counterfactual_weight,
        loss_repeats=args.loss_repeats,
        text_encoder=args.text_encoder,
        text_weights=args.text_weights,
        preload=not args.no_preload,
    )
    trainer_config = TrainerConfig.from_cli(
        args,
        exp_name="policy",
        progress=not args.no_progress,
        resume=not args.no_resume,
    )
    from pijepa_trl.training.distributed import process_rank, shutdown_distributed

    try:
        _, result = train_policy(
            store=store, cache=cache, trainer_config=trainer_config, config=config
        )
        rank = process_rank()
    finally:
        shutdown_distributed()
    if rank != 0:  # under torchrun, one summary (rank 0's)
        return 0
    summary = {
        "checkpoint": result["checkpoint"],
        "step": result["step"],
        "elapsed_s": round(result["elapsed_s"], 1),
        "train": result["train"],
        "eval": result["eval"],
    }
    print(json.dumps(summary, indent=2, sort_keys=True))
    return 0
