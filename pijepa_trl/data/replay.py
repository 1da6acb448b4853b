"""An episode store (and its feature cache) as a torchrl dataset replay buffer.

torchrl ships its offline datasets as
:class:`~torchrl.data.datasets.common.BaseDatasetExperienceReplay` subclasses
(``OpenXExperienceReplay``, ``LeRobotExperienceReplay``,
``MinariExperienceReplay``). Each keeps a memory-mapped storage of frames and
samples trajectory windows with
:class:`~torchrl.data.replay_buffers.samplers.SliceSampler`.
:class:`EpisodeStoreReplay` does the same for our stores. A torchrl user
samples the windows our world-model trainer samples (``context + horizon``
frames, never across an episode end or a placeholder frame) with the
replay-buffer API they already know.

Storage: one row per frame of every *segment* of the split. A segment is a
run of real (non-placeholder) frames of one episode, at least one window
long. Rows hold:

- ``"segment"``: the trajectory key the slice sampler follows;
- ``"episode"``: the store index;
- ``"frame"``: the frame index in the episode;
- ``"pose"``: (x, y, yaw), float32;
- ``"latent"`` (n, d): only with a feature cache;
- ``"pixels"``: only with ``pixels=True``.

A sample holds ``batch_size`` windows of ``context + horizon`` consecutive
frames, flat, as torchrl's slice samplers return them. :meth:`sample_windows`
reshapes them to ``(windows, frames)``.

Windows: the set of windows that can be drawn is exactly
:func:`pijepa_trl.data.windows.valid_windows` (``image_frames="all"``).
The weighting differs. ``SliceSampler`` draws a segment uniformly, then a
start within it. The trainer's ``WindowSampler`` draws uniformly over all
windows.

Example:
    >>> import numpy as np, tempfile
    >>> from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode
    >>> root = tempfile.mkdtemp()
    >>> ph = np.zeros(12, bool); ph[5] = True  # one placeholder frame splits the episode
    >>> _ = write_episode(root, Episode("e0", np.zeros((12, 8, 8, 3), np.uint8),
    ...     np.zeros((12, 3)), ["go"], placeholder=ph))
    >>> rb = EpisodeStoreReplay(EpisodeStore(root), split="train", context=2, horizon=2,
    ...     batch_size=3)
    >>> windows = rb.sample_windows()
    >>> windows.batch_size, bool((windows["frame"] != 5).all())
    (torch.Size([3, 4]), True)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data.datasets.common import BaseDatasetExperienceReplay
from torchrl.data.replay_buffers.samplers import SliceSampler
from torchrl.data.replay_buffers.storages import TensorStorage

from pijepa_trl import keys
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.io import atomic_path

#: Name of the manifest written beside a memory-mapped replay storage.
MANIFEST = "replay.json"


def segments(store: EpisodeStore, index: int, min_length: int) -> list[tuple[int, int]]:
    """``(start, stop)`` of every run of real frames of episode ``index`` with >= ``min_length``."""
    length = int(store.info(index)["length"])
    count = store.info(index).get("num_placeholder")
    if count is not None and int(count) == 0:
        real = np.ones(length, dtype=bool)
    else:
        real = ~np.asarray(store.placeholder(index), dtype=bool)  # (T,)
    edges = np.diff(np.concatenate(([0], real.astype(np.int8), [0])))  # (T+1,)
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(int(a), int(b)) for a, b in zip(starts, stops, strict=True) if b - a >= min_length]


class EpisodeStoreReplay(BaseDatasetExperienceReplay):
    """Frames of an episode store's split, sampled as ``context + horizon`` windows.

    Args:
        store: the episode store.
        features: its :class:`~pijepa_trl.encoders.cache.FeatureCache` (adds ``"latent"``).
        split: ``"train"``, ``"val"``, ``"test"`` or None (every episode).
        context: context frames of a window.
        horizon: future frames of a window.
        batch_size: windows per :meth:`sample`.
        pixels: also store the frames' pixels (uint8; large).
        root: folder of the memory-mapped storage (reused while the store and
            cache are unchanged). None keeps the storage in memory.
        generator: seeds the sampler's draws (``torch.Generator``) for repeatable batches.
    """

    def __init__(
        self,
        store: EpisodeStore,
        *,
        features=None,
        split: str | None = "train",
        context: int = 3,
        horizon: int = 8,
        batch_size: int = 64,
        pixels: bool = False,
        root: str | Path | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        if context < 1 or horizon < 0 or batch_size < 1:
            raise ValueError(
                "context >= 1, horizon >= 0 and batch_size >= 1 expected, found "
                f"{context}, {horizon}, {batch_size}"
            )
        if features is not None:
            features.check_aligned(store)
        self.store, self.features, self.split = store, features, split
        self.window = int(context + horizon)
        self.root = root
        self._manifest = {
            "episodes": [store.episode_ids()[i] for i in store.indices(split)],
            "fingerprints": [store.fingerprint(i) for i in store.indices(split)],
            "window": self.window,
            "features": None if features is None else str(Path(features.root).resolve()),
            "pixels": bool(pixels),
        }
        if self.root is not None and self._is_downloaded():
            data = TensorDict.load_memmap(self.data_path)
        else:
            data = self._build(pixels)
            if self.root is not None:
                # built beside and renamed into place with its manifest: an interrupted build
                # never leaves half-written arrays under a manifest that matches
                with atomic_path(self.data_path) as tmp:
                    data.memmap_(tmp)
                    (tmp / MANIFEST).write_text(json.dumps(self._manifest))
                del data  # its memmaps name the temporary folder
                data = TensorDict.load_memmap(self.data_path)
        if data.batch_size[0] == 0:
            raise ValueError(
                f"{store.root}: no segment of {self.window} real frames in split {split!r}"
            )
        sampler = SliceSampler(
            slice_len=self.window, traj_key="segment", strict_length=True, cache_values=True
        )
        super().__init__(
            storage=TensorStorage(data),
            sampler=sampler,
            batch_size=batch_size * self.window,
            generator=generator,
        )
        self.windows_per_batch = int(batch_size)

    # ---------------------------------------------------------------- dataset API
    @property
    def data_path_root(self) -> Path:
        return Path(self.root)

    @property
    def data_path(self) -> Path:
        return Path(self.root) / (self.split or "all")

    def _is_downloaded(self) -> bool:
        path = self.data_path / MANIFEST
        try:
            return path.is_file() and json.loads(path.read_text()) == self._manifest
        except ValueError:  # damaged from outside: built again
            return False

    # ---------------------------------------------------------------- building
    def _build(self, pixels: bool) -> TensorDict:
        rows: dict[str, list] = {
            "segment": [],
            "episode": [],
            "frame": [],
            keys.POSE: [],
            keys.LATENT: [],
            keys.PIXELS: [],
        }
        segment = 0
        for i in self.store.indices(self.split):
            pose = np.asarray(self.store.pose(i), dtype=np.float32)  # (T, 3)
            for start, stop in segments(self.store, i, self.window):
                n = stop - start
                rows["segment"].append(np.full(n, segment, dtype=np.int64))
                rows["episode"].append(np.full(n, i, dtype=np.int64))
                rows["frame"].append(np.arange(start, stop, dtype=np.int64))
                rows[keys.POSE].append(pose[start:stop])
                if self.features is not None:
                    rows[keys.LATENT].append(self.features.latents(i, start, stop))
                if pixels:
                    rows[keys.PIXELS].append(np.asarray(self.store.frames(i, start, stop)))
                segment += 1
        total = sum(len(r) for r in rows["segment"])
        out = {k: torch.from_numpy(np.concatenate(v)) for k, v in rows.items() if v}
        return TensorDict(out, batch_size=[total])

    # ---------------------------------------------------------------- sampling
    def sample_windows(self) -> TensorDict:
        """One batch as ``(windows, context + horizon)`` frames."""
        flat = self.sample()
        return flat.reshape(self.windows_per_batch, self.window)


__all__ = ["EpisodeStoreReplay", "segments"]
