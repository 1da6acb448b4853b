"""The four methods of the paper's comparison, built from one world model and one policy.

* ``Octo``: the policy alone (mean of its N_pi transformed chunks);
* ``MPPI``: Default MPPI, zero-mean Gaussian prior with sigma_max;
* ``Octo-WM``: score the N_pi policy chunks with the world model, keep the best;
* ``PiJEPA``: MPPI warm-started by the policy prior (Algorithm 1).

All four read an observation TensorDict and write ``keys.PLAN`` (..., H, 4):
normalised world-model (local-frame) actions.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pijepa_trl.evaluation.latency import StageTimer
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.planners import (
    GaussianPrior,
    MPPIConfig,
    OctoBaseline,
    OctoWMBaseline,
    PolicyPrior,
    PolicyPriorMPPIPlanner,
)

#: Method names in the paper's table order.
METHODS = ("Octo", "MPPI", "Octo-WM", "PiJEPA")


class TimedModule(TensorDictModuleBase):
    """Runs ``module`` inside ``timer.stage(stage)`` (when a timer is set); same keys, same output."""

    def __init__(self, module: TensorDictModuleBase, *, stage: str) -> None:
        super().__init__()
        self.module = module
        self.stage = stage
        self.timer: StageTimer | None = None
        self.in_keys = list(getattr(module, "in_keys", []))
        self.out_keys = list(getattr(module, "out_keys", []))

    def forward(
        self, tensordict: TensorDictBase, generator: torch.Generator | None = None
    ) -> TensorDictBase:
        if self.timer is None:
            return self.module(tensordict, generator=generator)
        with self.timer.stage(self.stage):
            return self.module(tensordict, generator=generator)


def build_methods(
    *,
    wm_env,
    policy: TensorDictModuleBase,
    wm_normalizer: BoundsNormalizer,
    generator: torch.Generator,
    mppi: MPPIConfig | None = None,
    names: tuple[str, ...] = METHODS,
) -> tuple[dict[str, TensorDictModuleBase], TimedModule]:
    """The methods, sharing one world-model env, one policy and one generator.

    Returns the methods and the timed wrapper around the policy (set its
    ``timer`` to time the policy stage of every method that uses it).
    """
    unknown = sorted(set(names) - set(METHODS))
    if unknown:
        raise ValueError(f"names: unknown methods {unknown}; expected a subset of {METHODS}")
    mppi = mppi or MPPIConfig()
    timed_policy = TimedModule(policy, stage="policy")
    prior = PolicyPrior(timed_policy, normalizer=wm_normalizer)
    horizon = mppi.horizon
    every = {
        "Octo": lambda: OctoBaseline(prior=prior, horizon=horizon, generator=generator),
        "MPPI": lambda: PolicyPriorMPPIPlanner(
            wm_env, prior=GaussianPrior(), config=mppi, generator=generator
        ),
        "Octo-WM": lambda: OctoWMBaseline(
            wm_env, prior=prior, horizon=horizon, generator=generator
        ),
        "PiJEPA": lambda: PolicyPriorMPPIPlanner(
            wm_env, prior=prior, config=mppi, generator=generator
        ),
    }
    return {name: every[name]() for name in METHODS if name in names}, timed_policy
