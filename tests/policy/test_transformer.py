import itertools

import pytest
import torch

from pijepa_trl.policy import transformer as tr
from pijepa_trl.policy.transformer import (
    OBS,
    READOUT,
    TASK,
    BlockCausalTransformer,
    TransformerConfig,
    block_causal_mask,
    token_layout,
)


def _reference_rule(ki, si, kj, sj) -> bool:
    if ki == TASK:
        return kj == TASK
    if kj == TASK:
        return True
    if kj == OBS:
        return sj <= si
    # key is a readout: only readouts of the same or earlier steps see it
    return ki == READOUT and sj <= si


@pytest.mark.parametrize("L,w,n,R", [(1, 1, 1, 1), (3, 2, 4, 1), (2, 3, 2, 2)])
def test_mask_matches_octo_rules(L, w, n, R):
    kind, step = token_layout(L, w, n, R)
    mask = block_causal_mask(L, w, n, R)
    assert mask.shape == (L + w * (n + R),) * 2
    for i, j in itertools.product(range(len(kind)), repeat=2):
        expected = _reference_rule(int(kind[i]), int(step[i]), int(kind[j]), int(step[j]))
        assert bool(mask[i, j]) == expected, (i, j)
    # nothing but readouts attends to readouts
    assert not mask[kind != READOUT][:, kind == READOUT].any()


def _net(w=2, n=3, R=1, L=4):
    torch.manual_seed(0)
    return BlockCausalTransformer(
        config=TransformerConfig(dim=8, depth=2, heads=2),
        num_task=L,
        num_steps=w,
        num_obs=n,
        num_readout=R,
    ).eval()


def test_future_observations_do_not_reach_earlier_readouts():
    net = _net()
    task, obs, ro = torch.randn(2, 4, 8), torch.randn(2, 2, 3, 8), torch.randn(2, 2, 1, 8)
    out = net(task, obs, ro)
    obs2 = obs.clone()
    obs2[:, 1] += torch.randn(2, 3, 8)  # change step 1 only (not a constant: LayerNorm removes it)
    out2 = net(task, obs2, ro)
    assert torch.allclose(out[:, 0], out2[:, 0], atol=1e-6)
    assert not torch.allclose(out[:, 1], out2[:, 1], atol=1e-4)


def test_padded_language_tokens_are_ignored_and_real_ones_matter():
    net = _net()
    task, obs, ro = torch.randn(2, 4, 8), torch.randn(2, 2, 3, 8), torch.randn(2, 2, 1, 8)
    mask = torch.tensor([[True, True, False, False]] * 2)
    out = net(task, obs, ro, task_mask=mask)
    task2 = task.clone()
    task2[:, 2:] = torch.randn(2, 2, 8) * 5  # only padding changes
    assert torch.allclose(out, net(task2, obs, ro, task_mask=mask), atol=1e-6)
    task3 = task.clone()
    task3[:, 0] += torch.randn(2, 8)
    assert not torch.allclose(out, net(task3, obs, ro, task_mask=mask), atol=1e-4)


def test_all_padding_instruction_gives_finite_output():
    net = _net()
    out = net(
        torch.randn(2, 4, 8),
        torch.randn(2, 2, 3, 8),
        torch.randn(2, 2, 1, 8),
        task_mask=torch.zeros(2, 4, dtype=torch.bool),
        step_mask=torch.tensor([[False, True], [True, True]]),
    )
    assert torch.isfinite(out).all()


def test_mask_is_built_once(monkeypatch):
    net = _net()
    assert "rule_mask" in dict(net.named_buffers())

    def boom(*args, **kwargs):
        raise AssertionError("block_causal_mask called during forward")

    monkeypatch.setattr(tr, "block_causal_mask", boom)
    monkeypatch.setattr(tr, "token_layout", boom)
    net(
        torch.randn(1, 4, 8),
        torch.randn(1, 2, 3, 8),
        torch.randn(1, 2, 1, 8),
        task_mask=torch.ones(1, 4).bool(),
    )


def test_config_validation_names_bad_value():
    with pytest.raises(ValueError, match="heads"):
        TransformerConfig(dim=10, heads=3)
    with pytest.raises(ValueError, match="depth"):
        TransformerConfig(depth=0)
    small = TransformerConfig.octo_small()
    assert (small.dim, small.depth, small.heads) == (384, 12, 6)
