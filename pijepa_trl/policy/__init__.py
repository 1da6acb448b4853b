"""Octo-style language-conditioned diffusion policy: the action prior of PiJEPA."""

from pijepa_trl.policy.diffusion import (
    DiffusionActionHead,
    DiffusionHeadConfig,
    cosine_beta_schedule,
)
from pijepa_trl.policy.loss import DiffusionPolicyLoss
from pijepa_trl.policy.model import OctoPolicy, OctoPolicyConfig
from pijepa_trl.policy.module import (
    CachedTextEncoder,
    OctoPolicyModule,
    chunk_mean,
    project_to_circle,
)
from pijepa_trl.policy.transformer import (
    BlockCausalTransformer,
    TransformerConfig,
    block_causal_mask,
)

__all__ = [
    "BlockCausalTransformer",
    "CachedTextEncoder",
    "DiffusionActionHead",
    "DiffusionHeadConfig",
    "DiffusionPolicyLoss",
    "OctoPolicy",
    "OctoPolicyConfig",
    "OctoPolicyModule",
    "TransformerConfig",
    "block_causal_mask",
    "chunk_mean",
    "cosine_beta_schedule",
    "project_to_circle",
]
