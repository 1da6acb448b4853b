"""PolicyPriorMPPIPlanner: Algorithm 1, shapes, determinism, convergence, numerics."""

from __future__ import annotations

import math
import re

import pytest
import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.planners import GaussianPrior, MPPIConfig, PolicyPriorMPPIPlanner
from pijepa_trl.planners.testing import FastLinearLatentEnv, LinearLatentEnv
from tests.planners.conftest import make_state


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
@pytest.mark.parametrize("fast", [False, True])
def test_shapes_and_diagnostics(batch, fast):
    env = (FastLinearLatentEnv if fast else LinearLatentEnv)(latent_dim=4, action_dim=2)
    td = make_state(env, batch)
    cfg = MPPIConfig()
    out = PolicyPriorMPPIPlanner(env, generator=gen())(td)
    assert out[keys.ACTION].shape == (*batch, 2)
    for key in (keys.PLAN, keys.PLAN_MEAN, keys.PLAN_STD, keys.PRIOR_MEAN, keys.PRIOR_STD):
        assert out[key].shape == (*batch, cfg.horizon, 2), key
    assert out[keys.PLAN_COSTS].shape == (*batch, cfg.iterations, cfg.num_samples)
    assert out[keys.PLAN_COST].shape == batch
    assert torch.equal(out[keys.ACTION], out[keys.PLAN][..., 0, :])
    std = out[keys.PLAN_STD]
    assert (std >= cfg.std_min - 1e-7).all() and (std <= cfg.std_max + 1e-7).all()
    # Default MPPI: mu^0 = 0, sigma^0 = sigma_max
    assert torch.equal(out[keys.PRIOR_MEAN], torch.zeros_like(out[keys.PRIOR_MEAN]))
    assert torch.allclose(out[keys.PRIOR_STD], torch.full_like(std, cfg.std_max))
    # the selected plan is an elite of the last iteration: its cost is among them
    last = out[keys.PLAN_COSTS][..., -1, :]
    assert ((last - out[keys.PLAN_COST][..., None]).abs().min(-1).values < 1e-6).all()


def test_batch_rows_are_planned_independently(fast_env):
    """A batched call gives every row a plan at least as good as its prior mean."""
    td = make_state(fast_env, (6,), goal_scale=0.02)
    out = PolicyPriorMPPIPlanner(fast_env, generator=gen())(td.clone())
    zero = fast_env.candidate_costs(td, torch.zeros(6, 1, 8, 2))[:, 0]
    assert (out[keys.PLAN_COST] <= zero + 1e-6).all()


@pytest.mark.parametrize("selection", ["sample", "mean", "best"])
def test_same_seed_same_plan(env, selection):
    td = make_state(env, (2,))
    cfg = MPPIConfig(selection=selection)
    a = PolicyPriorMPPIPlanner(env, config=cfg, generator=gen(3))(td.clone())
    b = PolicyPriorMPPIPlanner(env, config=cfg, generator=gen(3))(td.clone())
    c = PolicyPriorMPPIPlanner(env, config=cfg, generator=gen(4))(td.clone())
    assert torch.equal(a[keys.PLAN], b[keys.PLAN])
    assert torch.equal(a[keys.PLAN_COSTS], b[keys.PLAN_COSTS])
    assert not torch.equal(a[keys.PLAN], c[keys.PLAN])


def test_converges_to_known_optimum(fast_env):
    """With room to move (wide std, many iterations) MPPI reaches the linear env's optimum."""
    td = make_state(fast_env, (2,), goal_scale=0.3)
    start = fast_env.candidate_costs(td, torch.zeros(2, 1, 8, 2))[:, 0]
    cfg = MPPIConfig(iterations=30, num_samples=64, num_elites=8, std_max=0.5, temperature=50.0)
    out = PolicyPriorMPPIPlanner(fast_env, config=cfg, generator=gen())(td)
    best = fast_env.optimal_cost(td)
    assert (best < 1e-8).all()  # M has full column rank: the goal is reachable
    assert (out[keys.PLAN_COST] < 0.01 * start).all()


