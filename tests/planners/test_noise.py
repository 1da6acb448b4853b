"""Coloured sampling noise (iCEM) for MPPI: unit variance, correlation along the horizon, seeds."""

from __future__ import annotations

import pytest
import torch

from pijepa_trl import keys
from pijepa_trl.planners import MPPIConfig, PolicyPriorMPPIPlanner
from pijepa_trl.planners.noise import coloured_noise
from tests.planners.conftest import make_state


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def lag_correlation(x: torch.Tensor, lag: int) -> float:
    """Mean correlation of steps ``lag`` apart of unit-variance noise (E, H, A)."""
    return float((x[:, lag:] * x[:, :-lag]).mean())


@pytest.mark.parametrize("horizon", [1, 2, 5, 8])
@pytest.mark.parametrize("beta", [0.5, 1.0, 2.0, 3.0])
def test_every_step_has_unit_variance_and_zero_mean(horizon, beta):
    x = coloured_noise((40000, horizon, 3), beta, generator=gen())
    assert x.shape == (40000, horizon, 3) and x.dtype == torch.float32
    assert torch.allclose(x.var(0), torch.ones(horizon, 3), atol=0.05)
    assert x.mean(0).abs().max() < 0.05


def test_neighbouring_steps_correlate_more_as_beta_grows():
    lag1 = [
        lag_correlation(coloured_noise((40000, 8, 2), b, generator=gen(1)), 1)
        for b in (0.0, 1.0, 2.0, 3.0)
    ]
    assert abs(lag1[0]) < 0.03  # white: independent steps
    assert lag1[1] > 0.3 and lag1 == sorted(lag1)
    assert lag1[2] > 0.7


def test_action_dimensions_and_rows_are_independent():
    x = coloured_noise((40000, 8, 2), 2.0, generator=gen(2))
    assert abs(float((x[..., 0] * x[..., 1]).mean())) < 0.03
    assert abs(float((x[1:] * x[:-1]).mean())) < 0.03


def test_white_noise_is_the_plain_draw_and_seeds_repeat():
    assert torch.equal(
        coloured_noise((4, 8, 2), 0.0, generator=gen(3)), torch.randn(4, 8, 2, generator=gen(3))
    )
    a = coloured_noise((4, 8, 2), 2.0, generator=gen(3))
    assert torch.equal(a, coloured_noise((4, 8, 2), 2.0, generator=gen(3)))
    assert not torch.equal(a, coloured_noise((4, 8, 2), 2.0, generator=gen(4)))
    assert (
        coloured_noise((2, 3, 8, 2), 1.0, generator=gen(), dtype=torch.float64).dtype
        == torch.float64
    )


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="beta: expected a finite value >= 0"):
        coloured_noise((4, 8, 2), -1.0)
    with pytest.raises(ValueError, match="beta: expected a finite value >= 0"):
        coloured_noise((4, 8, 2), float("nan"))
    with pytest.raises(ValueError, match="beta: expected a finite value >= 0"):
        coloured_noise((4, 8, 2), float("inf"))
    with pytest.raises(ValueError, match=r"shape: expected \(..., H, A\)"):
        coloured_noise((8,), 1.0)
    with pytest.raises(ValueError, match="noise_beta: expected a finite value >= 0"):
        MPPIConfig(noise_beta=-0.5)
    with pytest.raises(ValueError, match="noise_beta"):
        MPPIConfig(noise_beta=float("inf"))


def test_planner_samples_smooth_candidates(fast_env):
    """With noise_beta = 2 the candidates around the prior mean vary slowly along the plan."""

    def first_iteration_steps(beta: float) -> float:
        planner = PolicyPriorMPPIPlanner(
            fast_env, config=MPPIConfig(noise_beta=beta, std_max=0.1), generator=gen(5)
        )
        mean = torch.zeros(2, 8, 2)
        candidates = planner.sample(mean, torch.full_like(mean, 0.1))  # (2, N, 8, 2)
        return float((candidates[..., 1:, :] - candidates[..., :-1, :]).abs().mean())

    assert first_iteration_steps(2.0) < 0.6 * first_iteration_steps(0.0)


def test_planner_with_coloured_noise_is_deterministic_and_improves(fast_env):
    td = make_state(fast_env, (4,), goal_scale=0.05)
    cfg = MPPIConfig(noise_beta=2.0, selection="best")
    a = PolicyPriorMPPIPlanner(fast_env, config=cfg, generator=gen(6))(td.clone())
    b = PolicyPriorMPPIPlanner(fast_env, config=cfg, generator=gen(6))(td.clone())
    assert torch.equal(a[keys.PLAN], b[keys.PLAN])
    zero = fast_env.candidate_costs(td, torch.zeros(4, 1, 8, 2))[:, 0]
    assert (a[keys.PLAN_COST] < zero).all()
