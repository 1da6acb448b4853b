import math

import numpy as np
import pytest

from pijepa_trl.geometry import poses_to_actions
from pijepa_trl.navworld import (
    BEHAVIOURS,
    ExpertConfig,
    feasible_segments,
    follows_instruction,
    make_world,
)
from pijepa_trl.navworld.expert import prefix_poses, sample_start
from pijepa_trl.navworld.robot import wrap


@pytest.fixture(scope="module")
def segments():
    """Expert segments from a few starts in a few worlds: [(world, {behaviour: Segment})]."""
    cfg = ExpertConfig()
    out = []
    for seed in range(4):
        w = make_world(seed)
        rng = np.random.default_rng(seed)
        for _ in range(6):
            start = sample_start(w, rng, config=cfg)
            out.append((w, feasible_segments(w, start, rng=rng, config=cfg)))
    return out


def _all(segments, behaviour):
    return [(w, s[behaviour]) for w, s in segments if behaviour in s]


def test_every_behaviour_occurs(segments):
    seen = {b for _, s in segments for b in s}
    assert seen == set(BEHAVIOURS)


def test_segments_do_what_they_say(segments):
    for w, segs in segments:
        for b, seg in segs.items():
            assert seg.poses.shape == (ExpertConfig().segment_steps + 1, 3)
            meta = {"behaviour": b, "landmark": seg.landmark.to_dict() if seg.landmark else None}
            assert follows_instruction(meta, seg.poses[0], seg.poses[1:], w)
            dpsi = float(np.sum(wrap(np.diff(seg.poses[:, 2]))))
            if b == "turn_left":
                assert dpsi > math.radians(60)
            if b == "turn_right":
                assert dpsi < -math.radians(60)
            if b == "stop":
                assert np.hypot(*(seg.poses[:, :2] - seg.poses[0, :2]).T).max() < 0.1
            if b == "forward":
                assert np.hypot(*(seg.poses[-1, :2] - seg.poses[0, :2])) > 3.0
            if b == "towards_landmark":
                lm = np.array([seg.landmark.x, seg.landmark.y])
                d = np.hypot(*(seg.poses[:, :2] - lm).T)
                assert d[-1] < d[0] - 1.0


def test_no_wall_crossings(segments):
    for w, segs in segments:
        for seg in segs.values():
            for a, b in zip(seg.poses[:-1], seg.poses[1:]):
                pts = a[:2] + np.linspace(0, 1, 30)[:, None] * (b[:2] - a[:2])
                assert w.is_free_exact(pts, 0.2).all()


def test_counterfactuals_from_one_start_differ(segments):
    import torch

    pairs = 0
    basic = ("forward", "turn_left", "turn_right", "stop", "adjust_left", "adjust_right")
    for _, segs in segments:
        names = sorted(b for b in segs if b in basic)
        acts = {b: poses_to_actions(torch.from_numpy(segs[b].poses)) for b in names}
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                assert np.allclose(segs[a].poses[0], segs[b].poses[0])
                assert (acts[a] - acts[b]).abs().max() > 0.02
                pairs += 1
    assert pairs > 10


def test_checker_rejects_wrong_behaviours(segments):
    w, seg = _all(segments, "turn_left")[0]
    assert not follows_instruction("turn right", seg.poses[0], seg.poses[1:])
    assert not follows_instruction("stop", seg.poses[0], seg.poses[1:])
    w, seg = _all(segments, "stop")[0]
    assert not follows_instruction("go forward", seg.poses[0], seg.poses[1:])
    with pytest.raises(ValueError, match="landmark"):
        follows_instruction("towards_landmark", seg.poses[0], seg.poses[1:])
    with pytest.raises(ValueError, match="world"):
        follows_instruction("follow_wall_left", seg.poses[0], seg.poses[1:])
    with pytest.raises(ValueError, match="NavWorld instruction"):
        follows_instruction("sing a song", seg.poses[0], seg.poses[1:])


def test_prefix_leads_to_start():
    w = make_world(2)
    rng = np.random.default_rng(0)
    cfg = ExpertConfig()
    start = sample_start(w, rng, config=cfg)
    pre = prefix_poses(w, start, rng=rng, config=cfg)
    assert pre.shape == (cfg.prefix_steps + 1, 3) and np.allclose(pre[-1], start)
    with pytest.raises(ValueError, match="segment_steps"):
        ExpertConfig(segment_steps=4)
