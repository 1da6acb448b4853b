"""The embedded encoder serves planning: latent distance grows with pose distance on NavWorld."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pijepa_trl.encoders import load_encoder
from pijepa_trl.encoders.pose_metric import (
    PoseMetricConfig,
    random_pose_spearman,
    spearman,
    trajectory_pair_spearman,
)

navworld = pytest.importorskip("pijepa_trl.navworld")


@pytest.fixture(scope="module")
def navworld_store(tmp_path_factory):
    out = tmp_path_factory.mktemp("navworld")
    navworld.generate_dataset(
        out, episodes=24, seed=0, workers=1, progress=False, groups_per_world=1
    )
    return out


class NoiseEncoder:
    """Latents unrelated to the image: the metric must not find a correlation."""

    def __init__(self):
        self.gen = torch.Generator().manual_seed(0)

    def encode(self, px):
        return torch.randn(*px.shape[:-3], 16, 8, generator=self.gen)


def test_spearman():
    x = np.arange(50.0)
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    assert abs(spearman(x, np.random.default_rng(0).permutation(x))) < 0.3


def test_navworld_encoder_latent_distance_tracks_pose_distance(navworld_store):
    result = trajectory_pair_spearman(load_encoder("navworld"), navworld_store)
    print(f"trajectory-pair Spearman (navworld encoder): {result}")
    assert result["pairs"] > 500
    assert result["spearman"] >= 0.6
    noise = trajectory_pair_spearman(NoiseEncoder(), navworld_store)
    assert abs(noise["spearman"]) < 0.15


def test_random_pose_pairs_are_valid():
    world = navworld.make_world(0)
    cfg = PoseMetricConfig(worlds=1, pairs_per_world=20)
    from pijepa_trl.encoders.pose_metric import sample_pose_pairs

    pairs = sample_pose_pairs(world, 20, cfg, np.random.default_rng(0))
    assert pairs.shape == (20, 2, 3)
    assert np.all(np.linalg.norm(pairs[:, 1, :2] - pairs[:, 0, :2], axis=-1) < 2.0)
    assert np.all(np.abs(pairs[:, 1, 2] - pairs[:, 0, 2]) <= np.pi / 2)
    result = random_pose_spearman(load_encoder("navworld"), cfg)
    assert result["pairs"] == 20 and -1 <= result["spearman"] <= 1
