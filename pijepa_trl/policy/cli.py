"""``pijepa train-policy``: train the Octo-style policy on cached features.

The flags are generated from :class:`~pijepa_trl.training.inputs.TrainingInputs`
(``--data``, ``--features``, ``--out``, ``--threads``) and
:class:`~pijepa_trl.policy.train.PolicyTrainingConfig` (its fields and its
trainer's flat: ``--preset``, ``--horizon``, ``--steps``), the same config the
main job's policy stage reads. Mirrors ``pijepa train-wm``.
"""

from __future__ import annotations

import argparse

from pijepa_trl.configuration import add_arguments
from pijepa_trl.policy.train import CHECKPOINT_KIND, PolicyTrainingConfig, train_policy
from pijepa_trl.training.inputs import (
    TrainingInputs,
    build_training,
    run_training,
    training_summary,
)


def register(subparsers) -> None:
    """Add ``train-policy`` to the ``pijepa`` console script."""
    p = subparsers.add_parser(
        "train-policy",
        help="train the language-conditioned diffusion policy (the action prior)",
        description=(
            "Train the Octo-style diffusion policy on an episode store and its feature cache "
            "(`pijepa encode`). Checkpoints go to OUT/checkpoint.pt (resumable with the same "
            "settings). Under torchrun, trains data-parallel (gloo on CPU)."
        ),
    )
    add_arguments(p, TrainingInputs)
    add_arguments(p, PolicyTrainingConfig, flatten=("trainer",), exclude=("trainer.out_dir",))
    p.set_defaults(build=_build, run=_run, parser=p)


def _build(args: argparse.Namespace):
    return build_training(args, PolicyTrainingConfig, CHECKPOINT_KIND, resolve=False)


def _run(built) -> int:
    """Train; print the training's summary as one JSON line (the format of ``train-wm``'s)."""
    store, features, config, threads = built

    def train() -> dict:
        _, result = train_policy(store=store, features=features, config=config)
        return training_summary(config.trainer.out_dir, result)

    return run_training(train, threads)
