"""Octo-style language-conditioned diffusion policy: the action prior of PiJEPA.

Example:
    >>> from pijepa_trl.policy import OctoPolicyConfig
    >>> cfg = OctoPolicyConfig.embedded(latent_tokens=16, latent_dim=64, text_dim=64)
    >>> cfg.transformer.dim, cfg.head.diffusion_steps, cfg.horizon
    (128, 20, 8)
"""

from pijepa_trl.policy.data import PolicyBatchSampler, dataset_of, instruction_start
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
from pijepa_trl.policy.report import (
    InstructionFollowingRow,
    counterfactual_starts,
    input_reliance,
    instruction_following_csv,
    instruction_following_report,
    open_loop_ate,
    write_instruction_following_csv,
)
from pijepa_trl.policy.train import (
    PolicyTrainingConfig,
    load_policy,
    mean_forward_step,
    train_policy,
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
    "InstructionFollowingRow",
    "OctoPolicy",
    "OctoPolicyConfig",
    "OctoPolicyModule",
    "PolicyBatchSampler",
    "PolicyTrainingConfig",
    "TransformerConfig",
    "block_causal_mask",
    "chunk_mean",
    "cosine_beta_schedule",
    "counterfactual_starts",
    "dataset_of",
    "input_reliance",
    "instruction_following_csv",
    "instruction_following_report",
    "instruction_start",
    "load_policy",
    "mean_forward_step",
    "open_loop_ate",
    "project_to_circle",
    "train_policy",
    "write_instruction_following_csv",
]
