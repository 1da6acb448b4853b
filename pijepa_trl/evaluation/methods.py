"""The four methods of the paper's comparison, built from one world model and one policy.

* ``Octo``: the policy alone (mean of its N_pi transformed chunks);
* ``MPPI``: Default MPPI, zero-mean Gaussian prior with sigma_max;
* ``Octo-WM``: score the N_pi policy chunks with the world model, keep the best;
* ``PiJEPA``: MPPI warm-started by the policy prior (Algorithm 1).

All four read an observation TensorDict and write ``keys.PLAN`` (..., H, 4):
normalised world-model (local-frame) actions.

:data:`METHOD_SPECS` is the one registry of methods: a new method is one
entry (its builder, which trained models it needs, whether it reads the MPPI
settings, its cost); the evaluation units, their fingerprints, their place in
the main job's graph and the tables follow from it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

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

#: The trained models a method may need.
WORLD_MODEL, POLICY = "world_model", "policy"


@dataclass(frozen=True)
class MethodParts:
    """What a method is built from: one world-model env, one policy prior, one generator."""

    wm_env: object
    """The world-model env (None when no method built needs the world model)."""
    prior: PolicyPrior | None
    """The policy prior (None when no method built needs the policy)."""
    mppi: MPPIConfig
    """PiJEPA's MPPI settings."""
    default_mppi: MPPIConfig
    """Default MPPI's (the zero-mean Gaussian prior's) MPPI settings."""
    generator: torch.Generator
    normalizer: BoundsNormalizer
    """The world model's local-frame action normaliser."""


@dataclass(frozen=True)
class MethodSpec:
    """One method of the comparison."""

    name: str
    """Its name in the tables."""
    build: Callable[[MethodParts], TensorDictModuleBase]
    """Builds the planner from the shared parts."""
    needs: tuple[str, ...]
    """The trained models it runs (:data:`WORLD_MODEL`, :data:`POLICY`): its units wait for
    their trainings, and only their checkpoints count in the units' fingerprints."""
    uses_mppi: bool
    """Its result depends on the MPPI settings (beyond the horizon)."""
    open_loop_cost: float
    """Rough seconds of its open-loop unit (200 windows x 3 seeds, one thread, the 2-core
    reference CPU; relative to each other as measured in a default run): the graph runs the
    longest critical path first."""
    closed_loop_cost: float
    """Rough seconds of its closed-loop unit (32 tasks)."""


#: The name of Default MPPI (the zero-mean Gaussian prior), the one method of ``default_mppi``.
DEFAULT_MPPI = "MPPI"
#: The methods, in the paper's table order.
METHOD_SPECS = (
    MethodSpec(
        "Octo",
        lambda p: OctoBaseline(prior=p.prior, horizon=p.mppi.horizon, generator=p.generator),
        needs=(POLICY,),
        uses_mppi=False,
        open_loop_cost=3.0,
        closed_loop_cost=6.5,
    ),
    MethodSpec(
        DEFAULT_MPPI,
        lambda p: PolicyPriorMPPIPlanner(
            p.wm_env,
            prior=GaussianPrior(),
            config=p.default_mppi,
            generator=p.generator,
            normalizer=p.normalizer,
        ),
        needs=(WORLD_MODEL,),
        uses_mppi=True,
        open_loop_cost=81.0,
        closed_loop_cost=36.0,
    ),
    MethodSpec(
        "Octo-WM",
        lambda p: OctoWMBaseline(
            p.wm_env, prior=p.prior, horizon=p.mppi.horizon, generator=p.generator
        ),
        needs=(WORLD_MODEL, POLICY),
        uses_mppi=False,
        open_loop_cost=4.5,
        closed_loop_cost=10.0,
    ),
    MethodSpec(
        "PiJEPA",
        lambda p: PolicyPriorMPPIPlanner(
            p.wm_env, prior=p.prior, config=p.mppi, generator=p.generator
        ),
        needs=(WORLD_MODEL, POLICY),
        uses_mppi=True,
        open_loop_cost=100.0,
        closed_loop_cost=64.0,
    ),
)
#: Method names in the paper's table order.
METHODS = tuple(m.name for m in METHOD_SPECS)
#: Each method's spec by name.
SPECS = {m.name: m for m in METHOD_SPECS}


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
    wm_env=None,
    policy: TensorDictModuleBase | None = None,
    wm_normalizer: BoundsNormalizer,
    generator: torch.Generator,
    mppi: MPPIConfig | None = None,
    default_mppi: MPPIConfig | None = None,
    names: tuple[str, ...] = METHODS,
) -> tuple[dict[str, TensorDictModuleBase], TimedModule | None]:
    """The methods, sharing one world-model env, one policy and one generator.

    ``wm_env`` and ``policy`` may be left out when none of ``names`` needs
    them (``MethodSpec.needs``): ``Octo`` alone builds from the policy and the
    world model's normaliser. ``mppi`` configures PiJEPA, ``default_mppi`` Default MPPI
    (None: both ``mppi``; None for ``mppi``: the paper's). Returns the methods and the timed wrapper around
    the policy (None without a policy; set its ``timer`` to time the policy
    stage of every method that uses it).
    """
    unknown = sorted(set(names) - set(METHODS))
    if unknown:
        raise ValueError(f"names: unknown methods {unknown}; expected a subset of {METHODS}")
    given = {WORLD_MODEL: wm_env is not None, POLICY: policy is not None}
    for spec in METHOD_SPECS:
        lacking = [n for n in spec.needs if not given[n]] if spec.name in names else []
        if lacking:
            raise ValueError(f"{spec.name}: needs the {' and the '.join(lacking)}, found none")
    mppi = mppi or MPPIConfig()
    default_mppi = default_mppi or mppi
    timed_policy = TimedModule(policy, stage="policy") if policy is not None else None
    prior = PolicyPrior(timed_policy, normalizer=wm_normalizer) if policy is not None else None
    parts = MethodParts(
        wm_env=wm_env,
        prior=prior,
        mppi=mppi,
        default_mppi=default_mppi,
        generator=generator,
        normalizer=wm_normalizer,
    )
    built = {m.name: m.build(parts) for m in METHOD_SPECS if m.name in names}
    return built, timed_policy
