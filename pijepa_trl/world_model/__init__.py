"""JEPA world model: frame-causal AdaLN predictor, rollout loss, TorchRL model-based env."""

from pijepa_trl.world_model.config import PredictorConfig
from pijepa_trl.world_model.data import LatentWindows
from pijepa_trl.world_model.env import JEPAWorldModelEnv
from pijepa_trl.world_model.evaluate import (
    action_use,
    candidate_separation,
    rollout_errors,
    rollout_metrics,
    token_errors,
    token_grid,
)
from pijepa_trl.world_model.loss import WorldModelLoss, WorldModelLossConfig
from pijepa_trl.world_model.predictor import FrameCausalPredictor, goal_cost
from pijepa_trl.world_model.train import (
    WorldModelEvalConfig,
    load_world_model,
    train_world_model,
    validation_batch,
)

__all__ = [
    "action_use",
    "candidate_separation",
    "FrameCausalPredictor",
    "goal_cost",
    "JEPAWorldModelEnv",
    "LatentWindows",
    "PredictorConfig",
    "WorldModelEvalConfig",
    "WorldModelLoss",
    "WorldModelLossConfig",
    "load_world_model",
    "rollout_errors",
    "rollout_metrics",
    "token_errors",
    "token_grid",
    "train_world_model",
    "validation_batch",
]
