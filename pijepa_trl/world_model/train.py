"""Train a world model on a feature cache with the shared trainer; load it back."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import field
from pathlib import Path

import torch
from tensordict import TensorDict

from pijepa_trl.configuration import RUNTIME, to_dict
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.windows import WindowNeed, eval_windows, fit_action_normalizer
from pijepa_trl.encoders.cache import FeatureCache
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.training import Trainer, TrainerConfig, fit_in_run_folder, load_checkpoint
from pijepa_trl.training.inputs import inputs_digest
from pijepa_trl.world_model.config import PredictorConfig
from pijepa_trl.world_model.data import LatentWindows, gather_windows
from pijepa_trl.world_model.evaluate import rollout_errors, rollout_metrics
from pijepa_trl.world_model.loss import WorldModelLoss, WorldModelLossConfig
from pijepa_trl.world_model.predictor import FrameCausalPredictor

#: ``kind`` of world-model checkpoints.
CHECKPOINT_KIND = "world_model"
#: The world model's action normaliser, written beside its checkpoint (the policy writes its own).


@dataclasses.dataclass
class WorldModelEvalConfig:
    """The validation run during and after training."""

    split: str = "val"
    """Split the validation windows come from (never the train split's statistics)."""
    horizon: int = 8
    """Rollout steps evaluated (the planner's H)."""
    count: int = 256
    """Number of deterministic validation windows (spread across episodes)."""
    seed: int = 0
    """Seed of the window choice."""

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.count < 1:
            raise ValueError(
                f"horizon and count: expected >= 1, found {self.horizon}, {self.count}"
            )


def validation_batch(
    store: EpisodeStore,
    features: FeatureCache,
    normalizer: BoundsNormalizer,
    *,
    context: int,
    config: WorldModelEvalConfig,
) -> TensorDict:
    """The deterministic validation windows a world model is scored on (``config``), as a
    batch of ``context + config.horizon`` frames: the same during training and after it."""
    windows = eval_windows(
        store,
        split=config.split,
        context=context,
        horizon=config.horizon,
        count=config.count,
        seed=config.seed,
    )
    return gather_windows(
        store, features, windows, length=context + config.horizon, normalizer=normalizer
    )


def _world_model_trainer() -> TrainerConfig:
    # lr 4e-3 from a sweep on the seed-7 tuning store (docs/results.md, "More data for the world
    # model"); 2150 steps of the 2-block predictor take the time 1500 of the 3-block one did
    return TrainerConfig(
        steps=2150, batch_size=32, lr=4e-3, ckpt_every=500, exp_name=CHECKPOINT_KIND
    )


@dataclasses.dataclass
class WorldModelTrainingConfig:
    """One world-model training run: ``pijepa train-wm`` and the main job's stage read this.

    The predictor's ``num_tokens`` / ``token_dim`` are set from the feature
    cache (:meth:`resolve`); every other default lives here, once.
    """

    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    """The predictor's shape and size."""
    loss: WorldModelLossConfig = field(
        default_factory=lambda: WorldModelLossConfig(rollout_steps=8)
    )
    """Loss terms (``context`` is set to ``predictor.window``: the context planning uses).
    The default is the paper's eq. wm_loss alone, the 8-step rollout loss: the extra
    teacher-forced one-step term over every frame of the window costs about 40% of each
    step and did not lower the 8-step error (1000 steps, 2048 episodes, seed-7 tuning
    store: 0.505 of copying with it, 0.507 without; docs/results.md, "More data")."""
    eval: WorldModelEvalConfig = field(default_factory=WorldModelEvalConfig)
    """Validation during and after training."""
    trainer: TrainerConfig = field(default_factory=_world_model_trainer)
    """Optimisation (steps, batch size, learning rate...)."""
    compile: bool = field(default=False, metadata=RUNTIME)
    """Run the loss's forward and backward through ``torch.compile`` (the input checks
    stay eager; without a working compiler, a warning and the eager loss). The main
    job's recipe on seed 0's data, one thread of the 2-core Xeon: 232 s eager, 158 s
    with inductor's disk cache warm (steps of 64-70 ms against 95-106 ms), 252 s
    cold (about 100 s of compiling); the model the same to 6 digits (8-step MSE
    0.08022134 against 0.08022126). Off by default: a first run pays the compile, so
    it pays off from about 2700 steps, or from the second run on one machine. A
    run setting like the device: a run trained one way resumes or is reused the other."""

    def __post_init__(self) -> None:
        if self.loss.context != self.predictor.window:
            self.loss = dataclasses.replace(self.loss, context=self.predictor.window)

    def windows_read(self) -> tuple[WindowNeed, ...]:
        """The windows this training reads: train windows of w + rollout steps frames,
        validation windows of w + eval horizon (checked before any work)."""
        w = self.predictor.window
        return (
            WindowNeed("the world model's training", "train", w, self.loss.rollout_steps),
            WindowNeed("the world model's validation", self.eval.split, w, self.eval.horizon),
        )

    def resolve(self, features: FeatureCache) -> WorldModelTrainingConfig:
        """This config with the predictor's token shape taken from ``features``."""
        n, d = (int(v) for v in features.tokens_shape)
        predictor = dataclasses.replace(self.predictor, num_tokens=n, token_dim=d)
        return dataclasses.replace(self, predictor=predictor)


def train_world_model(
    *,
    store: EpisodeStore,
    features: FeatureCache,
    config: WorldModelTrainingConfig | None = None,
) -> tuple[FrameCausalPredictor, dict]:
    """Train :class:`FrameCausalPredictor` on cached latents of an episode store.

    Fits the local-frame action normaliser and the latent statistics on the
    train split, trains with :class:`~pijepa_trl.training.Trainer` (resumable
    under ``config.trainer.out_dir``), evaluates the rollout error per horizon
    step on the validation split against the copy-last-frame baseline, and
    writes ``checkpoint.pt`` (config, weights, normaliser, statistics),
    ``normalizer.json`` and the resolved ``config.json`` into ``out_dir``.
    Mirrors :func:`pijepa_trl.policy.train.train_policy`.

    Returns:
        The trained predictor (eval mode, with ``.normalizer`` and ``.extras``) and the
        trainer's summary (``step``, ``train``, ``eval``, ``elapsed_s``, ``samples_per_s``).
    """
    config = (config or WorldModelTrainingConfig()).resolve(features)
    predictor_config, loss_config = config.predictor, config.loss
    trainer_config, eval_config = config.trainer, config.eval
    normalizer = fit_action_normalizer(store, frame="local", split="train")
    train = LatentWindows(
        store=store,
        cache=features,
        split="train",
        context=loss_config.context,
        horizon=loss_config.rollout_steps,
        normalizer=normalizer,
        batch_size=trainer_config.batch_size,
    )
    torch.manual_seed(trainer_config.seed)  # same initial weights for the same seed (resume, DDP)
    predictor = FrameCausalPredictor(config=predictor_config)
    mean, std = train.latent_stats()
    predictor.set_latent_stats(mean, std)
    loss = WorldModelLoss(predictor=predictor, config=loss_config, compile=config.compile)

    val_batch = validation_batch(
        store, features, normalizer, context=loss_config.context, config=eval_config
    )

    def evaluate(model: FrameCausalPredictor) -> dict[str, float]:
        return rollout_metrics(rollout_errors(model, val_batch, context=loss_config.context))

    extras = {
        "normalizer": normalizer.state_dict(),
        "image_encoder": features.encoder,
        "tokens_shape": list(features.tokens_shape),
        "data": str(Path(store.root).resolve()),
        "features": str(Path(features.root).resolve()),
        "inputs_digest": inputs_digest(features),
        "config": to_dict(config),
        "train_windows": len(train),
        "val_windows": int(val_batch.batch_size[0]),
    }
    trainer = Trainer(
        model=predictor,
        loss_module=loss,
        sample_batch=train,
        config=trainer_config,
        evaluate=evaluate,
        checkpoint_extras=extras,
        model_config=predictor_config,
        kind=CHECKPOINT_KIND,
    )
    summary = fit_in_run_folder(trainer, config, normalizer=normalizer)
    predictor.eval()
    predictor.normalizer, predictor.extras = normalizer, extras
    return predictor, summary


def load_world_model(
    path: str | os.PathLike,
    *,
    expected_config: PredictorConfig | None = None,
    map_location: str | torch.device = "cpu",
) -> FrameCausalPredictor:
    """Load a trained world model: the predictor in eval mode, with ``.normalizer`` and ``.extras``.

    Mirrors :func:`pijepa_trl.policy.train.load_policy` (whose module has the
    same two attributes). ``path`` is a checkpoint file or the training
    ``out_dir``. With ``expected_config``, a checkpoint trained with another
    config raises a ``ValueError`` naming every differing field.
    """
    state = load_checkpoint(
        path, expected_config, expected_kind=CHECKPOINT_KIND, map_location=map_location
    )
    config = PredictorConfig(**state["model_config"])
    predictor = FrameCausalPredictor(config=config)
    predictor.load_state_dict(state["model"])
    predictor.eval()
    extras = dict(state["extras"])
    predictor.normalizer = BoundsNormalizer.from_state_dict(
        extras["normalizer"] if "normalizer" in extras else extras["action_normalizer"]
    )  # "action_normalizer": checkpoints written before the names were aligned
    predictor.extras = extras
    return predictor
