"""JEPA world model: frame-causal AdaLN predictor, rollout loss, TorchRL model-based env."""

from pijepa_trl.world_model.config import PredictorConfig
from pijepa_trl.world_model.env import JEPAWorldModelEnv
from pijepa_trl.world_model.loss import WorldModelLoss, WorldModelLossConfig
from pijepa_trl.world_model.predictor import FrameCausalPredictor

__all__ = [
    "FrameCausalPredictor",
    "JEPAWorldModelEnv",
    "PredictorConfig",
    "WorldModelLoss",
    "WorldModelLossConfig",
]
