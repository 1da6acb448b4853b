from __future__ import annotations

import pytest
import torch

from pijepa_trl.data.mixture import MixtureSampler
from pijepa_trl.data.windows import WindowSampler, window_frames
from tests.data.datahelpers import build_store


@pytest.mark.parametrize("batch_size", [0, 1, 7, 500])
def test_mixture_across_stores(tmp_path, batch_size):
    a = build_store(tmp_path / "a", [10, 12], seed=0)
    b = build_store(tmp_path / "b", [30], seed=1, image=6)
    c = build_store(tmp_path / "c", [9], seed=2)
    samplers = [WindowSampler(s, split="train", context=2, horizon=3) for s in (a, b, c)]
    mix = MixtureSampler(
        list(zip(samplers, [2.0, 1.0, 0.0])), generator=torch.Generator().manual_seed(3)
    )
    out = mix.sample(batch_size)
    assert out.shape == (batch_size, 3) and out.dtype == torch.long
    assert not (out[:, 0] == 2).any()  # zero weight: never drawn
    for k, sampler in enumerate(samplers):
        rows = out[out[:, 0] == k, 1:]
        valid = {tuple(w) for w in sampler.valid_windows().tolist()}
        assert {tuple(w) for w in rows.tolist()} <= valid
        if len(rows):  # every component reads from its own store
            assert (
                window_frames(sampler.store, rows, 5).shape[2:] == sampler.store.pixels(0).shape[1:]
            )
    if batch_size == 500:
        assert abs((out[:, 0] == 0).double().mean().item() - 2 / 3) < 0.07


def test_mixture_validation(tmp_path):
    s = WindowSampler(build_store(tmp_path, [5]), split="train", context=1, horizon=1)
    with pytest.raises(ValueError, match="at least one"):
        MixtureSampler([])
    with pytest.raises(ValueError, match="weight >= 0"):
        MixtureSampler([(s, -1.0)])
    with pytest.raises(ValueError, match=r"\(sampler, weight\) pair"):
        MixtureSampler([(s,)])


def test_window_frames_mixed_sizes_raise(tmp_path):
    import numpy as np

    from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode

    for k, size in enumerate([4, 6]):
        write_episode(
            tmp_path, Episode(f"e{k}", np.zeros((5, size, size, 3), np.uint8), np.zeros((5, 3)))
        )
    with pytest.raises(ValueError, match="resize on import"):
        window_frames(EpisodeStore(tmp_path), torch.tensor([[0, 0], [1, 0]]), 3)
