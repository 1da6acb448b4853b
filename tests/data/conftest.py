"""Shared helpers of the data tests: tiny stores and the CAST fixture path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode

#: /work/shared/fixtures sits beside the repository folder.
FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures"
CAST_MINI = FIXTURES / "cast_mini"


def random_walk(rng: np.random.Generator, length: int) -> np.ndarray:
    """(T, 3) smooth random poses."""
    yaw = np.cumsum(rng.normal(0, 0.2, length))
    step = rng.uniform(0.1, 0.3, length)
    xy = np.cumsum(np.stack([step * np.cos(yaw), step * np.sin(yaw)], 1), 0)
    return np.concatenate([xy, yaw[:, None]], 1)


def build_store(
    root, lengths, *, tails=None, splits=None, sources=None, image=4, seed=0
) -> EpisodeStore:
    """A store of random episodes; ``tails[k]`` trailing placeholder frames in episode k."""
    rng = np.random.default_rng(seed)
    for k, n in enumerate(lengths):
        ph = np.zeros(n, bool)
        if tails is not None and tails[k]:
            ph[-tails[k] :] = True
        px = rng.integers(0, 255, (n, image, image, 3), dtype=np.uint8)
        px[ph] = 255
        write_episode(
            root,
            Episode(
                f"ep{k:03d}",
                px,
                random_walk(rng, n),
                [f"instr {k} a", f"instr {k} b"],
                split=splits[k] if splits else "train",
                source=sources[k] if sources else "synthetic",
                placeholder=ph,
            ),
        )
    return EpisodeStore(root)


@pytest.fixture
def cast_mini() -> Path:
    if not CAST_MINI.is_dir():
        pytest.skip(
            f"CAST fixture folder not found at {CAST_MINI} (expected beside the repository)"
        )
    return CAST_MINI
