import math

import pytest
import torch

from pijepa_trl.geometry import actions_to_poses
from pijepa_trl.metrics import ERROR_KEYS, aggregate, bootstrap_interval, trajectory_errors


def straight(h=8, step=0.25, lateral=0.0):
    k = torch.arange(1, h + 1, dtype=torch.float64)
    return torch.stack(
        [k * step, torch.full_like(k, lateral), torch.zeros_like(k)], dim=-1
    )  # (H, 3)


def test_zero_on_identical_trajectories():
    g = torch.Generator().manual_seed(0)
    poses = torch.randn(5, 8, 3, generator=g, dtype=torch.float64)
    errs = trajectory_errors(poses, poses)
    assert list(errs) == list(ERROR_KEYS)
    for v in errs.values():
        assert v.shape == (5,) and v.abs().max() == 0


def test_line_shifted_one_metre_sideways():
    e = trajectory_errors(straight(lateral=1.0), straight())
    assert e["ate_xy_rmse"].item() == pytest.approx(1.0)
    assert e["ate_xy_mean"].item() == pytest.approx(1.0)
    assert e["ate_xy_final"].item() == pytest.approx(1.0)
    assert e["ate_hdg_rmse"].item() == 0
    # Only the first relative motion differs (it jumps 1 m sideways), by 1 m.
    assert e["rpe_xy_mean"].item() == pytest.approx(1 / 8)
    assert e["rpe_xy_rmse"].item() == pytest.approx(math.sqrt(1 / 8))
    assert e["rpe_hdg_mean"].item() == 0


def test_arc_against_a_line():
    # Arc: 0.25 m forward per step, turning 10 deg per step; line: straight ahead.
    h, dpsi = 8, math.radians(10)
    arc_actions = torch.tensor(
        [[0.25, 0.0, math.sin(dpsi), math.cos(dpsi)]] * h, dtype=torch.float64
    )
    arc = actions_to_poses(arc_actions, "local")[1:]
    line = straight(h)
    e = trajectory_errors(arc, line)
    ate_xy = torch.linalg.vector_norm(arc[:, :2] - line[:, :2], dim=-1)
    assert e["ate_xy_final"].item() == pytest.approx(ate_xy[-1].item())
    assert e["ate_xy_rmse"].item() == pytest.approx(ate_xy.pow(2).mean().sqrt().item())
    # Heading error grows 10 deg per step: 10, 20, ..., 80.
    hdg = torch.arange(1, h + 1, dtype=torch.float64) * 10
    assert e["ate_hdg_final"].item() == pytest.approx(80.0)
    assert e["ate_hdg_mean"].item() == pytest.approx(hdg.mean().item())
    assert e["ate_hdg_rmse"].item() == pytest.approx(hdg.pow(2).mean().sqrt().item())
    # Each relative motion turns 10 deg too much; the translations are equal in the
    # previous pose's frame (0.25 m forward) for both.
    assert e["rpe_hdg_mean"].item() == pytest.approx(10.0)
    assert e["rpe_xy_mean"].item() == pytest.approx(0.0, abs=1e-12)


def test_heading_errors_across_pi():
    gt = torch.tensor([[0.0, 0.0, math.radians(179)]], dtype=torch.float64)
    pred = torch.tensor([[0.0, 0.0, math.radians(-179)]], dtype=torch.float64)
    assert trajectory_errors(pred, gt)["ate_hdg_final"].item() == pytest.approx(2.0)


@pytest.mark.parametrize("shape", [(6,), (2, 3), (3, 1, 2)])
def test_independent_of_batch_layout(shape):
    g = torch.Generator().manual_seed(2)
    pred = torch.randn(6, 8, 3, generator=g, dtype=torch.float64)
    gt = torch.randn(6, 8, 3, generator=g, dtype=torch.float64)
    flat = trajectory_errors(pred, gt)
    shaped = trajectory_errors(pred.reshape(*shape, 8, 3), gt.reshape(*shape, 8, 3))
    for k in ERROR_KEYS:
        assert shaped[k].shape == shape
        torch.testing.assert_close(shaped[k].reshape(-1), flat[k])


def test_aggregate_interval_contains_the_mean_and_is_seeded():
    g = torch.Generator().manual_seed(0)
    errs = {"ate_xy_rmse": torch.rand(200, generator=g)}
    a = aggregate(errs, generator=torch.Generator().manual_seed(1))["ate_xy_rmse"]
    b = aggregate(errs, generator=torch.Generator().manual_seed(1))["ate_xy_rmse"]
    assert a == b
    assert a["low"] < a["mean"] < a["high"] and a["n"] == 200
    # The 95% interval of a mean of U(0,1) over 200 samples is about +-0.04.
    assert 0.02 < a["high"] - a["low"] < 0.12


def test_bad_input():
    with pytest.raises(ValueError, match="one shape"):
        trajectory_errors(torch.zeros(8, 3), torch.zeros(7, 3))
    with pytest.raises(ValueError, match="last dimension 3"):
        trajectory_errors(torch.zeros(8, 4), torch.zeros(8, 4))
    with pytest.raises(ValueError, match="NaN"):
        trajectory_errors(torch.full((8, 3), float("nan")), torch.zeros(8, 3))
    with pytest.raises(ValueError, match="at least one"):
        bootstrap_interval(torch.zeros(0))
