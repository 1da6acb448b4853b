"""PolicyPriorMPPIPlanner: the paper's Algorithm 1 as a torchrl MPC planner."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.modules.planners import MPCPlannerBase

from pijepa_trl import keys
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.planners.config import MPPIConfig
from pijepa_trl.planners.gaussian_prior import GaussianPrior
from pijepa_trl.planners.noise import coloured_noise
from pijepa_trl.planners.outputs import write_plan_outputs
from pijepa_trl.planners.prior_base import ActionPrior, PriorOutput, check_prior_output
from pijepa_trl.planners.projection import HeadingOnCircle
from pijepa_trl.planners.scoring import candidate_costs, model_state


class PolicyPriorMPPIPlanner(MPCPlannerBase):
    """MPPI over a model-based env, started from a pluggable prior (paper, Algorithm 1).

    ``planner(td)`` keeps torchrl's :meth:`MPCPlannerBase.forward`: it calls
    :meth:`planning` and writes the first action of the plan at ``action_key``.
    :meth:`planning` runs, for a TensorDict of any batch shape ``*B`` (every
    row planned at once):

    1. :meth:`init_distribution`: (mu^0, sigma^0) from the prior, sigma clamped
       to ``[std_min, std_max]``;
       with ``config.keep_prior_samples``, the prior's own samples (the policy's
       N_pi chunks) are scored once and join the candidates of every iteration,
       and so does, with ``config.keep_previous_plan``, :meth:`previous_plan`;
       with ``config.explore_fraction`` > 0 a second, exploring Gaussian starts at
       Default MPPI's (mean 0, std ``std_max``), in every row or in the rows
       :meth:`exploring_rows` picks;
    2. J times: :meth:`sample` N candidates ``clamp(mu + sigma * eps, -1, 1)``,
       :meth:`score` them (terminal latent distance to the goal),
       :meth:`elites` (top-K lowest costs and their weights
       ``exp(lambda (c_min - c_k))`` normalised, which cannot overflow), and
       :meth:`update` (weighted mean and std, std clamped); the exploring Gaussian
       draws E of the N candidates, they compete for the same elites, and it is
       refined by the elites of its own E (or stays, ``explore_update="fixed"``);
    3. :meth:`select`: one elite drawn with probability w_k (the paper), or the
       weighted mean, or the best candidate (``config.selection``).

    Diagnostics go under ``("planner", ...)`` in the input TensorDict:
    ``keys.PLAN`` (*B, H, *S), ``keys.PLAN_MEAN``, ``keys.PLAN_STD``,
    ``keys.PLAN_COSTS`` (*B, J, N) (M + N with M kept candidates, first; the E
    exploring ones last), ``keys.PLAN_COST`` (*B,),
    ``keys.PRIOR_MEAN`` and ``keys.PRIOR_STD`` (*B, H, *S), and with an exploring
    Gaussian ``keys.PLAN_EXPLORED`` (*B,): the rows that drew from it.

    ``td`` may be an observation rather than an env state: when it lacks some of
    the env's state keys (e.g. ``JEPAWorldModelEnv``'s KV cache), the state is
    built once per call with ``env.reset(td)`` (see
    :func:`~pijepa_trl.planners.scoring.model_state`); ``td`` is not modified
    except for the outputs.

    Scoring uses ``env.candidate_costs(td, actions)`` when the env has it (the
    batched, KV-cached fast path of ``JEPAWorldModelEnv``), else rolls the
    candidates through the env's ``step`` and takes minus the terminal reward
    (see :mod:`pijepa_trl.planners.scoring`). NaN or +inf costs count as the
    worst possible cost.

    Args:
        env: a torchrl env that is not batch-locked (e.g. ``JEPAWorldModelEnv``).
        prior: initial distribution; ``GaussianPrior()`` (Default MPPI) if omitted,
            ``PolicyPrior(...)`` for PiJEPA, ``WarmStartPrior()`` for closed loop.
        config: hyper-parameters (the paper's by default).
        generator: source of all randomness (same seed, same plan).
        action_key: where the first action is written.
        normalizer: the world model's action normaliser, for ``config.heading_on_circle``
            (default: the prior's, when it has one).

    Example:
        >>> from pijepa_trl.planners.testing import LinearLatentEnv
        >>> from tensordict import TensorDict
        >>> env = LinearLatentEnv(latent_dim=4, action_dim=2)
        >>> td = env.reset(TensorDict({"latent": torch.zeros(4), "goal_latent": torch.ones(4)}, []))
        >>> planner = PolicyPriorMPPIPlanner(env, generator=torch.Generator().manual_seed(0))
        >>> out = planner(td)
        >>> tuple(out["action"].shape), tuple(out[keys.PLAN_COSTS].shape)
        ((2,), (4, 32))
    """

    def __init__(
        self,
        env: EnvBase,
        *,
        prior: ActionPrior | None = None,
        config: MPPIConfig | None = None,
        generator: torch.Generator | None = None,
        action_key=keys.ACTION,
        normalizer: BoundsNormalizer | None = None,
    ) -> None:
        super().__init__(env=env, action_key=action_key)
        self.config = config if config is not None else MPPIConfig()
        if not isinstance(self.config, MPPIConfig):
            raise ValueError(f"config: expected an MPPIConfig, found {type(self.config).__name__}")
        self.prior = prior if prior is not None else GaussianPrior()
        if not isinstance(self.prior, ActionPrior):
            raise ValueError(f"prior: expected an ActionPrior, found {type(self.prior).__name__}")
        self.generator = generator
        self.project = None
        if self.config.heading_on_circle:
            normalizer = (
                normalizer if normalizer is not None else getattr(prior, "normalizer", None)
            )
            if normalizer is None:
                raise ValueError(
                    "config.heading_on_circle needs the world model's action normaliser: "
                    "pass normalizer= (or a prior that has one, like PolicyPrior)"
                )
            self.project = HeadingOnCircle(normalizer)
        self.action_shape = tuple(self.action_spec.shape)
        self.action_dim = math.prod(self.action_shape)

    # -- Algorithm 1, one step per method -------------------------------------------------

    def init_distribution(self, td: TensorDictBase) -> PriorOutput:
        """Stage 1: (mu^0, sigma^0) (*B, H, A) from the prior, sigma clamped."""
        cfg = self.config
        out = self.prior(
            td,
            horizon=cfg.horizon,
            action_dim=self.action_dim,
            dtype=self.action_spec.dtype,
            generator=self.generator,
        )
        check_prior_output(out, td.batch_size, cfg.horizon, self.action_dim)
        device = self.env.device  # a TensorDict without a device gives the prior's on CPU
        mean = out.mean.to(device).clamp(cfg.action_low, cfg.action_high)
        std = out.std.to(device).clamp(cfg.std_min, cfg.std_max)
        samples = out.samples
        if samples is not None:
            samples = samples.to(device=device, dtype=mean.dtype)
            samples = samples.clamp(cfg.action_low, cfg.action_high)
        return PriorOutput(mean=mean, std=std, samples=samples)

    def previous_plan(self, td: TensorDictBase, fallback: torch.Tensor) -> torch.Tensor:
        """(*B, 1, H, A): the previous control step's plan (``td``'s ``keys.PLAN``) shifted
        by one step, its last action repeated. Where there is none (no plan in ``td``: the
        first step; rows flagged ``keys.IS_INIT``: an episode starts) it is ``fallback``
        (*B, H, A), the prior's mean, so every step keeps the same number of candidates."""
        previous = td.get(keys.PLAN, None)
        if previous is None:
            return fallback.unsqueeze(-3)
        batch, cfg = td.batch_size, self.config
        expected = (*batch, cfg.horizon, *self.action_shape)
        if tuple(previous.shape) != expected:
            raise ValueError(
                f"keep_previous_plan: expected the previous plan {keys.PLAN} of shape "
                f"{expected} (*B, H, *S), found {tuple(previous.shape)}"
            )
        previous = previous.reshape(*fallback.shape).to(fallback)
        shifted = torch.cat((previous[..., 1:, :], previous[..., -1:, :]), dim=-2)
        start = td.get(keys.IS_INIT, None)
        if start is not None:
            start = start.reshape(*batch, -1).any(-1)[..., None, None]  # (*B, 1, 1)
            shifted = torch.where(start, fallback, shifted)
        return shifted.clamp(cfg.action_low, cfg.action_high).unsqueeze(-3)

    def sample(
        self,
        mean: torch.Tensor,
        std: torch.Tensor,
        count: int | None = None,
        noise_beta: float | None = None,
    ) -> torch.Tensor:
        """``count`` (default N) candidates (*B, count, H, A) = clamp(mu + sigma * eps, low,
        high), eps ~ N(0, I) (``noise_beta``, default ``config.noise_beta``, > 0:
        unit-variance noise correlated along H)."""
        cfg = self.config
        count = cfg.num_samples if count is None else count
        beta = cfg.noise_beta if noise_beta is None else noise_beta
        batch = mean.shape[:-2]
        shape = (*batch, count, *mean.shape[-2:])  # (*B, count, H, A)
        noise = coloured_noise(
            shape, beta, generator=self.generator, dtype=mean.dtype, device=mean.device
        )
        candidates = mean.unsqueeze(-3) + std.unsqueeze(-3) * noise
        candidates = candidates.clamp(cfg.action_low, cfg.action_high)
        if self.project is not None:
            candidates = self.project(candidates).clamp(cfg.action_low, cfg.action_high)
        return candidates

    def exploring_rows(self, prior: PriorOutput) -> torch.Tensor | None:
        """(*B,) True for the rows that draw exploring candidates: those whose prior samples
        spread by at least ``config.explore_min_sample_std`` (population std over the
        samples, averaged over H x A); None when every row does (a gate of 0)."""
        if not self.config.gates_exploring:
            return None
        samples = prior.samples
        if samples is None or samples.shape[-3] < 2:
            found = "none" if samples is None else f"{samples.shape[-3]}"
            raise ValueError(
                "explore_min_sample_std: expected a prior with at least 2 samples per row "
                f"(PolicyPrior's N_pi chunks) to measure their spread, found {found}"
            )
        spread = samples.std(-3, correction=0).mean((-1, -2))  # (*B,)
        return spread >= self.config.explore_min_sample_std

    def score(self, td: TensorDictBase, candidates: torch.Tensor) -> torch.Tensor:
        """Costs (*B, N) of candidates (*B, N, H, A); NaN and +inf become +inf."""
        batch = td.batch_size
        actions = candidates.reshape(*batch, *candidates.shape[len(batch) : -1], *self.action_shape)
        costs = candidate_costs(self.env, td, actions, generic_cost=self.config.generic_cost)
        return torch.nan_to_num(costs, nan=math.inf, posinf=math.inf)

    def prior_distance(self, candidates: torch.Tensor, samples: torch.Tensor) -> torch.Tensor:
        """(*B, N): each candidate's (*B, N, H, A) squared distance to the nearest of the
        prior's samples (*B, M, H, A), mean over H x A (``config.prior_penalty``'s term)."""
        gaps = candidates.unsqueeze(-3) - samples.unsqueeze(-4)  # (*B, N, M, H, A)
        return gaps.square().mean((-1, -2)).amin(-1)

    def elites(
        self, candidates: torch.Tensor, costs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Top-K elites (*B, K, H, A), their costs (*B, K) ascending and weights (*B, K).

        ``w_k = exp(lambda (c_min - c_k)) / (sum_k' exp(lambda (c_min - c_k')) + eps)``:
        every exponent is <= 0 and the best elite's is 0, so nothing overflows
        and the denominator is >= 1. Elites with infinite cost get weight 0. Fewer than K
        candidates (the exploring ones, ``config.explore_samples``) are all elites.
        """
        cfg = self.config
        k = min(cfg.num_elites, costs.shape[-1])
        elite_costs, index = costs.topk(k, dim=-1, largest=False, sorted=True)
        gather = index[..., None, None].expand(*index.shape, *candidates.shape[-2:])
        elite_actions = candidates.gather(-3, gather)  # (*B, K, H, A)
        best = elite_costs[..., :1]  # (*B, 1) c_min
        gap = (best - elite_costs).to(candidates.dtype)  # (*B, K) <= 0
        finite = torch.isfinite(elite_costs) & torch.isfinite(best)
        logits = torch.where(finite, cfg.temperature * gap, torch.full_like(gap, -math.inf))
        logits[..., 0] = 0.0  # the best elite always counts, even if every cost is inf
        unnorm = logits.exp()
        weights = unnorm / (unnorm.sum(-1, keepdim=True) + cfg.eps)
        return elite_actions, elite_costs, weights

    def update(
        self, elite_actions: torch.Tensor, weights: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """mu = sum_k w_k a_k, sigma = clamp(sqrt(sum_k w_k (a_k - mu)^2)): (*B, H, A) each."""
        cfg = self.config
        w = weights[..., None, None]  # (*B, K, 1, 1)
        mean = (w * elite_actions).sum(-3)  # (*B, H, A)
        var = (w * (elite_actions - mean.unsqueeze(-3)).square()).sum(-3)
        std = var.clamp_min(0.0).sqrt().clamp(cfg.std_min, cfg.std_max)
        return mean, std

    def select(
        self,
        td: TensorDictBase,
        elite_actions: torch.Tensor,
        elite_costs: torch.Tensor,
        weights: torch.Tensor,
        mean: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The plan (*B, H, A) and its cost (*B,), by ``config.selection``."""
        selection = self.config.selection
        if selection == "mean":
            plan = mean.clamp(self.config.action_low, self.config.action_high)
            return plan, self.score(td, plan.unsqueeze(-3)).squeeze(-1)
        if selection == "best":
            return elite_actions.select(-3, 0), elite_costs[..., 0]
        flat = weights.reshape(-1, weights.shape[-1])  # (prod B, K)
        pick = torch.multinomial(flat, 1, generator=self.generator)  # (prod B, 1)
        pick = pick.reshape(weights.shape[:-1])  # (*B,)
        gather = pick[..., None, None, None].expand(*pick.shape, 1, *elite_actions.shape[-2:])
        plan = elite_actions.gather(-3, gather).squeeze(-3)  # (*B, H, A)
        cost = elite_costs.gather(-1, pick[..., None]).squeeze(-1)  # (*B,)
        return plan, cost

    # -- torchrl entry point ---------------------------------------------------------------

    @torch.no_grad()
    def planning(self, td: TensorDictBase) -> torch.Tensor:
        """Algorithm 1 for every row of ``td``; returns the first action (*B, *S)."""
        batch = td.batch_size
        state = model_state(self.env, td)
        prior = self.init_distribution(td)
        mean, std = prior.mean, prior.std
        # kept candidates (*B, M, H, A): scored once, candidates in every iteration
        kept = kept_costs = None
        if self.config.keep_prior_samples and prior.samples is not None:
            kept = prior.samples
        if self.config.keep_previous_plan:
            previous = self.previous_plan(td, prior.mean)
            kept = previous if kept is None else torch.cat((kept, previous), dim=-3)
        explore = self.config.explore_samples  # E of the N from the exploring Gaussian
        if explore:
            explore_mean = torch.zeros_like(mean)
            explore_std = torch.full_like(std, self.config.std_max)
            exploring = self.exploring_rows(prior)  # (*B,) or None: every row
        penalty = self.config.prior_penalty
        if penalty and prior.samples is None:
            raise ValueError(
                "prior_penalty: expected a prior with samples (PolicyPrior's N_pi chunks) to "
                "measure the candidates' distance to, found none"
            )

        def scored(candidates: torch.Tensor) -> torch.Tensor:
            costs = self.score(state, candidates)  # (*B, N)
            if penalty:
                costs = costs + penalty * self.prior_distance(candidates, prior.samples)
            return costs

        all_costs = []
        for _ in range(self.config.iterations):
            samples = self.sample(mean, std, self.config.num_samples - explore)  # (*B, N-E, H, A)
            if explore:
                explored = self.sample(
                    explore_mean, explore_std, explore, self.config.explore_noise_beta
                )  # (*B, E, H, A)
                if exploring is not None:  # the other rows draw these E around the prior too
                    around_prior = self.sample(mean, std, explore)
                    explored = torch.where(exploring[..., None, None, None], explored, around_prior)
                samples = torch.cat((samples, explored), dim=-3)
            candidates = samples if kept is None else torch.cat((kept, samples), dim=-3)
            if kept_costs is None:  # every candidate is new; the kept ones join the first
                costs = scored(candidates)  # rollout instead of one of their own
                kept_costs = None if kept is None else costs[..., : kept.shape[-3]]  # (*B, M)
            else:
                costs = torch.cat((kept_costs, scored(samples)), dim=-1)
            all_costs.append(costs)
            elite_actions, elite_costs, weights = self.elites(candidates, costs)
            mean, std = self.update(elite_actions, weights)
            if explore and self.config.explore_update == "own":
                own_elites, _, own_weights = self.elites(explored, costs[..., -explore:])
                explore_mean, explore_std = self.update(own_elites, own_weights)
        plan, cost = self.select(state, elite_actions, elite_costs, weights, mean)
        write_plan_outputs(
            td,
            plan=plan,
            mean=mean,
            std=std,
            action_shape=self.action_shape,
            costs=torch.stack(all_costs, dim=-2),  # (*B, J, N)
            cost=cost,
            prior_mean=prior.mean,
            prior_std=prior.std,
        )
        if explore:
            rows = torch.ones(batch, dtype=torch.bool, device=mean.device)
            td.set(keys.PLAN_EXPLORED, rows if exploring is None else exploring)
        return plan.select(-2, 0).reshape(*batch, *self.action_shape)
