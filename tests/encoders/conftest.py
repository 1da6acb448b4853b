"""Shared fixtures of the encoder tests: a tiny episode store."""

from __future__ import annotations

import numpy as np
import pytest

from pijepa_trl.data.episodes import Episode, write_episode


def make_store(root, *, episodes=5, length=7, hw=(32, 40), seed=0, placeholder_tail=2):
    """A store of random-image episodes; the last ``placeholder_tail`` frames of episode 1 are placeholders."""
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        px = rng.integers(0, 256, size=(length, *hw, 3), dtype=np.uint8)
        ph = np.zeros(length, bool)
        if e == 1 and placeholder_tail:
            ph[-placeholder_tail:] = True
            px[-placeholder_tail:] = 255
        ep = Episode(
            f"ep{e:03d}",
            px,
            np.cumsum(rng.normal(size=(length, 3)), 0),
            ["go forward"],
            split="train" if e % 2 == 0 else "val",
            source="test",
            placeholder=ph,
        )
        write_episode(root, ep)
    return root


@pytest.fixture
def tiny_store(tmp_path):
    return make_store(tmp_path / "data")


@pytest.fixture
def construction_devices(monkeypatch):
    """``watch(cls)``: a list that collects the device type of every ``cls`` module built
    from then on (its first parameter's), e.g. to see that a check builds on ``meta``."""

    def watch(cls) -> list[str]:
        devices: list[str] = []
        real_init = cls.__init__

        def recording_init(self, *args, **kwargs):
            real_init(self, *args, **kwargs)
            devices.append(next(self.parameters()).device.type)

        monkeypatch.setattr(cls, "__init__", recording_init)
        return devices

    return watch
