"""Frozen-encoder benchmark: frames/s on 2 CPU threads, and the pose/latent Spearman figures.

For the embedded ``navworld`` encoder (or any ``--encoder``/``--weights``) it prints:

* ``fps``: frames encoded per second (uint8 frames at ``--resolution``, batches of
  ``--batch``, ``torch.set_num_threads(--threads)``; median of ``--repeats`` runs
  after one warm-up). Target for navworld at 64x64 on 2 threads: >= 200.
* ``trajectory``: Spearman correlation between latent distance (the planning
  cost) and pose distance ``||dxy|| + 1 m/rad * |dyaw|`` over all frame pairs of
  the same NavWorld episode that are < 2 m apart (target >= 0.6); see
  :mod:`pijepa_trl.encoders.pose_metric`.
* ``same_world``: the same over pairs of frames of any episodes of one world
  (< 2 m apart; adds pairs seen from unrelated headings).
* ``random_pose``: the same over random pose pairs < 2 m apart anywhere in the
  free space of a world, headings differing by up to ``--max-dyaw`` degrees
  (a harder test, reported with the raw-pixel baseline for scale).

Episodes come from ``--data`` (a NavWorld episode store) or are generated into
a temporary folder (``--episodes``, seed 0).

Usage::

    python benchmarks/bench_encoder.py [--json PATH] [--no-spearman] [--episodes 60]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

from pijepa_trl.configuration import check_output_file, check_threads
from pijepa_trl.encoders import load_encoder, verify_encoder
from pijepa_trl.encoders.pose_metric import (
    PoseMetricConfig,
    random_pose_spearman,
    trajectory_pair_spearman,
)
from pijepa_trl.io import atomic_write_json


class _PixelBaseline:
    """Raw pixels average-pooled to 8x8 cells, as a reference 'encoder' (64 tokens x 3)."""

    def encode(self, px: torch.Tensor) -> torch.Tensor:
        x = px.float().div(255).movedim(-1, -3)  # (..., 3, H, W)
        lead = x.shape[:-3]
        x = torch.nn.functional.adaptive_avg_pool2d(x.reshape(-1, *x.shape[-3:]), 8)  # (B, 3, 8, 8)
        return x.flatten(2).transpose(1, 2).reshape(*lead, 64, 3)


def measure_fps(encoder, *, resolution: int, batch: int, repeats: int, seed: int = 0) -> float:
    gen = torch.Generator().manual_seed(seed)
    frames = torch.randint(
        0, 256, (batch, resolution, resolution, 3), dtype=torch.uint8, generator=gen
    )
    encoder.encode(frames)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        encoder.encode(frames)
        times.append(time.perf_counter() - t0)
    return batch / statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--encoder", default="navworld")
    parser.add_argument("--weights", default=None)
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-spearman", action="store_true", help="only measure frames/s")
    parser.add_argument(
        "--data", default=None, help="NavWorld episode store (default: generate one)"
    )
    parser.add_argument(
        "--episodes", type=int, default=60, help="episodes to generate when --data is absent"
    )
    parser.add_argument("--worlds", type=int, default=8, help="worlds of the random-pose test")
    parser.add_argument("--pairs-per-world", type=int, default=100)
    parser.add_argument("--max-dyaw", type=float, default=90.0, help="degrees, random-pose test")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args(argv)
    for name in ("resolution", "batch", "repeats", "worlds", "pairs_per_world"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}: expected >= 1, found {getattr(args, name)}")
    try:
        check_threads(args.threads, "--threads")
        check_output_file(args.json, "--json")
        verify_encoder("--weights", args.encoder, args.weights)
    except (ValueError, FileNotFoundError) as e:
        parser.error(str(e))

    torch.set_num_threads(args.threads)
    encoder = load_encoder(args.encoder, args.weights)
    result = {
        "encoder": encoder.spec.to_json(),
        "tokens_shape": list(encoder.tokens_shape()),
        "threads": args.threads,
        "resolution": args.resolution,
        "batch": args.batch,
        "fps": measure_fps(
            encoder, resolution=args.resolution, batch=args.batch, repeats=args.repeats
        ),
    }
    print(
        f"{args.encoder}: {result['fps']:.0f} frames/s ({args.resolution}x{args.resolution}, "
        f"batch {args.batch}, {args.threads} threads), tokens {tuple(result['tokens_shape'])}"
    )

    if not args.no_spearman:
        data = args.data
        if data is None:
            from pijepa_trl.navworld import generate_dataset

            data = tempfile.mkdtemp(prefix="bench_encoder_")
            generate_dataset(
                data, episodes=args.episodes, seed=0, resolution=args.resolution, progress=False
            )
        traj = trajectory_pair_spearman(encoder, data)
        traj_px = trajectory_pair_spearman(_PixelBaseline(), data)
        world = trajectory_pair_spearman(encoder, data, group="world")
        world_px = trajectory_pair_spearman(_PixelBaseline(), data, group="world")
        cfg = PoseMetricConfig(
            worlds=args.worlds,
            pairs_per_world=args.pairs_per_world,
            max_dyaw=float(np.radians(args.max_dyaw)),
            resolution=args.resolution,
        )
        rand = random_pose_spearman(encoder, cfg)
        rand_px = random_pose_spearman(_PixelBaseline(), cfg)
        result.update(trajectory=traj, trajectory_pixels=traj_px, same_world=world)
        result.update(same_world_pixels=world_px, random_pose=rand, random_pose_pixels=rand_px)
        rows = (
            ("trajectory", traj, traj_px),
            ("same_world", world, world_px),
            ("random_pose", rand, rand_px),
        )
        for name, r, px in rows:
            print(
                f"{name:12s} Spearman(latent, pose) = {r['spearman']:.3f} (xy {r['spearman_xy']:.3f}, "
                f"heading {r['spearman_heading']:.3f}; {r['pairs']} pairs) | pixels 8x8: {px['spearman']:.3f}"
            )
    if args.json:
        atomic_write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
