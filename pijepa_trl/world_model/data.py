"""World-model training batches: windows of cached latents and normalised local actions."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.windows import WindowSampler, check_windows, window_actions
from pijepa_trl.geometry import poses_to_actions
from pijepa_trl.normalization import BoundsNormalizer


def gather_windows(
    store: EpisodeStore,
    cache,
    windows: torch.Tensor,
    *,
    length: int,
    normalizer: BoundsNormalizer,
) -> TensorDict:
    """The batch of ``windows`` (B, 2) ``(episode_index, start)`` of ``length`` frames, as
    :meth:`LatentWindows.gather` gives it, reading only the windows' own rows.

    For a fixed list of windows (the validation windows a world model is scored on),
    where :class:`LatentWindows` loads every episode of a split: the main job's 256
    train-split windows (2048 episodes) take 0.08 s instead of 2.6-3.4. The latents and
    actions are the ones :func:`~pijepa_trl.data.windows.window_actions` and the cache
    give any window; each episode's memory map is opened once.
    """
    cache.check_aligned(store)
    windows = check_windows(store, windows, length)
    if len(windows) == 0:
        raise ValueError("windows: expected at least one (episode, start), found none")
    rows = windows.tolist()
    opened = {ep: cache.latent(ep) for ep in dict.fromkeys(ep for ep, _ in rows)}  # once each
    latents = np.stack([opened[ep][s : s + length] for ep, s in rows]).astype(np.float32)
    actions = window_actions(store, windows, length, frame="local").float()  # (B, L-1, 4)
    return TensorDict(
        {
            keys.LATENT: torch.from_numpy(latents),  # (B, L, n, d)
            keys.ACTION: normalizer.normalize(actions).values,
        },
        [len(windows)],
    )


class LatentWindows:
    """Windows of ``context + horizon`` frames: latents from a feature cache, actions from poses.

    The latents of every episode of ``split`` that has a valid window (no
    placeholder frame, no crossing an episode end, see
    :class:`~pijepa_trl.data.windows.WindowSampler`) are loaded once into
    memory as float32. Actions are the local-frame actions between consecutive
    poses (:func:`pijepa_trl.geometry.poses_to_actions`), normalised with
    ``normalizer`` (fitted on the train split).

    A batch is a TensorDict ``{"latent": (B, T, n, d), "action": (B, T-1, 4)}``
    with ``T = context + horizon``: ``action[:, t]`` is taken at frame ``t``.

    Args:
        store: the episode store.
        cache: the feature cache aligned with ``store`` (``FeatureCache``).
        split: which split to draw from.
        context: context frames.
        horizon: future frames.
        normalizer: the world model's local-frame action normaliser.
        batch_size: windows per :meth:`__call__`.
    """

    def __init__(
        self,
        *,
        store: EpisodeStore,
        cache,
        split: str,
        context: int,
        horizon: int,
        normalizer: BoundsNormalizer,
        batch_size: int = 64,
    ) -> None:
        cache.check_aligned(store)
        self.sampler = WindowSampler(
            store, split=split, context=context, horizon=horizon, image_frames="all"
        )
        self.length = context + horizon
        self.batch_size = int(batch_size)
        self.normalizer = normalizer
        episodes = sorted(set(self.sampler.valid_windows()[:, 0].tolist()))
        self.episodes = episodes
        lat, act, offsets, real = [], [], {}, []
        total = 0
        for ep in episodes:
            z = torch.from_numpy(np.array(cache.latent(ep), dtype=np.float32))  # (T_ep, n, d)
            pose = torch.from_numpy(np.array(store.pose(ep), dtype=np.float64))  # (T_ep, 3)
            if len(pose) != len(z):
                raise ValueError(
                    f"episode {ep}: cache has {len(z)} frames but the store has {len(pose)} poses; re-encode"
                )
            a = poses_to_actions(pose[None], "local")[0].float()  # (T_ep-1, 4)
            a = torch.cat((normalizer.normalize(a).values, a.new_zeros(1, 4)))  # pad to T_ep
            offsets[ep] = total
            total += len(z)
            lat.append(z)
            act.append(a)
            real.append(~torch.from_numpy(np.array(cache.placeholder(ep), dtype=bool)))
        self.latents = torch.cat(lat)  # (F, n, d)
        self.actions = torch.cat(act)  # (F, 4)
        self.real_frames = torch.cat(real)  # (F,) True where the frame has an image
        self._offsets = offsets
        self.tokens_shape = tuple(self.latents.shape[1:])

    def __len__(self) -> int:
        return len(self.sampler)

    def gather(self, windows: torch.Tensor) -> TensorDict:
        """Batch of the windows ``(B, 2)`` as ``(episode_index, start)``."""
        windows = torch.as_tensor(windows, dtype=torch.long)
        base = torch.tensor([self._offsets[int(e)] for e in windows[:, 0]]) + windows[:, 1]  # (B,)
        idx = base[:, None] + torch.arange(self.length)  # (B, T)
        return TensorDict(
            {keys.LATENT: self.latents[idx], keys.ACTION: self.actions[idx[:, :-1]]},
            [len(windows)],
        )

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDict:
        """``batch_size`` uniformly random windows."""
        return self.gather(self.sampler.sample(batch_size, generator=generator))

    def __call__(self, generator: torch.Generator) -> TensorDict:
        """The trainer's ``sample_batch``: ``batch_size`` random windows."""
        return self.sample(self.batch_size, generator)

    def latent_stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-dimension mean and std (d,) over every real frame loaded."""
        z = self.latents[self.real_frames].reshape(-1, self.latents.shape[-1]).double()  # (F*n, d)
        return z.mean(0).float(), z.std(0).clamp_min(1e-6).float()
