"""The main job: plan with PiJEPA and its baselines, print the paper's table.

With no arguments it runs on the embedded NavWorld benchmark (nothing to
download): generate data, encode it, train the world model and the policy
(or load them from ``--out``), evaluate Octo / MPPI / Octo-WM / PiJEPA open
loop (the paper's protocol) and closed loop, and write ``results.md``,
``results.csv``, ``trajectories.png``, ``instruction_following.csv``,
``closed_loop.csv`` and ``summary.json`` into ``--out``.

    python examples/plan_cast.py
    python examples/plan_cast.py --data /data/cast --format cast --encoder dinov2 \\
        --weights /weights/dinov2_vits14_pretrain.pth --image-size 224
    python examples/plan_cast.py --data /data/cast --format cast --encoder vjepa2 \\
        --weights /weights/vitl.pt --policy-encoder dinov2 --policy-weights /weights/dinov2.pth
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pijepa_trl.evaluation.pipeline import FORMATS, Budget, PlanCastConfig, run_plan_cast


def parse_args(argv: list[str] | None = None) -> PlanCastConfig:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--out", default="runs/plan_cast", help="output folder (stages are cached there)"
    )
    p.add_argument(
        "--data", default=None, help="CAST root, GNM root or episode store (default: NavWorld)"
    )
    p.add_argument("--format", default=None, choices=FORMATS, help="format of --data")
    p.add_argument(
        "--encoder", default="navworld", help="world-model encoder: navworld, dinov2, vjepa2"
    )
    p.add_argument("--weights", default=None, help="its weights (checkpoint file or HF folder)")
    p.add_argument("--policy-encoder", default=None, help="policy encoder (default: the same)")
    p.add_argument("--policy-weights", default=None, help="its weights")
    p.add_argument("--text-encoder", default="navworld", choices=("navworld", "t5"))
    p.add_argument("--text-weights", default=None, help="local T5 folder")
    p.add_argument("--image-size", type=int, default=None, help="resize imported frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (0: torch's default)")
    p.add_argument(
        "--serial-training", action="store_true", help="train WM and policy one after the other"
    )
    p.add_argument("--serial-evaluation", action="store_true", help="evaluate in this process only")
    p.add_argument("--smoke", action="store_true", help="tiny budget (a quick check, not results)")
    p.add_argument("--windows", type=int, default=None, help="open-loop windows")
    p.add_argument("--closed-loop-episodes", type=int, default=None)
    p.add_argument("--quiet", action="store_true", help="no progress output")
    a = p.parse_args(argv)
    budget = Budget.smoke() if a.smoke else Budget()
    if a.windows is not None:
        budget.windows = a.windows
    if a.closed_loop_episodes is not None:
        budget.closed_loop_episodes = a.closed_loop_episodes
    fmt = a.format or ("navworld" if a.data is None else "store")
    return PlanCastConfig(
        out=a.out,
        data=a.data,
        format=fmt,
        encoder=a.encoder,
        weights=a.weights,
        policy_encoder=a.policy_encoder,
        policy_weights=a.policy_weights,
        text_encoder=a.text_encoder,
        text_weights=a.text_weights,
        image_size=a.image_size,
        seed=a.seed,
        device=a.device,
        threads=a.threads or None,
        parallel_training=not a.serial_training,
        parallel_evaluation=not a.serial_evaluation,
        budget=budget,
        progress=not a.quiet,
    )


def main(argv: list[str] | None = None) -> int:
    config = parse_args(argv)
    run_plan_cast(config)
    print((Path(config.out) / "results.md").read_text())
    print(f"results written to {config.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
