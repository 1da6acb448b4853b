"""Tiny policy builders shared by the policy tests."""

from __future__ import annotations

import pytest
import torch

from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.policy import (
    DiffusionHeadConfig,
    OctoPolicy,
    OctoPolicyConfig,
    OctoPolicyModule,
    TransformerConfig,
)

N_TOKENS, D_LATENT, L_TEXT, D_TEXT, H = 4, 6, 3, 5, 3


def tiny_config(**overrides) -> OctoPolicyConfig:
    base = dict(
        latent_tokens=N_TOKENS,
        latent_dim=D_LATENT,
        text_dim=D_TEXT,
        text_tokens=L_TEXT,
        horizon=H,
        transformer=TransformerConfig(dim=8, depth=1, heads=2),
        head=DiffusionHeadConfig(hidden_dim=16, num_blocks=1, diffusion_steps=5),
    )
    base.update(overrides)
    return OctoPolicyConfig(**base)


def tiny_policy(seed: int = 0, **overrides) -> OctoPolicy:
    torch.manual_seed(seed)
    return OctoPolicy(config=tiny_config(**overrides)).eval()


def unit_normalizer(scale: float = 1.0) -> BoundsNormalizer:
    return BoundsNormalizer(low=-scale * torch.ones(4), high=scale * torch.ones(4))


@pytest.fixture
def policy() -> OctoPolicy:
    return tiny_policy()


@pytest.fixture
def module(policy) -> OctoPolicyModule:
    return OctoPolicyModule(policy=policy, normalizer=unit_normalizer(), num_samples=4)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models run fastest on one thread (no sync between threads per small op)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
