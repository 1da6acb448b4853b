"""Frozen image encoders, text encoders and the feature cache."""

from pijepa_trl.encoders.cache import FeatureCache, encode_store
from pijepa_trl.encoders.frozen import (
    EncoderSpec,
    FrozenEncoder,
    FrozenEncoderConfig,
    freeze_module,
)
from pijepa_trl.encoders.navworld_encoder import NavWorldEncoderConfig, RandomConvBackbone
from pijepa_trl.encoders.registry import (
    DEFAULT_ENCODER,
    available_encoders,
    check_weights,
    load_encoder,
    verify_encoder,
)
from pijepa_trl.encoders.text import (
    HashedTextConfig,
    HashedTextEncoder,
    T5TextEncoder,
    TextEncoder,
    load_text_encoder,
)

__all__ = [
    "EncoderSpec",
    "FeatureCache",
    "FrozenEncoder",
    "FrozenEncoderConfig",
    "HashedTextConfig",
    "HashedTextEncoder",
    "NavWorldEncoderConfig",
    "RandomConvBackbone",
    "T5TextEncoder",
    "TextEncoder",
    "DEFAULT_ENCODER",
    "available_encoders",
    "check_weights",
    "verify_encoder",
    "encode_store",
    "freeze_module",
    "load_encoder",
    "load_text_encoder",
]
