"""Train the policy on the shared trainer; save and load policy checkpoints.

A policy checkpoint is the shared trainer's checkpoint (``kind="policy"``)
whose ``model_config`` is the :class:`~pijepa_trl.policy.model.OctoPolicyConfig`
and whose ``extras`` hold the start-frame normaliser, the text encoder's spec,
the image encoder's spec (from the feature cache), the training options and
the mean forward step of the train split (for the "go straight" baseline).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from pijepa_trl.configuration import RUNTIME, to_dict
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.windows import WindowNeed, fit_action_normalizer
from pijepa_trl.encoders import load_text_encoder
from pijepa_trl.encoders.text import check_text_encoder
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.policy.data import COUNTERFACTUAL, ORIGINAL, PolicyBatchSampler
from pijepa_trl.policy.diffusion import (
    SAMPLERS,
    DiffusionHeadConfig,
    Prediction,
    Variance,
    check_dropout,
    check_prediction,
)
from pijepa_trl.policy.loss import DiffusionPolicyLoss
from pijepa_trl.policy.model import OctoPolicy, OctoPolicyConfig
from pijepa_trl.policy.module import OctoPolicyModule
from pijepa_trl.training import Trainer, TrainerConfig, fit_in_run_folder, load_checkpoint
from pijepa_trl.training.inputs import inputs_digest

PRESETS = ("embedded", "octo-small")
#: ``kind`` of policy checkpoints.
CHECKPOINT_KIND = "policy"
#: The policy's (start-frame) action normaliser, written beside its checkpoint.


def _policy_trainer() -> TrainerConfig:
    return TrainerConfig(
        steps=1500, batch_size=64, lr=1e-3, ckpt_every=500, exp_name=CHECKPOINT_KIND
    )


@dataclass
class PolicyTrainingConfig:
    """One policy training run: ``pijepa train-policy`` and the main job's stage read this.

    Mirrors :class:`pijepa_trl.world_model.train.WorldModelTrainingConfig`.
    """

    preset: str = "embedded"
    """Model size: ``"embedded"`` (small, CPU) or ``"octo-small"`` (384-d, 12 layers, 6 heads)."""
    horizon: int = 8
    """Action chunk length H."""
    history: int = 1
    """Latent frames per observation."""
    obs_pool: int | None = None
    """Average-pool the encoder tokens to this many (None keeps them all)."""
    diffusion_steps: int = 20
    """DDPM steps."""
    per_step_normalizer: bool = True
    """Per-chunk-step bounds (H, 4), as Octo normalises chunks; False pools the steps."""
    original_weight: float = 1.0
    """Dataset weight of original segments."""
    counterfactual_weight: float = 1.0
    """Dataset weight of counterfactual segments."""
    loss_repeats: int = 2
    """Noise draws per observation per step (sharing one transformer pass)."""
    text_encoder: str = "navworld"
    """Text encoder name for :func:`pijepa_trl.encoders.load_text_encoder`."""
    text_weights: str | None = None
    """Local folder of the text encoder (T5)."""
    preload: bool = field(default=True, metadata=RUNTIME)
    """Load every train latent into memory once."""
    model_overrides: dict = field(default_factory=dict)
    """Fields of :class:`OctoPolicyConfig` replacing the preset's (e.g. ``{"transformer": {...}}``);
    a ``"head"`` dict replaces only the head fields it names (the rest follow this config)."""
    readout_regression: float = 0.0
    """Weight of the auxiliary regression of the chunk from the readout embedding
    (:attr:`OctoPolicyConfig.readout_regression`; 0: the paper's diffusion loss alone)."""
    instruction_dropout: float = 0.0
    """Probability that a training window's instruction is replaced by a learned null
    instruction (:attr:`OctoPolicyConfig.instruction_dropout`), which classifier-free
    guidance at sampling time needs (``load_policy(guidance=...)``); 0: Octo's training."""
    diffusion_prediction: Prediction = "epsilon"
    """What the diffusion head predicts (:attr:`DiffusionHeadConfig.prediction`):
    ``"epsilon"`` (Octo's) or ``"v"``."""
    goal_only: bool = False
    """Train without language (every instruction empty); needed, explicitly, for stores
    without instructions (``PolicyBatchSampler(goal_only=...)``)."""
    trainer: TrainerConfig = field(default_factory=_policy_trainer)
    """Optimisation (steps, batch size, learning rate...)."""

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"preset: expected one of {PRESETS}, found {self.preset!r}")
        for name in ("horizon", "history", "diffusion_steps", "loss_repeats"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive int, found {v!r}")
        for name in ("original_weight", "counterfactual_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, found {getattr(self, name)}")
        check_prediction(self.diffusion_prediction, "diffusion_prediction")
        check_dropout(self.instruction_dropout)
        if self.original_weight + self.counterfactual_weight <= 0:
            raise ValueError("original_weight + counterfactual_weight must be > 0")
        check_text_encoder(self.text_encoder, self.text_weights)

    def windows_read(self) -> tuple[WindowNeed, ...]:
        """The windows this training reads: a chunk of ``horizon`` actions after a start
        with an image, on the train split (checked before any work)."""
        return (WindowNeed("the policy's training", "train", 1, self.horizon, "context"),)

    def model_config(
        self, *, latent_tokens: int, latent_dim: int, text_dim: int, text_tokens: int
    ) -> OctoPolicyConfig:
        """The network config for these data shapes."""
        build = (
            OctoPolicyConfig.embedded if self.preset == "embedded" else OctoPolicyConfig.octo_small
        )
        options = dict(
            horizon=self.horizon,
            history=self.history,
            obs_pool=self.obs_pool,
            readout_regression=self.readout_regression,
            instruction_dropout=self.instruction_dropout,
            head=DiffusionHeadConfig(
                hidden_dim=256,
                num_blocks=3,
                diffusion_steps=self.diffusion_steps,
                prediction=self.diffusion_prediction,
            ),
        )
        overrides = dict(self.model_overrides)
        if isinstance(overrides.get("head"), dict):  # fields given replace the derived head's
            overrides["head"] = dataclasses.replace(options["head"], **overrides["head"])
        options.update(overrides)
        return build(
            latent_tokens=latent_tokens,
            latent_dim=latent_dim,
            text_dim=text_dim,
            text_tokens=text_tokens,
            **options,
        )


def mean_forward_step(store: EpisodeStore, split: str = "train") -> float:
    """Mean forward displacement per step (metres, body frame) over a split: the straight baseline's speed."""
    total, count = 0.0, 0
    for i in store.indices(split):
        pose = np.asarray(store.pose(i), dtype=np.float64)
        if len(pose) < 2:
            continue
        step = pose[1:, :2] - pose[:-1, :2]  # (T-1, 2) world
        yaw = pose[:-1, 2]
        total += float((np.cos(yaw) * step[:, 0] + np.sin(yaw) * step[:, 1]).sum())
        count += len(step)
    if count == 0:
        raise ValueError(
            f"{store.root}: no steps in split {split!r} to measure the mean forward step"
        )
    return total / count


def train_policy(
    *,
    store: EpisodeStore,
    features,
    config: PolicyTrainingConfig | None = None,
    text_encoder=None,
    val_batches: int = 2,
) -> tuple[OctoPolicyModule, dict]:
    """Fit the policy on ``store``'s train split with the shared trainer.

    Mirrors :func:`pijepa_trl.world_model.train.train_world_model`: writes
    ``checkpoint.pt``, ``normalizer.json`` and the resolved ``config.json``
    into ``config.trainer.out_dir``.

    Args:
        store: the episode store.
        features: its :class:`~pijepa_trl.encoders.cache.FeatureCache`.
        config: model, data and optimisation options (``config.trainer.out_dir`` holds the
            checkpoint).
        text_encoder: overrides ``config.text_encoder`` / ``text_weights`` (a built encoder).
        val_batches: fixed validation batches for the ``val/loss_diffusion`` metric (0: none).

    Returns:
        The trained :class:`OctoPolicyModule` (with ``.extras``) and the trainer's ``fit()``
        result (plus ``"checkpoint"``, the checkpoint path or None).
    """

    config = config or PolicyTrainingConfig()
    cache = features
    trainer_config = config.trainer
    if text_encoder is None:
        text_encoder = load_text_encoder(config.text_encoder, config.text_weights)
    normalizer = fit_action_normalizer(
        store,
        frame="start",
        horizon=config.horizon,
        per_step=config.per_step_normalizer,
        split="train",
    )
    n, d = cache.tokens_shape
    model_config = config.model_config(
        latent_tokens=n,
        latent_dim=d,
        text_dim=int(text_encoder.dim),
        text_tokens=int(text_encoder.length),
    )
    torch.manual_seed(trainer_config.seed)
    policy = OctoPolicy(config=model_config)
    weights = {ORIGINAL: config.original_weight, COUNTERFACTUAL: config.counterfactual_weight}
    sampler = PolicyBatchSampler(
        store=store,
        cache=cache,
        normalizer=normalizer,
        text_encoder=text_encoder,
        horizon=config.horizon,
        history=config.history,
        split="train",
        weights=weights,
        goal_only=config.goal_only,
        batch_size=trainer_config.batch_size,
        preload=config.preload,
    )
    loss = DiffusionPolicyLoss(policy=policy, repeats=config.loss_repeats)

    evaluate = None
    if val_batches > 0 and store.indices("val"):
        try:
            val_sampler = PolicyBatchSampler(
                store=store,
                cache=cache,
                normalizer=normalizer,
                text_encoder=sampler.text,
                horizon=config.horizon,
                history=config.history,
                split="val",
                weights=weights,
                goal_only=config.goal_only,
                batch_size=trainer_config.batch_size,
                preload=config.preload,
            )
        except ValueError as e:  # e.g. no validation episode is long enough: say so, go on
            warnings.warn(f"policy validation disabled: {e}", stacklevel=2)
            val_sampler = None
        if val_sampler is not None:
            g = torch.Generator().manual_seed(1234)
            fixed = [val_sampler(g) for _ in range(val_batches)]

            def evaluate(model, fixed=fixed):
                gen = torch.Generator().manual_seed(0)
                device = next(model.parameters()).device
                val_loss = DiffusionPolicyLoss(policy=model, repeats=4, generator=None)
                total = 0.0
                for b in fixed:
                    torch.manual_seed(int(torch.randint(1 << 30, (), generator=gen)))
                    total += float(val_loss(b.to(device))["loss_diffusion"])
                return {"loss_diffusion": total / len(fixed)}

    extras = {
        "normalizer": normalizer.state_dict(),
        "text_encoder": text_encoder.spec() if hasattr(text_encoder, "spec") else None,
        "image_encoder": getattr(cache, "encoder", None),
        "inputs_digest": inputs_digest(cache),
        "config": to_dict(config),
        "mean_forward_step": mean_forward_step(store, "train"),
        "windows": {k: int(len(v)) for k, v in sampler.pools.items()},
    }
    trainer = Trainer(
        model=policy,
        loss_module=loss,
        sample_batch=sampler,
        config=trainer_config,
        evaluate=evaluate,
        checkpoint_extras=extras,
        model_config=model_config,
        kind=CHECKPOINT_KIND,
    )
    result = fit_in_run_folder(trainer, config, normalizer=normalizer)
    result["checkpoint"] = None if trainer.checkpoint_path is None else str(trainer.checkpoint_path)
    module = OctoPolicyModule(
        policy=policy.eval(), normalizer=normalizer, text_encoder=sampler.text
    )
    module.extras = extras
    return module, result


def load_policy(
    path: str | os.PathLike,
    *,
    text_encoder=None,
    device: str | torch.device = "cpu",
    num_samples: int = 4,
    sampler: str = "ddpm",
    ddim_steps: int | None = None,
    variance: Variance = "beta",
    guidance: float = 1.0,
    generator: torch.Generator | None = None,
) -> OctoPolicyModule:
    """Rebuild the :class:`OctoPolicyModule` from a ``train-policy`` checkpoint.

    Args:
        path: the checkpoint file, or the training ``out_dir``.
        text_encoder: a built text encoder; by default rebuilt from the stored spec
            (for T5 the stored folder must still exist).
        device: where the policy runs.
        num_samples, sampler, ddim_steps, variance, guidance, generator: sampling options of the
            module (:class:`OctoPolicyModule`).
    """

    if sampler not in SAMPLERS:
        raise ValueError(f"sampler: expected one of {SAMPLERS}, found {sampler!r}")
    state = load_checkpoint(path, expected_kind=CHECKPOINT_KIND)
    config = OctoPolicyConfig(**state["model_config"])
    policy = OctoPolicy(config=config)
    policy.load_state_dict(state["model"])
    policy = policy.to(device).eval()
    extras = state.get("extras", {})
    normalizer = BoundsNormalizer.from_state_dict(extras["normalizer"])
    if text_encoder is None and extras.get("text_encoder"):
        spec = extras["text_encoder"]
        text_encoder = load_text_encoder(
            spec["name"], spec.get("weights"), **spec.get("options", {})
        )
    if text_encoder is not None and hasattr(text_encoder, "to"):
        text_encoder = text_encoder.to(device)
    if text_encoder is not None:
        dim, length = getattr(text_encoder, "dim", None), getattr(text_encoder, "length", None)
        if (dim, length) != (config.text_dim, config.text_tokens) and dim is not None:
            raise ValueError(
                f"text_encoder: the policy was trained on {config.text_tokens} tokens of width "
                f"{config.text_dim}, found an encoder giving {length} x {dim}"
            )
    module = OctoPolicyModule(
        policy=policy,
        normalizer=normalizer,
        text_encoder=text_encoder,
        num_samples=num_samples,
        sampler=sampler,
        ddim_steps=ddim_steps,
        variance=variance,
        guidance=guidance,
        generator=generator,
    )
    module.extras = extras
    return module
