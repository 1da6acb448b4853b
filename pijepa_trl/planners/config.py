"""Configuration of the policy-guided MPPI planner (paper, section 3.3 and 4.1)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from pijepa_trl.configuration import check_field_types
from pijepa_trl.planners.noise import check_noise_beta

Selection = Literal["sample", "mean", "best"]
SELECTIONS = ("sample", "mean", "best")
GenericCost = Literal["terminal", "sum"]
GENERIC_COSTS = ("terminal", "sum")
ExploreUpdate = Literal["own", "fixed"]
EXPLORE_UPDATES = ("own", "fixed")


@dataclass
class MPPIConfig:
    """Hyper-parameters of :class:`~pijepa_trl.planners.PolicyPriorMPPIPlanner`.

    The defaults are the paper's (J=4, N=32, K=4, lambda=0.8, sigma in
    [0.01, 0.05], H=8).

    Example:
        >>> MPPIConfig().num_samples
        32
        >>> MPPIConfig(num_elites=64)
        Traceback (most recent call last):
        ...
        ValueError: num_elites: expected 1 <= num_elites <= num_samples (32), found 64
    """

    horizon: int = 8
    """H: number of actions in a plan."""
    iterations: int = 4
    """J: MPPI refinement iterations."""
    num_samples: int = 32
    """N: candidate action sequences sampled per iteration."""
    num_elites: int = 4
    """K: lowest-cost candidates that update the sampling distribution."""
    temperature: float = 0.8
    """lambda: inverse temperature of the elite weights exp(lambda (c_min - c_k))."""
    std_min: float = 0.01
    """sigma_min: lower clamp of the sampling std (normalised action units)."""
    std_max: float = 0.05
    """sigma_max: upper clamp of the sampling std; also sigma^0 of the zero-mean prior."""
    action_low: float = -1.0
    """Candidates are clamped to [action_low, action_high] (normalised actions)."""
    action_high: float = 1.0
    """Upper clamp of the candidates."""
    selection: Selection = "sample"
    """Returned plan: "sample" one elite with probability w_k (paper), "mean" the
    final weighted mean, or "best" the lowest-cost candidate of the last iteration."""
    generic_cost: GenericCost = "terminal"
    """Cost on envs without ``candidate_costs``: minus the last step's reward
    ("terminal", the paper's eq. plan_cost) or minus the summed rewards ("sum")."""
    keep_prior_samples: bool = False
    """Keep the prior's own samples (PiJEPA: the N_pi policy chunks) among the
    candidates of every iteration, scored once (TD-MPC2's ``num_pi_trajs``). The
    paper's Algorithm 1 (False) only fits a Gaussian to them, which can lose the
    best one when sigma is clamped small."""
    keep_previous_plan: bool = False
    """For closed-loop replanning: keep the previous control step's plan (``keys.PLAN``
    in the input, as :class:`~pijepa_trl.planners.closed_loop.ClosedLoopPlanner` and
    torchrl rollouts carry it), shifted by one step with its last action repeated,
    among the candidates of every iteration, scored once; where there is none (the
    first step, rows flagged ``keys.IS_INIT``, an open-loop call) the prior's mean
    takes its place. MPC's usual warm start, here beside the prior rather than
    instead of it."""
    heading_on_circle: bool = False
    """Put each sampled step's (sin, cos) back on the unit circle before scoring
    (:class:`~pijepa_trl.planners.projection.HeadingOnCircle`; needs the world
    model's action normaliser). The paper samples them independently."""
    noise_beta: float = 0.0
    """Colour of the sampling noise along the horizon (iCEM): its power spectrum falls as
    ``1 / f**noise_beta`` (:func:`~pijepa_trl.planners.noise.coloured_noise`). 0 is the
    paper's white noise, every step drawn independently; 2 varies slowly over the plan
    (smooth turns and speed changes). Every step keeps the std sigma."""
    explore_fraction: float = 0.0
    """The share of the N candidates of every iteration (E = floor(fraction x N), the
    :attr:`explore_samples`) drawn from a second Gaussian that starts at
    Default MPPI's distribution (mean 0, std ``std_max``, noise colour ``explore_noise_beta``)
    rather than around the prior's mean; both compete for the elites. With
    ``explore_update`` "own" the second Gaussian is refined by the elites of its own
    candidates (Default MPPI's search inside PiJEPA's, one pool of elites for the update of
    the first and for the plan), with "fixed" it stays at its start. 0 (the paper): one
    Gaussian. In NavWorld's closed loop half of the candidates from it followed walls more
    often and lost turns the policy alone solves (docs/results.md, "What limits planning",
    item 5), so the main job's closed loop uses it only where the policy's samples disagree
    (``explore_min_sample_std``)."""
    explore_min_sample_std: float = 0.0
    """Explore only where the prior is unsure: a row draws the exploring candidates when its
    prior's own samples (the policy's N_pi chunks, ``PriorOutput.samples``) spread by at
    least this much (their population std, averaged over the plan's H x A entries, in
    normalised action units); the other rows draw those E from the first Gaussian too, so
    they plan as without exploring. Decided once per plan, from the prior alone (no
    instruction, no cost). 0: every row explores. Needs a prior with at least two samples.
    On NavWorld's tuning worlds the policy's samples spread by 0.03-0.15 on easy
    behaviours and 0.13-0.48 on landmarks and walls (docs/results.md, "What limits
    planning", item 5)."""
    explore_noise_beta: float = 2.0
    """Noise colour of the exploring candidates (Default MPPI's in the main job)."""
    explore_update: ExploreUpdate = "own"
    """How the exploring Gaussian moves between iterations: "own" or "fixed"."""
    prior_penalty: float = 0.0
    """Weight of a trust region around the prior's own samples: every candidate's cost gets
    ``prior_penalty`` x its squared distance to the nearest of them (mean over the plan's
    H x A entries, normalised action units), so that the search leaves the policy's
    chunks only for a clearly lower world-model cost; the candidates' and elites' costs
    in the plan outputs include it. Needs a prior with samples (the policy's N_pi
    chunks). 0: off (the paper). On NavWorld's tuning worlds the weights 2 and 4 moved
    PiJEPA by -0.004 m (generator seed 7) and by -0.001 m or less (seed 21), every
    interval including 0, so the main job leaves it off (docs/results.md, "What limits
    planning", item 4)."""
    eps: float = 1e-8
    """Added to every denominator."""

    def __post_init__(self) -> None:
        check_field_types(self)  # the values may come from JSON (--mppi)
        for name in ("horizon", "iterations", "num_samples"):
            value = getattr(self, name)
            if value < 1:
                raise ValueError(f"{name}: expected a positive int, found {value!r}")
        if not 1 <= self.num_elites <= self.num_samples:
            raise ValueError(
                f"num_elites: expected 1 <= num_elites <= num_samples ({self.num_samples}), "
                f"found {self.num_elites!r}"
            )
        if not (math.isfinite(self.temperature) and self.temperature > 0):
            raise ValueError(
                f"temperature: expected a finite value > 0, found {self.temperature!r}"
            )
        if not (0 < self.std_min <= self.std_max and math.isfinite(self.std_max)):
            raise ValueError(
                f"std_min, std_max: expected 0 < std_min <= std_max < inf, "
                f"found {self.std_min!r}, {self.std_max!r}"
            )
        if not self.action_low < self.action_high:
            raise ValueError(
                f"action_low, action_high: expected low < high, "
                f"found {self.action_low!r}, {self.action_high!r}"
            )
        if not (math.isfinite(self.prior_penalty) and self.prior_penalty >= 0):
            raise ValueError(
                f"prior_penalty: expected a finite value >= 0, found {self.prior_penalty!r}"
            )
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection: expected one of {SELECTIONS}, found {self.selection!r}")
        if self.generic_cost not in GENERIC_COSTS:
            raise ValueError(
                f"generic_cost: expected one of {GENERIC_COSTS}, found {self.generic_cost!r}"
            )
        check_noise_beta(self.noise_beta, "noise_beta")
        check_noise_beta(self.explore_noise_beta, "explore_noise_beta")
        if not 0 <= self.explore_fraction < 1:
            raise ValueError(
                f"explore_fraction: expected a share 0 <= fraction < 1, "
                f"found {self.explore_fraction!r}"
            )
        if not 0 <= self.explore_min_sample_std < math.inf:
            raise ValueError(
                f"explore_min_sample_std: expected a finite std >= 0, "
                f"found {self.explore_min_sample_std!r}"
            )
        if self.explore_update not in EXPLORE_UPDATES:
            raise ValueError(
                f"explore_update: expected one of {EXPLORE_UPDATES}, found {self.explore_update!r}"
            )
        if not self.eps > 0:
            raise ValueError(f"eps: expected > 0, found {self.eps!r}")

    @property
    def explore_samples(self) -> int:
        """E: how many of the N candidates of an iteration the exploring Gaussian draws."""
        return int(self.explore_fraction * self.num_samples)

    @property
    def gates_exploring(self) -> bool:
        """Whether some candidates explore and only where the prior's samples disagree (the
        planner then needs a prior with at least two samples per row)."""
        return bool(self.explore_samples and self.explore_min_sample_std)
