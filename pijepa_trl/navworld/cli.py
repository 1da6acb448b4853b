"""``pijepa navworld ...`` subcommands (registered by :mod:`pijepa_trl.cli`)."""

from __future__ import annotations

import argparse
import json

from pijepa_trl.navworld.generator import DEFAULT_EPISODES


def _generate(args: argparse.Namespace) -> int:
    from pijepa_trl.navworld.generator import generate_dataset

    summary = generate_dataset(
        args.out,
        episodes=args.episodes,
        seed=args.seed,
        resolution=args.resolution,
        val_fraction=args.val_fraction,
        workers=args.workers,
        fov_deg=args.fov,
        progress=not args.no_progress,
    )
    print(json.dumps(summary))
    return 0


def register(subparsers) -> None:
    """Add ``navworld generate`` to the ``pijepa`` parser."""
    nav = subparsers.add_parser("navworld", help="the embedded NavWorld benchmark")
    sub = nav.add_subparsers(dest="navworld_command", metavar="SUBCOMMAND")
    gen = sub.add_parser("generate", help="generate a NavWorld episode store")
    gen.add_argument("--out", required=True, help="output folder (an episode store)")
    gen.add_argument(
        "--episodes", type=int, default=DEFAULT_EPISODES, help="total episodes (train + val)"
    )
    gen.add_argument("--seed", type=int, default=0, help="seed of everything")
    gen.add_argument(
        "--resolution", type=int, default=64, help="image side in pixels (64; 128 as in CAST)"
    )
    gen.add_argument("--val-fraction", type=float, default=0.1, help="share of validation episodes")
    gen.add_argument("--fov", type=float, default=90.0, help="horizontal field of view (degrees)")
    gen.add_argument(
        "--workers", type=int, default=None, help="parallel processes (default: up to 2)"
    )
    gen.add_argument("--no-progress", action="store_true", help="no progress bar")
    gen.set_defaults(handler=_generate)
    nav.set_defaults(handler=lambda args: nav.print_help() or 2)
