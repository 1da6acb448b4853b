"""``pijepa plan`` (the main job), ``pijepa evaluate`` (existing checkpoints, same reports)
and ``pijepa pool`` (several runs' results side by side and pooled).

The command lines are generated from their config dataclasses
(:class:`~pijepa_trl.evaluation.config.PlanCastConfig`,
:class:`~pijepa_trl.evaluation.config.EvaluateConfig`,
:class:`~pijepa_trl.evaluation.config.PoolConfig`): every field is a
flag, with the field's docstring as help and its default once. Budget fields
are flat (``--windows``), nested configs are dotted
(``--world-model.trainer.steps``, ``--policy.preset``, ``--cast.white-threshold``).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from pijepa_trl.configuration import (
    add_arguments,
    check_folder_owner,
    check_reuse,
    check_writable,
    from_namespace,
    write_config,
)
from pijepa_trl.encoders import verify_encoder
from pijepa_trl.evaluation.config import EvaluateConfig, PlanCastConfig, PoolConfig
from pijepa_trl.evaluation.figures import plot_between_runs, plot_pooled
from pijepa_trl.evaluation.pipeline import evaluate_checkpoints, layout_of, run_plan_cast
from pijepa_trl.evaluation.pooled import load_run, pool_runs, pooled_markdown
from pijepa_trl.evaluation.stages import check_run_folder
from pijepa_trl.io import atomic_write_json, atomic_write_text
from pijepa_trl.training.checkpoint import checkpoint_encoder_spec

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
closed_loop_misses.png, closed_loop_paths.png, instruction_following.csv, closed_loop.csv,
summary.json and config.json into --out.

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
    check_folder_owner(config.out, "plan", what="out")  # e.g. a `pijepa evaluate` folder
    check_writable(config.out)
    check_run_folder(config, layout_of(config))  # a folder of other settings: refused now
    # the weights files themselves, before a dataset is imported or generated for them
    verify_encoder("weights", config.encoder_name, config.weights)
    if config.cross_encoder:
        verify_encoder("policy_weights", config.policy_encoder_name, config.policy_weights)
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
    check_folder_owner(config.out, "evaluate", what="out")  # e.g. a main-job run's folder
    check_writable(config.out)
    # the encoders the checkpoints recorded (evaluate runs them, on the store's frames or
    # the closed loop's, even with --features): weights moved or replaced since the
    # training are reported now, not after loading the models
    for role in ("world_model", "policy"):
        spec = checkpoint_encoder_spec(getattr(config, role))
        verify_encoder(f"{role}'s encoder", spec["name"], spec["weights"], **spec["options"])
    return config


def run_evaluate(config: EvaluateConfig) -> int:
    evaluate_checkpoints(config)
    return _print_results(config.out)


POOL_DESCRIPTION = """\
Put the main job's results of several runs side by side and pool them: the
open-loop error and the closed-loop success of the reference method (PiJEPA)
against every other one, per run as each run's results.md gives them, and
pooled with every run weighted the same (a stratified paired bootstrap). For
instance over NavWorld worlds of several generator seeds:

  for s in 0 1 2; do pijepa plan --seed $s --out runs/s$s; done
  pijepa pool runs/s0 runs/s1 runs/s2 --out runs/pooled
"""


#: Section of ``pijepa pool`` in its output folder's ``config.json``.
POOL_SECTION = "pool"
#: ``pijepa pool``'s figure of each run's margins against its world model's 8-step error.
BETWEEN_RUNS_FIGURE = "pooled_world_model.png"


def _pool_settings(config: PoolConfig) -> dict[str, PoolConfig]:
    """What a pooled folder records: the runs as absolute paths (the same runs named from
    another working folder are the same pooling)."""
    runs = tuple(str(Path(r).resolve()) for r in config.runs)
    return {POOL_SECTION: dataclasses.replace(config, runs=runs)}


def pool_config(args: argparse.Namespace) -> PoolConfig:
    """``pijepa pool``'s config; its ``--out`` must be a pooled folder of the same runs and
    settings, or new: another pooling (other runs, metric, seed) or a run folder is refused."""
    config = from_namespace(PoolConfig, args)
    if config.out:
        check_reuse(config.out, _pool_settings(config), what="the pooling")
        check_writable(config.out)
    return config


def run_pool(config: PoolConfig) -> int:
    result = pool_runs(
        [load_run(r) for r in config.runs],
        reference=config.reference,
        metric=config.metric,
        n_resamples=config.resamples,
        generator=torch.Generator().manual_seed(config.seed),
    )
    text = pooled_markdown(result)
    print(text)
    if config.out:
        out = Path(config.out)
        write_config(out, _pool_settings(config))
        atomic_write_text(out / "pooled.md", text)
        atomic_write_json(out / "pooled.json", result)
        plot_pooled(out / "pooled.png", result)
        written = ["pooled.md", "pooled.json", "pooled.png"]
        if plot_between_runs(out / BETWEEN_RUNS_FIGURE, result, "world_model_ratio"):
            written.append(BETWEEN_RUNS_FIGURE)
        print(f"written to {out}/ ({', '.join(written)})")
    return 0


def register(subparsers) -> None:
    """Add ``plan``, ``evaluate`` and ``pool`` to the ``pijepa`` console script."""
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
    p = subparsers.add_parser(
        "pool",
        help="several runs' results side by side and pooled (e.g. over world seeds)",
        description=POOL_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p, PoolConfig)
    p.set_defaults(build=pool_config, run=run_pool, parser=p)


def log_path(config) -> Path | None:
    """Where a failed run's traceback goes (``<out>/run.log``)."""
    out = getattr(config, "out", None)
    return Path(out) / "run.log" if out else None