def test_paper_defaults_improve_on_the_prior_mean(fast_env):
    td = make_state(fast_env, (8,), goal_scale=0.05)
    zero = fast_env.candidate_costs(td, torch.zeros(8, 1, 8, 2))[:, 0]
    out = PolicyPriorMPPIPlanner(fast_env, config=MPPIConfig(selection="best"), generator=gen())(td)
    assert (out[keys.PLAN_COST] < zero).all()
    # iteration costs go down on average
    per_iter = out[keys.PLAN_COSTS].min(-1).values.mean(0)  # (J,)
    assert per_iter[-1] < per_iter[0]


def test_selection_modes(fast_env):
    td = make_state(fast_env, (3,))
    out = PolicyPriorMPPIPlanner(fast_env, config=MPPIConfig(selection="mean"), generator=gen())(
        td.clone()
    )
    assert torch.allclose(out[keys.PLAN], out[keys.PLAN_MEAN].clamp(-1, 1))
    expected = fast_env.candidate_costs(td, out[keys.PLAN][:, None])[:, 0]
    assert torch.allclose(out[keys.PLAN_COST], expected)
    out = PolicyPriorMPPIPlanner(fast_env, config=MPPIConfig(selection="best"), generator=gen())(
        td.clone()
    )
    assert torch.allclose(out[keys.PLAN_COST], out[keys.PLAN_COSTS][:, -1].min(-1).values)


def test_candidates_are_clamped(env):
    planner = PolicyPriorMPPIPlanner(
        env, prior=GaussianPrior(mean=0.99), config=MPPIConfig(std_max=5.0), generator=gen()
    )
    mean = torch.full((2, 8, 2), 0.99)
    cand = planner.sample(mean, torch.full_like(mean, 5.0))
    assert cand.shape == (2, 32, 8, 2)
    assert cand.abs().max() <= 1.0
    assert (cand == 1.0).any() and (cand == -1.0).any()


def test_weights_cannot_overflow_and_skip_bad_costs(env):
    planner = PolicyPriorMPPIPlanner(env, config=MPPIConfig(num_samples=5, num_elites=4))
    cand = torch.randn(2, 5, 8, 2)
    costs = torch.tensor(
        [[1e6, 0.0, math.inf, math.nan, 3e38], [math.inf, math.nan, math.inf, math.inf, math.inf]]
    )
    costs = torch.nan_to_num(costs, nan=math.inf, posinf=math.inf)
    elites, elite_costs, w = planner.elites(cand, costs)
    assert torch.isfinite(w).all()
    assert torch.allclose(w.sum(-1), torch.ones(2))
    assert w[0, 0] > 0.999 and elite_costs[0, 0] == 0.0
    assert torch.equal(elites[0, 0], cand[0, 1])
    # all candidates bad: still a finite, usable distribution
    assert w[1, 0] > 0.999
    mean, std = planner.update(elites, w)
    assert torch.isfinite(mean).all() and torch.isfinite(std).all()


def test_diverging_model_gives_finite_plan():
    """An env whose costs are NaN/inf for most candidates still yields a finite plan."""

    class Bad(FastLinearLatentEnv):
        def candidate_costs(self, state, actions):
            c = super().candidate_costs(state, actions)
            c[..., ::2] = math.nan
            c[..., 1::4] = math.inf
            return c

    env = Bad(latent_dim=4, action_dim=2)
    out = PolicyPriorMPPIPlanner(env, generator=gen())(make_state(env, (2,)))
    assert torch.isfinite(out[keys.PLAN]).all() and torch.isfinite(out[keys.PLAN_COST]).all()


def test_double_precision_env():
    env = FastLinearLatentEnv(latent_dim=3, action_dim=2, dtype=torch.float64)
    td = make_state(env, (2,), dtype=torch.float64)
    out = PolicyPriorMPPIPlanner(env, generator=gen())(td)
    assert out[keys.PLAN].dtype == torch.float64


