"""The one trainer shared by the world model and the policy."""

from pijepa_trl.training.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_NAME,
    config_to_dict,
    load_checkpoint,
    safe_torch_load,
    save_checkpoint,
)
from pijepa_trl.training.config import TrainerConfig
from pijepa_trl.training.distributed import DistInfo, init_distributed
from pijepa_trl.training.schedule import warmup_cosine
from pijepa_trl.training.trainer import NORMALIZER_NAME, Trainer, fit_in_run_folder

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_NAME",
    "DistInfo",
    "NORMALIZER_NAME",
    "Trainer",
    "TrainerConfig",
    "config_to_dict",
    "fit_in_run_folder",
    "init_distributed",
    "load_checkpoint",
    "safe_torch_load",
    "save_checkpoint",
    "warmup_cosine",
]
