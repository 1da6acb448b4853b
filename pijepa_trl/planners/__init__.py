"""Planners over a model-based env: PiJEPA's policy-guided MPPI, its priors and baselines."""

from pijepa_trl.planners.baselines import OctoBaseline, OctoWMBaseline
from pijepa_trl.planners.closed_loop import ClosedLoopPlanner
from pijepa_trl.planners.config import MPPIConfig
from pijepa_trl.planners.gaussian_prior import GaussianPrior
from pijepa_trl.planners.mppi import PolicyPriorMPPIPlanner
from pijepa_trl.planners.policy_prior import PolicyPrior, tolerant_start_to_local
from pijepa_trl.planners.prior_base import ActionPrior, PriorOutput
from pijepa_trl.planners.scoring import (
    candidate_costs,
    generic_candidate_costs,
    has_fast_path,
    model_state,
)
from pijepa_trl.planners.warm_start_prior import WarmStartPrior

__all__ = [
    "ActionPrior",
    "ClosedLoopPlanner",
    "GaussianPrior",
    "MPPIConfig",
    "OctoBaseline",
    "OctoWMBaseline",
    "PolicyPrior",
    "PolicyPriorMPPIPlanner",
    "PriorOutput",
    "WarmStartPrior",
    "candidate_costs",
    "generic_candidate_costs",
    "has_fast_path",
    "model_state",
    "tolerant_start_to_local",
]
