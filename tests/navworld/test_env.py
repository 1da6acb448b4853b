import warnings

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from pijepa_trl import keys
from pijepa_trl.navworld import NavWorldEnv, NavWorldEnvConfig, expert_action_normalizer
from pijepa_trl.normalization import BoundsNormalizer


@pytest.fixture(scope="module")
def normalizer():
    return expert_action_normalizer(episodes=24)


def _env(normalizer, b=2, **cfg):
    cfg.setdefault("resolution", 32)
    cfg.setdefault("world_pool", 3)
    return NavWorldEnv(normalizer=normalizer, batch_size=b, config=NavWorldEnvConfig(**cfg), seed=0)


@pytest.mark.parametrize("b", [1, 3])
def test_specs(normalizer, b):
    env = _env(normalizer, b)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td[keys.PIXELS].shape == (b, 32, 32, 3) and td[keys.PIXELS].dtype == torch.uint8
    assert td[keys.GOAL_PIXELS].shape == (b, 32, 32, 3)
    assert td[keys.POSE].shape == (b, 3) and td[keys.GOAL_POSE].shape == (b, 3)
    texts = td.get(keys.INSTRUCTION).tolist()
    assert len(texts) == b and all(isinstance(t, str) for t in texts)


def test_expert_reaches_goal(normalizer):
    env = _env(normalizer, 4, max_steps=10)
    env.set_seed(1)
    td = env.rollout(10, env.expert_policy(), break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)  # (B, T)
    success = td["next", "success"].squeeze(-1)
    for i in range(4):
        first = int(done[i].nonzero()[0])  # the first episode of each element ends...
        assert success[i, first]  # ...because the expert reached the goal
        assert first < env.config.horizon
    env.set_seed(1)
    rand = env.rollout(8, break_when_any_done=False)
    assert rand["next", "pixels"].shape == (4, 8, 32, 32, 3)


def test_expert_actions_shape_and_seed(normalizer):
    env = _env(normalizer, 2)
    env.set_seed(5)
    a = env.reset()[keys.GOAL_POSE]
    chunk = env.expert_actions()
    assert chunk.shape == (2, 8, 4) and chunk.abs().max() <= 1
    env.set_seed(5)
    assert torch.equal(env.reset()[keys.GOAL_POSE], a)  # same seed, same tasks


def test_partial_reset_and_collector(normalizer):
    from torchrl.collectors import Collector

    env = _env(normalizer, 2, max_steps=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        collector = Collector(
            env,
            env.expert_policy(),
            frames_per_batch=8,
            total_frames=16,
            auto_register_policy_transforms=False,
        )
        batches = list(collector)
        collector.shutdown()
    assert len(batches) == 2 and batches[0].batch_size == torch.Size([2, 4])
    assert batches[0]["next", "done"].any()


def test_bad_arguments(normalizer):
    with pytest.raises(ValueError, match="batch_size"):
        NavWorldEnv(normalizer=normalizer, batch_size=[2, 2])
    bad = BoundsNormalizer(low=torch.zeros(3), high=torch.ones(3))
    with pytest.raises(ValueError, match="normalizer"):
        NavWorldEnv(normalizer=bad)
    with pytest.raises(ValueError, match="resolution"):
        NavWorldEnvConfig(resolution=70)


def test_context_frames(normalizer):
    env = _env(normalizer, 2, context_frames=3)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td[keys.PIXELS_CONTEXT].shape == (2, 3, 32, 32, 3)
    assert torch.equal(td[keys.PIXELS_CONTEXT][:, -1], td[keys.PIXELS])
    out = env.rollout(2, env.expert_policy(), break_when_any_done=False)
    ctx = out["next", keys.PIXELS_CONTEXT]  # (B, T, w, H, W, 3)
    assert torch.equal(ctx[:, 0, -1], out["next", keys.PIXELS][:, 0])
    assert torch.equal(ctx[:, 0, :-1], out[keys.PIXELS_CONTEXT][:, 0, 1:])  # shifted by one
    assert out["next", keys.ACTION_CONTEXT].shape == (2, 2, 3, 4)
    with pytest.raises(ValueError, match="context_frames"):
        NavWorldEnvConfig(context_frames=9)
