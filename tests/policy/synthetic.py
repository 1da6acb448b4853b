"""A synthetic counterfactual store: the same start observation, three instructions."""

from __future__ import annotations

import numpy as np
import torch

from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode

TURN = {"turn left": 0.25, "turn right": -0.25, "go forward": 0.0}
BEHAVIOUR = {"turn left": "turn_left", "turn right": "turn_right", "go forward": "forward"}


class FakeCache:
    """Stands in for a FeatureCache: ``latent(i) -> (T, n, d)`` aligned with a store."""

    def __init__(self, latents: list[np.ndarray]):
        self._latents = latents
        self.encoder = {"name": "fake", "options": {}}

    def __len__(self) -> int:
        return len(self._latents)

    @property
    def tokens_shape(self):
        return tuple(self._latents[0].shape[1:])

    def latent(self, i: int) -> np.ndarray:
        return self._latents[i]


def make_store(root, *, groups: int = 6, length: int = 10, tokens=(4, 6), seed: int = 0):
    """Write ``groups`` x 3 counterfactual episodes; return (store, cache)."""
    rng = np.random.default_rng(seed)
    latents = {}
    for g in range(groups):
        split = "val" if g == groups - 1 else "train"
        start_lat = rng.standard_normal((1, *tokens)).astype(np.float32)
        start = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)])
        for k, (text, dyaw) in enumerate(TURN.items()):
            pose = np.zeros((length, 3))
            pose[0] = start
            for t in range(1, length):
                yaw = pose[t - 1, 2]
                pose[t] = pose[t - 1] + [0.3 * np.cos(yaw), 0.3 * np.sin(yaw), dyaw]
            eid = f"g{g}_{k}"
            ep = Episode(
                eid,
                np.zeros((length, 2, 2, 3), np.uint8),
                pose,
                [text, text.upper()],
                split=split,
                source="synthetic",
                metadata={"counterfactual": k > 0, "group": g, "behaviour": BEHAVIOUR[text]},
            )
            write_episode(root, ep)
            later = rng.standard_normal((length - 1, *tokens)).astype(np.float32)
            latents[eid] = np.concatenate([start_lat, later])
    store = EpisodeStore(root)
    cache = FakeCache([latents[store.info(i)["episode_id"]] for i in range(len(store))])
    return store, cache


def tiny_overrides():
    return {
        "transformer": {"dim": 16, "depth": 1, "heads": 2},
        "head": {"hidden_dim": 32, "num_blocks": 2, "diffusion_steps": 8, "time_dim": 8},
    }


def torch_gen(seed=0):
    return torch.Generator().manual_seed(seed)