def test_rejects_bad_arguments(env):
    with pytest.raises(ValueError, match="config"):
        PolicyPriorMPPIPlanner(env, config={"horizon": 8})
    with pytest.raises(ValueError, match="prior"):
        PolicyPriorMPPIPlanner(env, prior=torch.nn.Identity())
    for bad in (
        {"horizon": 0},
        {"num_elites": 0},
        {"temperature": -1.0},
        {"std_min": 0.1, "std_max": 0.05},
        {"selection": "max"},
        {"generic_cost": "mean"},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            MPPIConfig(**bad)
    # values from JSON (--mppi) of the wrong type are named with what was expected
    for bad, expected in (
        ({"temperature": "hot"}, "temperature: expected a number, found 'hot'"),
        ({"keep_prior_samples": 1}, "keep_prior_samples: expected true or false, found 1"),
        ({"num_samples": True}, "num_samples: expected an integer, found True"),
        ({"std_max": None}, "std_max: expected a number, found None"),
    ):
        with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
            MPPIConfig(**bad)
    assert MPPIConfig(temperature=1, std_max=1).temperature == 1  # an integer is a number


def test_prior_with_wrong_shape_is_rejected(env):
    class Wrong(GaussianPrior):
        def forward(self, td, *, horizon, action_dim, dtype, generator=None):
            return super().forward(td, horizon=horizon + 1, action_dim=action_dim, dtype=dtype)

    planner = PolicyPriorMPPIPlanner(env, prior=Wrong())
    with pytest.raises(ValueError, match=r"prior mean: expected shape \(8, 2\)"):
        planner(make_state(env))


def test_env_state_is_not_modified(fast_env):
    td = make_state(fast_env, (2,))
    before = td.clone()
    out = PolicyPriorMPPIPlanner(fast_env, generator=gen())(td)
    for key in (keys.LATENT, keys.GOAL_LATENT):
        assert torch.equal(out[key], before[key])


def test_planner_is_a_rollout_policy(env):
    """torchrl's env.rollout with our planner as the policy (the model env as the real env)."""
    td = make_state(env, (2,), goal_scale=0.02)
    planner = PolicyPriorMPPIPlanner(env, generator=gen())
    traj = env.rollout(3, planner, auto_reset=False, tensordict=td)
    assert traj.batch_size == (2, 3)
    assert traj[keys.PLAN].shape == (2, 3, 8, 2)
    assert torch.isfinite(traj["next", "reward"]).all()


def test_device_follows_env():
    env = FastLinearLatentEnv(latent_dim=2, action_dim=2)
    planner = PolicyPriorMPPIPlanner(env)
    td = TensorDict({keys.LATENT: torch.zeros(2), keys.GOAL_LATENT: torch.ones(2)}, [])
    assert planner(env.reset(td))[keys.ACTION].device == env.device


class _SamplesPrior(GaussianPrior):
    """A prior whose own samples include one given action sequence."""

    def __init__(self, good: torch.Tensor) -> None:
        super().__init__()
        self.good = good  # (*B, H, A)

    def forward(self, td, *, horizon, action_dim, dtype, generator=None):
        from pijepa_trl.planners.prior_base import PriorOutput

        far = torch.full_like(self.good, 0.9)
        samples = torch.stack((far, self.good), dim=-3)  # (*B, 2, H, A)
        # a Gaussian fitted to both samples: its clamped std cannot reach `good`
        return PriorOutput(mean=samples.mean(-3), std=samples.std(-3), samples=samples)


@pytest.mark.parametrize("keep", [False, True])
def test_keep_prior_samples_never_loses_the_best_prior_sample(fast_env, keep):
    """TD-MPC2-style kept prior samples: the plan is at least as good as the best of them."""
    td = make_state(fast_env, (4,), goal_scale=0.02)
    good = torch.zeros(4, 8, 2)
    good_cost = fast_env.candidate_costs(td, good[:, None])[:, 0]
    cfg = MPPIConfig(keep_prior_samples=keep, selection="best", iterations=2)
    out = PolicyPriorMPPIPlanner(fast_env, prior=_SamplesPrior(good), config=cfg, generator=gen())(
        td.clone()
    )
    extra = 2 if keep else 0
    assert out[keys.PLAN_COSTS].shape == (4, 2, cfg.num_samples + extra)
    if keep:
        assert (out[keys.PLAN_COST] <= good_cost + 1e-6).all()
        assert torch.allclose(out[keys.PLAN_COSTS][:, :, 1], good_cost[:, None].expand(4, 2))
    else:  # the paper's Algorithm 1 only samples around the fitted Gaussian
        assert (out[keys.PLAN_COST] > good_cost).any()


def test_prior_distance_is_the_mean_square_to_the_nearest_sample(fast_env):
    planner = PolicyPriorMPPIPlanner(fast_env)
    samples = torch.stack((torch.zeros(8, 2), torch.ones(8, 2)))  # (M=2, H, A)
    candidates = torch.stack((torch.zeros(8, 2), torch.full((8, 2), 0.75), -torch.ones(8, 2)))
    distance = planner.prior_distance(candidates, samples)
    torch.testing.assert_close(distance, torch.tensor([0.0, 0.0625, 1.0]))


def test_a_large_prior_penalty_plans_the_best_prior_sample(fast_env):
    """With the penalty dominating, only the prior's own samples stay competitive: the plan is
    the one of them the model scores lowest (Octo-WM's pick), with its model cost."""
    td = make_state(fast_env, (4,), goal_scale=0.02)
    good = torch.zeros(4, 8, 2)
    prior = _SamplesPrior(good)
    cfg = MPPIConfig(keep_prior_samples=True, selection="best", iterations=2, prior_penalty=1e6)
    out = PolicyPriorMPPIPlanner(fast_env, prior=prior, config=cfg, generator=gen())(td.clone())
    samples = torch.stack((torch.full_like(good, 0.9), good), dim=1)  # the prior's two
    costs = fast_env.candidate_costs(td, samples)  # (4, 2)
    best = costs.argmin(-1)
    torch.testing.assert_close(out[keys.PLAN], samples[torch.arange(4), best])
    torch.testing.assert_close(out[keys.PLAN_COST], costs.min(-1).values)


def test_a_prior_penalty_moves_the_plan_towards_the_prior_samples(fast_env):
    td = make_state(fast_env, (6,), goal_scale=0.5)
    good = torch.zeros(6, 8, 2)
    prior = _SamplesPrior(good)
    samples = torch.stack((torch.full_like(good, 0.9), good), dim=1)
    distances = []
    for weight in (0.0, 10.0):
        cfg = MPPIConfig(keep_prior_samples=True, std_max=1.0, prior_penalty=weight)
        planner = PolicyPriorMPPIPlanner(fast_env, prior=prior, config=cfg, generator=gen())
        distances.append(planner.prior_distance(planner(td.clone())[keys.PLAN][:, None], samples))
    assert distances[1].mean() < distances[0].mean()


def test_a_prior_penalty_needs_prior_samples(fast_env):
    td = make_state(fast_env, (2,))
    planner = PolicyPriorMPPIPlanner(fast_env, config=MPPIConfig(prior_penalty=1.0))
    with pytest.raises(ValueError, match="prior_penalty: expected a prior with samples"):
        planner(td)
    with pytest.raises(ValueError, match="prior_penalty: expected a finite value >= 0"):
        MPPIConfig(prior_penalty=-1.0)


def test_kept_candidates_are_scored_with_the_first_samples(fast_env, monkeypatch):
    """One rollout per iteration: the kept candidates join the first iteration's batch, with
    the same costs (to the bit) as scored alone, and are not scored again."""
    td = make_state(fast_env, (3,), goal_scale=0.02)
    good = torch.rand(3, 8, 2, generator=gen(7)) * 2 - 1
    cfg = MPPIConfig(keep_prior_samples=True, keep_previous_plan=True, iterations=3)
    calls = []
    score = fast_env.candidate_costs

    def counted(state, actions):
        calls.append(actions.shape[-3])
        return score(state, actions)

    monkeypatch.setattr(fast_env, "candidate_costs", counted)
    out = PolicyPriorMPPIPlanner(fast_env, prior=_SamplesPrior(good), config=cfg, generator=gen())(
        _with_previous_plan(td, good)
    )
    kept = 2 + 1  # the prior's two samples and the previous plan
    assert calls == [kept + cfg.num_samples, cfg.num_samples, cfg.num_samples]
    costs = out[keys.PLAN_COSTS]  # (3, J, M + N)
    shifted = torch.cat((good[:, 1:], good[:, -1:]), dim=1)
    alone = score(td, torch.stack((torch.full_like(good, 0.9), good, shifted), dim=1))
    assert torch.equal(costs[:, 0, :kept], alone)
    assert torch.equal(costs[:, 1, :kept], costs[:, 0, :kept])


def _with_previous_plan(td, plan, start=None):
    td = td.clone()
    td.set(keys.PLAN, plan)
    if start is not None:
        td.set(keys.IS_INIT, start[:, None])
    return td


def test_keep_previous_plan_scores_the_shifted_plan_once(fast_env):
    """Closed-loop warm start beside the prior: the previous plan, one step on."""
    td = make_state(fast_env, (4,), goal_scale=0.02)
    previous = torch.rand(4, 8, 2, generator=gen(5)) * 2 - 1
    shifted = torch.cat((previous[:, 1:], previous[:, -1:]), dim=1)
    cfg = MPPIConfig(keep_previous_plan=True, selection="best", iterations=2)
    planner = PolicyPriorMPPIPlanner(fast_env, config=cfg, generator=gen())
    out = planner(_with_previous_plan(td, previous))
    shifted_cost = fast_env.candidate_costs(td, shifted[:, None])[:, 0]
    assert out[keys.PLAN_COSTS].shape == (4, 2, cfg.num_samples + 1)
    assert torch.allclose(out[keys.PLAN_COSTS][:, :, 0], shifted_cost[:, None].expand(4, 2))
    assert (out[keys.PLAN_COST] <= shifted_cost + 1e-6).all()


def test_keep_previous_plan_restarts_episodes_from_the_prior_mean(fast_env):
    td = make_state(fast_env, (2,), goal_scale=0.02)
    previous = torch.full((2, 8, 2), 0.7)
    cfg = MPPIConfig(keep_previous_plan=True, iterations=1)
    planner = PolicyPriorMPPIPlanner(fast_env, config=cfg, generator=gen())
    out = planner(_with_previous_plan(td, previous, start=torch.tensor([True, False])))
    zero_cost = fast_env.candidate_costs(td, torch.zeros(2, 1, 8, 2))[:, 0]  # the prior mean
    shifted_cost = fast_env.candidate_costs(td, previous[:, None])[:, 0]  # constant: shift = itself
    kept = out[keys.PLAN_COSTS][:, 0, 0]
    assert torch.allclose(kept, torch.stack((zero_cost[0], shifted_cost[1])))


def test_keep_previous_plan_without_a_plan_keeps_the_prior_mean(fast_env):
    """The first step (no plan in the input): the prior mean is the kept candidate."""
    td = make_state(fast_env, (3,), goal_scale=0.02)
    cfg = MPPIConfig(keep_previous_plan=True, iterations=2)
    out = PolicyPriorMPPIPlanner(fast_env, config=cfg, generator=gen(2))(td.clone())
    zero_cost = fast_env.candidate_costs(td, torch.zeros(3, 1, 8, 2))[:, 0]
    assert out[keys.PLAN_COSTS].shape == (3, 2, cfg.num_samples + 1)
    assert torch.allclose(out[keys.PLAN_COSTS][:, :, 0], zero_cost[:, None].expand(3, 2))


def test_keep_previous_plan_rejects_a_plan_of_another_shape(fast_env):
    td = _with_previous_plan(make_state(fast_env, (2,)), torch.zeros(2, 5, 2))
    planner = PolicyPriorMPPIPlanner(fast_env, config=MPPIConfig(keep_previous_plan=True))
    with pytest.raises(
        ValueError, match=r"expected the previous plan .* \(2, 8, 2\).*found \(2, 5, 2\)"
    ):
        planner(td)


def test_heading_on_circle_keeps_candidates_on_the_unit_circle():
    from pijepa_trl.normalization import BoundsNormalizer
    from pijepa_trl.planners.testing import FastLinearLatentEnv

    env = FastLinearLatentEnv(latent_dim=4, action_dim=4)
    norm = BoundsNormalizer(
        low=torch.tensor([0.0, -0.03, -0.25, 0.96]), high=torch.tensor([0.27, 0.03, 0.25, 1.0])
    )
    cfg = MPPIConfig(heading_on_circle=True, std_max=0.5, std_min=0.5)
    planner = PolicyPriorMPPIPlanner(env, config=cfg, generator=gen(), normalizer=norm)
    cand = planner.sample(torch.zeros(3, 8, 4), torch.full((3, 8, 4), 0.5))
    metric = norm.unnormalize(cand)
    radius = metric[..., 2].square() + metric[..., 3].square()
    # on the circle, except where the bounds clip sin beyond their range
    inside = (cand[..., 2].abs() < 1) & (cand[..., 3].abs() < 1)
    assert torch.allclose(radius[inside], torch.ones_like(radius[inside]), atol=1e-4)
    with pytest.raises(ValueError, match="normaliser"):
        PolicyPriorMPPIPlanner(env, config=cfg)


class _FarPrior(GaussianPrior):
    """A confident prior far from the optimum: mean 0.9, std 0 (clamped to std_min)."""

    def forward(self, td, *, horizon, action_dim, dtype, generator=None):
        from pijepa_trl.planners.prior_base import PriorOutput

        mean = torch.full((*td.batch_size, horizon, action_dim), 0.9, dtype=dtype)
        return PriorOutput(mean=mean, std=torch.zeros_like(mean))


def test_exploring_gaussian_finds_what_a_confident_prior_misses(fast_env):
    """E of the N candidates start from Default MPPI's zero-mean Gaussian: where the prior sits
    far from the optimum (near zero actions here) they compete for the elites and win."""
    td = make_state(fast_env, (6,), goal_scale=0.02)
    zero = fast_env.candidate_costs(td, torch.zeros(6, 1, 8, 2))[:, 0]
    plans = {}
    for explore in (0, 16):
        cfg = MPPIConfig(explore_fraction=explore / 32, selection="best", std_max=0.2)
        assert cfg.explore_samples == explore
        planner = PolicyPriorMPPIPlanner(fast_env, prior=_FarPrior(), config=cfg, generator=gen())
        plans[explore] = planner(td.clone())
    stuck, explored = plans[0][keys.PLAN_COST], plans[16][keys.PLAN_COST]
    assert (stuck > 4 * zero).all()  # the prior's Gaussian never leaves 0.9
    assert (explored < stuck).all() and (explored < 2 * zero).all()
    # the same number of candidates per iteration: E of the N, not beside them
    assert plans[16][keys.PLAN_COSTS].shape == plans[0][keys.PLAN_COSTS].shape == (6, 4, 32)
    # without a gate every row explores; without exploring there is no such diagnostic
    assert plans[16][keys.PLAN_EXPLORED].tolist() == [True] * 6
    assert keys.PLAN_EXPLORED not in plans[0].keys(include_nested=True)


@pytest.mark.parametrize("update", ["own", "fixed"])
def test_exploring_gaussian_refines_on_its_own_elites_or_stays(fast_env, update):
    """ "own": the exploring candidates (the last E) close in on their own elites, whatever the
    prior's Gaussian does; "fixed": they are drawn from the same zero-mean Gaussian every
    iteration."""
    td = make_state(fast_env, (32,), goal_scale=0.3)
    cfg = MPPIConfig(explore_fraction=0.25, explore_update=update, std_max=0.5, iterations=6)
    planner = PolicyPriorMPPIPlanner(fast_env, prior=_FarPrior(), config=cfg, generator=gen())
    explored = planner(td)[keys.PLAN_COSTS][..., -8:].mean((0, 2))  # (J,) mean cost
    if update == "own":
        assert explored[-1] < 0.5 * explored[0]
    else:
        assert 0.7 < explored[-1] / explored[0] < 1.3


class _SampledFarPrior(_FarPrior):
    """_FarPrior with 4 samples per row around its mean: the first half of the rows agree
    (spread 0), the others disagree (spread 0.5 in every entry)."""

    def forward(self, td, *, horizon, action_dim, dtype, generator=None):
        from pijepa_trl.planners.prior_base import PriorOutput

        out = super().forward(td, horizon=horizon, action_dim=action_dim, dtype=dtype)
        rows = td.batch_size[0]
        offsets = torch.tensor([-0.5, 0.5, -0.5, 0.5], dtype=dtype)[:, None, None]  # (4, 1, 1)
        unsure = (torch.arange(rows) >= rows // 2).to(dtype)[:, None, None, None]
        samples = out.mean[:, None] + unsure * offsets  # (B, 4, H, A)
        return PriorOutput(mean=out.mean, std=out.std, samples=samples)


def test_exploring_only_where_the_prior_samples_disagree(fast_env):
    """With a gate on the samples' spread, the rows whose samples agree plan as without
    exploring (all N around the prior) and the others explore as without a gate."""
    td = make_state(fast_env, (6,), goal_scale=0.02)
    zero = fast_env.candidate_costs(td, torch.zeros(6, 1, 8, 2))[:, 0]
    base = dict(selection="best", std_max=0.2, explore_fraction=0.5)
    planner = PolicyPriorMPPIPlanner(
        fast_env,
        prior=_SampledFarPrior(),
        config=MPPIConfig(**base, explore_min_sample_std=0.25),
        generator=gen(),
    )
    out = planner(td.clone())
    assert torch.equal(planner.exploring_rows(planner.init_distribution(td)), torch.arange(6) >= 3)
    assert torch.equal(out[keys.PLAN_EXPLORED], torch.arange(6) >= 3)  # the diagnostic says so
    cost, costs = out[keys.PLAN_COST], out[keys.PLAN_COSTS]  # (6,), (6, J, 32)
    assert (cost[:3] > 4 * zero[:3]).all()  # sure rows: stuck at the prior, as without exploring
    assert (cost[3:] < 2 * zero[3:]).all()  # unsure rows: the exploring candidates found it
    # the sure rows' last E candidates came from the prior's Gaussian: as costly as its others
    sure = costs[:3]
    assert (sure[..., 16:].amin(-1) > 4 * zero[:3, None]).all()
    assert costs.shape == (6, 4, 32)
    # the unsure rows' samples are clamped to [-1, 1] (0.4 and 1.0: spread 0.3): a gate above
    # it lets no row explore; a gate of 0 lets every row explore (no mask at all)
    for gate in (0.31, 0.0):
        cfg = MPPIConfig(**base, explore_min_sample_std=gate)
        plan = PolicyPriorMPPIPlanner(
            fast_env, prior=_SampledFarPrior(), config=cfg, generator=gen()
        )
        rows = plan.exploring_rows(plan.init_distribution(td))
        assert rows is None if gate == 0 else not rows.any()


def test_exploring_gate_needs_prior_samples(fast_env):
    td = make_state(fast_env, (2,))
    cfg = MPPIConfig(explore_fraction=0.5, explore_min_sample_std=0.1)
    with pytest.raises(ValueError, match="at least 2 samples per row"):
        PolicyPriorMPPIPlanner(fast_env, prior=_FarPrior(), config=cfg, generator=gen())(td)
    # without exploring the gate is never consulted
    cfg = MPPIConfig(explore_min_sample_std=0.1)
    PolicyPriorMPPIPlanner(fast_env, prior=_FarPrior(), config=cfg, generator=gen())(td)
    for bad in (-0.1, float("inf"), float("nan"), "0.1"):
        with pytest.raises(ValueError, match="explore_min_sample_std"):
            MPPIConfig(explore_min_sample_std=bad)


def test_exploring_gaussian_is_seeded_and_checked(fast_env):
    td = make_state(fast_env, (2,))
    cfg = MPPIConfig(explore_fraction=0.125)
    a = PolicyPriorMPPIPlanner(fast_env, config=cfg, generator=gen(3))(td.clone())
    b = PolicyPriorMPPIPlanner(fast_env, config=cfg, generator=gen(3))(td.clone())
    assert torch.equal(a[keys.PLAN], b[keys.PLAN])
    for bad in ({"explore_fraction": 1.0}, {"explore_fraction": -0.1}, {"explore_update": "x"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            MPPIConfig(**bad)
    with pytest.raises(ValueError, match="explore_noise_beta"):
        MPPIConfig(explore_noise_beta=-1.0)
