"""``pijepa train-wm``: train the JEPA world model on a feature cache.

The flags are generated from :class:`~pijepa_trl.training.inputs.TrainingInputs`
(``--data``, ``--features``, ``--out``, ``--threads``) and
:class:`~pijepa_trl.world_model.train.WorldModelTrainingConfig` (predictor, loss
and trainer fields flat: ``--width``, ``--rollout-steps``, ``--steps``;
validation dotted: ``--eval.horizon``), the same config the main job's
world-model stage reads. Mirrors ``pijepa train-policy``.
"""

from __future__ import annotations

import argparse

from pijepa_trl.configuration import add_arguments
from pijepa_trl.training.inputs import (
    TrainingInputs,
    build_training,
    run_training,
    training_summary,
)
from pijepa_trl.world_model.train import (
    CHECKPOINT_KIND,
    WorldModelTrainingConfig,
    train_world_model,
)

#: Set from the feature cache (token shape), the predictor (context) or --out.
EXCLUDE = (
    "predictor.num_tokens",
    "predictor.token_dim",
    "loss.context",
    "trainer.out_dir",
)


def register(subparsers) -> None:
    """Add the ``train-wm`` subcommand."""
    p = subparsers.add_parser(
        "train-wm",
        help="train the JEPA world model (predictor) on a feature cache",
        description=(
            "Train the frame-causal AdaLN predictor on cached latents with the teacher-forced + "
            "multi-step rollout loss (truncated BPTT). Resumable: run again with the same --out "
            "and the same settings. Under torchrun, trains data-parallel (gloo on CPU)."
        ),
    )
    add_arguments(p, TrainingInputs)
    add_arguments(
        p,
        WorldModelTrainingConfig,
        flatten=("predictor", "loss", "trainer"),
        exclude=EXCLUDE,
    )
    p.set_defaults(build=_build, run=_run, parser=p)


def _build(args: argparse.Namespace):
    return build_training(args, WorldModelTrainingConfig, CHECKPOINT_KIND, resolve=True)


def _run(built) -> int:
    """Train; print the training's summary and its validation metrics as one JSON line."""
    store, features, config, threads = built

    def train() -> dict:
        _, result = train_world_model(store=store, features=features, config=config)
        ev, horizon = result["eval"], config.eval.horizon
        return training_summary(
            config.trainer.out_dir,
            result,
            final_ratio_to_copy=ev.get("final_ratio_to_copy"),
            rollout_mse_per_step=[ev.get(f"rollout_mse_h{k}") for k in range(1, horizon + 1)],
            copy_mse_per_step=[ev.get(f"copy_mse_h{k}") for k in range(1, horizon + 1)],
        )

    return run_training(train, threads)
