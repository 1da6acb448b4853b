import json

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pijepa_trl.normalization import BoundsNormalizer


def test_fit_uses_1st_and_99th_percentiles_per_dimension():
    x = torch.stack([torch.arange(101.0), 10 * torch.arange(101.0)], dim=1)  # (N, 2)
    n = BoundsNormalizer.fit(x)
    torch.testing.assert_close(n.low, torch.tensor([1.0, 10.0]))
    torch.testing.assert_close(n.high, torch.tensor([99.0, 990.0]))


def test_per_step_bounds():
    g = torch.Generator().manual_seed(0)
    x = (
        torch.randn(500, 8, 4, generator=g) * torch.arange(1, 9.0)[None, :, None]
    )  # spread grows per step
    n = BoundsNormalizer.fit(x, per_step=True)
    assert n.low.shape == (8, 4)
    assert (n.high[-1] > n.high[0]).all()
    with pytest.raises(ValueError, match="trailing"):
        n.normalize(torch.zeros(3, 4))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.booleans())
def test_normalize_unnormalize_round_trip_inside_bounds(seed, per_step):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(200, 8, 4, generator=g, dtype=torch.float64) * 3 + 1
    n = BoundsNormalizer.fit(x, per_step=per_step)
    inside = torch.maximum(torch.minimum(x, n.high.double()), n.low.double())
    res = n.normalize(inside)
    assert res.values.abs().max() <= 1
    torch.testing.assert_close(n.unnormalize(res.values), inside, atol=1e-5, rtol=1e-5)


def test_clipped_fraction_is_reported():
    n = BoundsNormalizer(low=torch.tensor([0.0]), high=torch.tensor([1.0]))
    res = n.normalize(torch.tensor([[-1.0], [0.5], [2.0], [1.0]]))
    assert res.clipped_fraction == pytest.approx(0.5)
    assert res.values.squeeze(1).tolist() == [-1.0, 0.0, 1.0, 1.0]


def test_constant_dimension_maps_to_zero():
    x = torch.tensor([[1.0, 0.0], [1.0, 1.0], [1.0, 2.0]])
    n = BoundsNormalizer.fit(x, percentiles=(0, 100))
    res = n.normalize(x)
    assert res.values[:, 0].abs().max() == 0
    assert torch.isfinite(n.unnormalize(res.values)).all()


def test_save_load_round_trip(tmp_path):
    g = torch.Generator().manual_seed(3)
    n = BoundsNormalizer.fit(
        torch.randn(100, 8, 4, generator=g), per_step=True, action_space="start"
    )
    path = tmp_path / "ckpt" / "policy_actions.json"
    n.save(path)
    m = BoundsNormalizer.load(path)
    torch.testing.assert_close(m.low, n.low)
    torch.testing.assert_close(m.high, n.high)
    assert m.per_step and m.action_space == "start" and m.split == "train" and m.n_samples == 100
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".tmp")]


def test_stats_from_another_split_are_refused():
    with pytest.raises(ValueError, match="train split"):
        BoundsNormalizer.fit(torch.zeros(10, 4), split="val")


def test_bad_files_and_values(tmp_path):
    with pytest.raises(FileNotFoundError):
        BoundsNormalizer.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a valid"):
        BoundsNormalizer.load(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="format"):
        BoundsNormalizer.load(tmp_path / "other.json")
    n = BoundsNormalizer(low=torch.zeros(4), high=torch.ones(4))
    with pytest.raises(ValueError, match="NaN"):
        n.normalize(torch.full((2, 4), float("nan")))
    with pytest.raises(ValueError, match="high < low"):
        BoundsNormalizer(low=torch.ones(2), high=torch.zeros(2))
