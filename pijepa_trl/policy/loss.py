"""The policy's DDPM loss as a torchrl ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from pijepa_trl import keys
from pijepa_trl.policy.model import OctoPolicy


class DiffusionPolicyLoss(LossModule):
    """Epsilon-prediction loss of an :class:`~pijepa_trl.policy.model.OctoPolicy`.

    Reads the latent (``keys.LATENT`` (B, n, d), or ``keys.LATENT_CONTEXT``
    (B, w, n, d) for a policy with history), ``keys.INSTRUCTION_TOKENS``,
    ``keys.INSTRUCTION_MASK``, optionally ``keys.HISTORY_MASK``, and the
    normalised target chunk ``keys.POLICY_TARGET`` (B, H, 4); returns a
    TensorDict with ``loss_diffusion``, and ``loss_readout_regression`` for a policy
    built with ``readout_regression > 0`` (the trainer sums every ``loss_*`` term).

    Args:
        policy: the network to train.
        repeats: noise draws per observation (they share one transformer pass).
        generator: optional source of diffusion steps and noise.

    Example:
        >>> from pijepa_trl.policy.model import OctoPolicyConfig
        >>> from pijepa_trl.policy.transformer import TransformerConfig
        >>> from pijepa_trl.policy.diffusion import DiffusionHeadConfig
        >>> cfg = OctoPolicyConfig(latent_tokens=4, latent_dim=6, text_dim=5, text_tokens=3, horizon=2,
        ...     transformer=TransformerConfig(dim=8, depth=1, heads=2),
        ...     head=DiffusionHeadConfig(hidden_dim=8, num_blocks=1, diffusion_steps=4))
        >>> loss = DiffusionPolicyLoss(policy=OctoPolicy(config=cfg))
        >>> batch = TensorDict({"latent": torch.zeros(2, 4, 6), "instruction_tokens": torch.zeros(2, 3, 5),
        ...     "instruction_mask": torch.ones(2, 3, dtype=torch.bool),
        ...     ("policy", "target_chunk"): torch.zeros(2, 2, 4)}, [2])
        >>> out = loss(batch)
        >>> out["loss_diffusion"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Input keys (change them with ``loss.set_keys(...)``)."""

        latent: str = keys.LATENT
        latent_context: str = keys.LATENT_CONTEXT
        instruction_tokens: str = keys.INSTRUCTION_TOKENS
        instruction_mask: str = keys.INSTRUCTION_MASK
        history_mask: tuple = keys.HISTORY_MASK
        target: tuple = keys.POLICY_TARGET

    default_keys = _AcceptedKeys

    def __init__(
        self, *, policy: OctoPolicy, repeats: int = 1, generator: torch.Generator | None = None
    ):
        super().__init__()
        if repeats < 1:
            raise ValueError(f"repeats: expected >= 1, found {repeats}")
        self.policy = policy
        self.repeats = int(repeats)
        self.generator = generator

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        k = self.tensor_keys
        latent = k.latent if self.policy.config.history == 1 else k.latent_context
        return [latent, k.instruction_tokens, k.instruction_mask, k.target]

    @in_keys.setter
    def in_keys(self, value) -> None:  # LossModule assigns this attribute
        pass

    @property
    def out_keys(self) -> list:
        extra = ["loss_readout_regression"] if self.policy.config.readout_regression > 0 else []
        return ["loss_diffusion", *extra]

    @out_keys.setter
    def out_keys(self, value) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        latent_key = k.latent if self.policy.config.history == 1 else k.latent_context
        for key in (latent_key, k.instruction_tokens, k.target):
            if tensordict.get(key, None) is None:
                raise KeyError(f"DiffusionPolicyLoss: expected {key!r} in the batch")
        terms = self.policy.losses(
            tensordict.get(latent_key),
            tensordict.get(k.instruction_tokens),
            tensordict.get(k.instruction_mask, None),
            tensordict.get(k.target),
            history_mask=tensordict.get(k.history_mask, None),
            repeats=self.repeats,
            generator=self.generator,
        )
        return TensorDict({f"loss_{name}": v for name, v in terms.items()}, batch_size=[])
