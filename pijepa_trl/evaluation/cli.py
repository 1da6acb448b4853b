"""``pijepa plan`` (the main job) and ``pijepa evaluate`` (existing checkpoints, same reports).

Both command lines are generated from their config dataclasses
(:class:`~pijepa_trl.evaluation.config.PlanCastConfig`,
:class:`~pijepa_trl.evaluation.config.EvaluateConfig`): every field is a
flag, with the field's docstring as help and its default once. Budget fields
are flat (``--windows``), nested configs are dotted
(``--world-model.trainer.steps``, ``--policy.preset``, ``--cast.white-threshold``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pijepa_trl.configuration import add_arguments, check_writable, from_namespace
from pijepa_trl.evaluation.config import EvaluateConfig, PlanCastConfig
from pijepa_trl.evaluation.pipeline import evaluate_checkpoints, run_plan_cast

#: Fields the job sets itself (from --seed, --device, --out, --image-size, the cache, the window).
PLAN_EXCLUDE = (
    *(
        f"{stage}.trainer.{name}"
        for stage in ("world_model", "policy")
        for name in PlanCastConfig.DERIVED
    ),
    "world_model.predictor.num_tokens",
    "world_model.predictor.token_dim",
    "world_model.loss.context",  # = world_model.predictor.window
    "cast.image_size",
    "gnm.image_size",
)

PLAN_DESCRIPTION = """\
The main job: plan with PiJEPA and its baselines, print the paper's table.

With no arguments it runs on the embedded NavWorld benchmark (nothing to
download): generate data, encode it, train the world model and the policy
(or reuse them from --out when they were trained with the same settings),
evaluate Octo / MPPI / Octo-WM / PiJEPA open loop (the paper's protocol) and
closed loop, and write results.md, results.csv, trajectories.png, world_model_error.png,
instruction_following.csv, closed_loop.csv, summary.json and config.json
into --out.

  pijepa plan
  pijepa plan --smoke --out /tmp/smoke
  pijepa plan --data /data/cast --format cast --encoder dinov2 \\
      --weights /weights/dinov2_vits14_pretrain.pth --image-size 224
"""

EVALUATE_DESCRIPTION = """\
Score existing world-model and policy checkpoints (trained by `pijepa plan`,
`train-wm` / `train-policy`, or on a cluster) on any episode store's
validation split, and write the main job's reports into --out. The encoders
are the ones recorded in the checkpoints; their feature caches are given
(--features) or encoded into --out/features.

  pijepa evaluate --world-model runs/wm --policy runs/pi --data runs/plan_cast/data \\
      --out runs/eval
"""


def add_plan_arguments(parser: argparse.ArgumentParser) -> None:
    """The main job's flags (also ``examples/plan_cast.py``'s)."""
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="start from the tiny test configuration (a quick check, not results); "
        "other flags override it",
    )
    add_arguments(parser, PlanCastConfig, flatten={"budget"}, exclude=PLAN_EXCLUDE)


def plan_config(args: argparse.Namespace) -> PlanCastConfig:
    """The config of ``pijepa plan`` from its parsed flags (validated; ``ValueError`` if not)."""
    base = PlanCastConfig.smoke() if getattr(args, "smoke", False) else PlanCastConfig()
    config = from_namespace(PlanCastConfig, args, default=base)
    check_writable(config.out)
    return config


def _print_results(out: str) -> int:
    print((Path(out) / "results.md").read_text())
    print(f"results written to {out}/")
    return 0


def run_plan(config: PlanCastConfig) -> int:
    run_plan_cast(config)
    return _print_results(config.out)


def evaluate_config(args: argparse.Namespace) -> EvaluateConfig:
    config = from_namespace(EvaluateConfig, args)
    check_writable(config.out)
    return config


def run_evaluate(config: EvaluateConfig) -> int:
    evaluate_checkpoints(config)
    return _print_results(config.out)


def register(subparsers) -> None:
    """Add ``plan`` and ``evaluate`` to the ``pijepa`` console script."""
    p = subparsers.add_parser(
        "plan",
        help="the main job: data -> features -> world model + policy -> the paper's table",
        description=PLAN_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_plan_arguments(p)
    p.set_defaults(build=plan_config, run=run_plan, parser=p)
    p = subparsers.add_parser(
        "evaluate",
        help="score existing world-model and policy checkpoints on an episode store",
        description=EVALUATE_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p, EvaluateConfig, flatten={"budget"}, exclude=("budget.episodes",))
    p.set_defaults(build=evaluate_config, run=run_evaluate, parser=p)


def log_path(config) -> Path | None:
    """Where a failed run's traceback goes (``<out>/run.log``)."""
    out = getattr(config, "out", None)
    return Path(out) / "run.log" if out else None
