from __future__ import annotations

import numpy as np
import pytest
import torch

from pijepa_trl.data.windows import (
    WindowSampler,
    eval_windows,
    fit_action_normalizer,
    sample_instructions,
    window_actions,
    window_frames,
    window_placeholders,
    window_poses,
)
from pijepa_trl.geometry import actions_to_poses, relative_poses
from tests.data.datahelpers import build_store


@pytest.fixture
def store(tmp_path):
    return build_store(
        tmp_path,
        [12, 5, 20, 9, 3],
        tails=[0, 0, 6, 2, 0],
        splits=["train", "train", "train", "val", "train"],
    )


@pytest.mark.parametrize("image_frames", ["all", "context"])
@pytest.mark.parametrize("context,horizon", [(1, 0), (1, 4), (3, 2), (2, 8)])
def test_windows_stay_inside_episodes_and_avoid_placeholders(store, image_frames, context, horizon):
    try:
        sampler = WindowSampler(
            store, split="train", context=context, horizon=horizon, image_frames=image_frames
        )
    except ValueError:
        pytest.skip("no window of that size")
    windows = sampler.valid_windows()
    length = context + horizon
    need = length if image_frames == "all" else context
    lengths = store.lengths()
    # Exhaustive reference: every (episode, start) checked by hand.
    expected = []
    for ep in store.indices("train"):
        ph = np.asarray(store.placeholder(ep))
        for s in range(lengths[ep] - length + 1):
            if not ph[s : s + need].any():
                expected.append([ep, s])
    assert windows.tolist() == expected
    batch = sampler.sample(64, generator=torch.Generator().manual_seed(1))
    assert batch.shape == (64, 2) and batch.dtype == torch.long
    assert (batch[:, 1] + length <= torch.as_tensor(lengths)[batch[:, 0]]).all()
    assert not window_placeholders(store, batch, need).any()
    assert set(batch[:, 0].tolist()) <= set(store.indices("train"))


def test_placeholder_tail_excluded_only_where_images_are_needed(store):
    # Episode 2: 20 frames, the last 6 placeholders.
    full = WindowSampler(
        store, split="train", context=2, horizon=4, image_frames="all"
    ).valid_windows()
    ctx = WindowSampler(
        store, split="train", context=2, horizon=4, image_frames="context"
    ).valid_windows()
    assert full[full[:, 0] == 2, 1].max() == 20 - 6 - 6
    assert ctx[ctx[:, 0] == 2, 1].max() == 20 - 6 - 2
    assert window_placeholders(store, torch.tensor([[2, 14]]), 6).any()


def test_sampling_is_seeded(store):
    a = WindowSampler(
        store, split="train", context=2, horizon=3, generator=torch.Generator().manual_seed(7)
    )
    b = WindowSampler(
        store, split="train", context=2, horizon=3, generator=torch.Generator().manual_seed(7)
    )
    assert torch.equal(a.sample(32), b.sample(32))
    assert not torch.equal(a.sample(32), a.sample(32))


def test_sampling_is_uniform_over_windows(store):
    sampler = WindowSampler(store, split="train", context=1, horizon=2)
    batch = sampler.sample(20000, generator=torch.Generator().manual_seed(0))
    per_ep = torch.bincount(batch[:, 0], minlength=len(store)).double() / len(batch)
    counts = torch.bincount(sampler.valid_windows()[:, 0], minlength=len(store)).double()
    assert torch.allclose(per_ep, counts / counts.sum(), atol=0.02)


def test_no_window_raises(store):
    with pytest.raises(ValueError, match="no valid window"):
        WindowSampler(store, split="train", context=10, horizon=30)
    with pytest.raises(ValueError, match="image_frames"):
        WindowSampler(store, split="train", context=1, horizon=1, image_frames="goal")


def test_eval_windows_deterministic_uniform_across_episodes(tmp_path):
    store = build_store(tmp_path, [40, 12, 100, 15], tails=[0, 0, 0, 6])
    a = eval_windows(store, split="train", context=2, horizon=8, count=9, seed=3)
    b = eval_windows(store, split="train", context=2, horizon=8, count=9, seed=3)
    c = eval_windows(store, split="train", context=2, horizon=8, count=9, seed=4)
    assert torch.equal(a, b) and not torch.equal(a, c)
    # Episode 3 (15 frames, 6 placeholders) has no 10-frame window without a placeholder.
    counts = torch.bincount(a[:, 0], minlength=4).tolist()
    assert counts[3] == 0 and sorted(counts[:3]) == [3, 3, 3]
    assert len(set(map(tuple, a.tolist()))) == len(a)  # distinct
    # More than available: every distinct window once; episode 1 has 12 - 10 + 1 = 3.
    many = eval_windows(store, split="train", context=2, horizon=8, count=10_000, seed=0)
    assert len(many) == 31 + 3 + 91
    assert not window_placeholders(store, many, 10).any()


def test_window_poses_and_actions_roundtrip(store):
    windows = torch.tensor([[0, 3], [2, 0], [3, 1]])
    poses = window_poses(store, windows, 6)
    assert poses.shape == (3, 6, 3) and poses.dtype == torch.float64
    assert torch.equal(poses[1], torch.from_numpy(np.array(store.pose(2)[:6])))
    for frame in ("local", "start"):
        act = window_actions(store, windows, 6, frame)
        assert act.shape == (3, 5, 4)
        rebuilt = actions_to_poses(act, frame)
        assert torch.allclose(rebuilt, relative_poses(poses, poses[:, 0]), atol=1e-9)
    shifted = window_poses(store, windows, 2, offset=4)
    assert torch.equal(shifted, poses[:, 4:6])
    assert window_frames(store, windows, 6).shape == (3, 6, 4, 4, 3)
    with pytest.raises(IndexError, match="outside episode"):
        window_poses(store, torch.tensor([[1, 2]]), 6)
    with pytest.raises(ValueError, match=r"\(B, 2\)"):
        window_poses(store, torch.tensor([1, 2]), 6)


@pytest.mark.parametrize("frame", ["local", "start"])
def test_fit_action_normalizer_train_only(store, frame):
    norm = fit_action_normalizer(store, frame=frame, horizon=4)
    assert norm.low.shape == (4,) and norm.action_space == frame and norm.split == "train"
    # Train windows only: compare with a manual fit.
    from pijepa_trl.data.windows import valid_windows
    from pijepa_trl.normalization import BoundsNormalizer

    w = valid_windows(store, split="train", context=1, horizon=4, image_frames="none")
    ref = BoundsNormalizer.fit(window_actions(store, w, 5, frame).float().reshape(-1, 4))
    assert torch.allclose(norm.low, ref.low) and torch.allclose(norm.high, ref.high)
    per = fit_action_normalizer(store, frame=frame, horizon=4, per_step=True)
    assert per.low.shape == (4, 4)
    with pytest.raises(ValueError, match="train split only"):
        fit_action_normalizer(store, frame=frame, split="val")
    with pytest.raises(ValueError, match="needs a horizon"):
        fit_action_normalizer(store, frame=frame, per_step=True)


def test_sample_instructions_draws_alternatives(store):
    gen = torch.Generator().manual_seed(0)
    drawn = sample_instructions(store, [0] * 50, gen)
    assert set(drawn) == {"instr 0 a", "instr 0 b"}
