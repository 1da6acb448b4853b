"""Training and evaluation windows over an :class:`~pijepa_trl.data.episodes.EpisodeStore`.

A *window* is a pair ``(episode_index, start)`` naming the frames
``start .. start + length - 1`` of one episode. Every window has
``context + horizon`` frames: the last context frame is the planning/start
frame ``o_t`` and the last frame is the goal ``o_{t+H}``. Windows never cross
an episode end and never contain a placeholder (all-white) frame where an
image is needed:

* ``image_frames="all"``: every frame of the window needs an image (world
  model training, open-loop evaluation with a goal image);
* ``image_frames="context"``: only the context frames need an image; the
  horizon frames contribute poses only (policy action chunks);
* ``image_frames="none"``: poses only (action statistics).

Actions are never stored: they are derived from poses with
:func:`pijepa_trl.geometry.poses_to_actions`, in the frame each consumer
needs, and normalised with statistics fitted on the train split only
(:func:`fit_action_normalizer`).

Example:
    >>> import tempfile
    >>> from pijepa_trl.data.episodes import Episode, write_episode, EpisodeStore
    >>> root = tempfile.mkdtemp()
    >>> pose = np.stack([np.arange(6.0), np.zeros(6), np.zeros(6)], 1)
    >>> ph = np.array([0, 0, 0, 0, 1, 1], bool)
    >>> _ = write_episode(root, Episode("a", np.zeros((6, 4, 4, 3), np.uint8), pose, placeholder=ph))
    >>> store = EpisodeStore(root)
    >>> WindowSampler(store, split="train", context=2, horizon=1).valid_windows().tolist()
    [[0, 0], [0, 1]]
    >>> WindowSampler(store, split="train", context=2, horizon=2, image_frames="context").valid_windows().tolist()
    [[0, 0], [0, 1], [0, 2]]
    >>> window_actions(store, torch.tensor([[0, 1]]), 3, "local")[0, :, 0].tolist()
    [1.0, 1.0]
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
import torch

from pijepa_trl.data.episodes import SPLITS, EpisodeStore
from pijepa_trl.data.labels import draw_instruction
from pijepa_trl.geometry import FRAMES, Frame, poses_to_actions
from pijepa_trl.normalization import BoundsNormalizer

ImageFrames = Literal["all", "context", "none"]
IMAGE_FRAMES = ("all", "context", "none")


@dataclass
class WindowConfig:
    """Shape of the windows a sampler draws."""

    context: int = 1
    """Number of context frames w (>= 1); the last one is the start frame o_t."""
    horizon: int = 8
    """Number of future steps H (>= 0); the last frame is the goal o_{t+H}."""
    image_frames: str = "all"
    """Which frames need a real (non-placeholder) image: ``"all"``, ``"context"`` or ``"none"``."""

    def __post_init__(self) -> None:
        if int(self.context) < 1:
            raise ValueError(f"context: expected an integer >= 1, found {self.context!r}")
        if int(self.horizon) < 0:
            raise ValueError(f"horizon: expected an integer >= 0, found {self.horizon!r}")
        if self.image_frames not in IMAGE_FRAMES:
            raise ValueError(
                f"image_frames: expected one of {IMAGE_FRAMES}, found {self.image_frames!r}"
            )
        self.context, self.horizon = int(self.context), int(self.horizon)

    @property
    def length(self) -> int:
        """Frames per window: ``context + horizon``."""
        return self.context + self.horizon

    @property
    def image_length(self) -> int:
        """Leading frames of a window that need an image."""
        return {"all": self.length, "context": self.context, "none": 0}[self.image_frames]


def _check_split(split: str | None) -> None:
    if split is not None and split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS} or None, found {split!r}")


def _split_lengths(store: EpisodeStore, split: str | None, sources) -> str:
    """``"E episodes, the longest L steps"`` of a split, for error messages."""
    chosen = _episodes(store, split, sources)
    if not chosen:
        return "it holds no episode"
    longest = int(max(store.info(i)["length"] for i in chosen))
    return f"{len(chosen)} episode(s), the longest {longest} steps"


def _placeholder_count(store: EpisodeStore, index: int) -> int | None:
    """Number of placeholder frames from the episode's JSON, when recorded."""
    count = store.info(index).get("num_placeholder")
    return None if count is None else int(count)


def episode_valid_starts(store: EpisodeStore, index: int, config: WindowConfig) -> np.ndarray:
    """(S,) int64 start frames of every valid window of episode ``index``."""
    length = int(store.info(index)["length"])
    n_starts = length - config.length + 1
    if n_starts <= 0:
        return np.zeros(0, dtype=np.int64)
    if _placeholder_count(store, index) == 0 or config.image_length == 0:
        return np.arange(n_starts, dtype=np.int64)
    ph = np.asarray(store.placeholder(index), dtype=np.int64)  # (T,)
    csum = np.concatenate(([0], np.cumsum(ph)))  # (T+1,)
    starts = np.arange(n_starts)
    bad = csum[starts + config.image_length] - csum[starts] > 0  # (S,)
    return starts[~bad].astype(np.int64)


def _episodes(store: EpisodeStore, split: str | None, sources: Sequence[str] | None) -> list[int]:
    _check_split(split)
    chosen = store.indices(split)
    if sources is not None:
        wanted = set(sources)
        chosen = [i for i in chosen if store.info(i).get("source", "") in wanted]
    return chosen


def valid_windows(
    store: EpisodeStore,
    *,
    split: str | None,
    context: int,
    horizon: int,
    image_frames: ImageFrames = "all",
    sources: Sequence[str] | None = None,
    min_start: Callable[[int], int] | None = None,
) -> torch.Tensor:
    """(M, 2) int64 ``(episode_index, start)`` of every valid window, in store order.

    ``min_start`` maps an episode index to its smallest allowed start (None: 0).
    """
    config = WindowConfig(context=context, horizon=horizon, image_frames=image_frames)
    parts = []
    for i in _episodes(store, split, sources):
        starts = episode_valid_starts(store, i, config)
        if min_start is not None:
            starts = starts[starts >= min_start(i)]
        if len(starts):
            parts.append(np.stack([np.full_like(starts, i), starts], axis=1))  # (S, 2)
    if not parts:
        return torch.zeros(0, 2, dtype=torch.long)
    return torch.from_numpy(np.concatenate(parts, axis=0))


class WindowSampler:
    """Uniform random windows ``(episode_index, start)`` over one split of a store.

    Every valid window (see the module docstring) is equally likely, so longer
    episodes give more windows. Sampling is with replacement and goes through
    a ``torch.Generator``: the same seed gives the same windows.

    Args:
        store: the episode store.
        split: ``"train"``, ``"val"``, ``"test"`` or ``None`` (all episodes).
        context: context frames w (>= 1).
        horizon: future steps H (>= 0).
        image_frames: ``"all"`` or ``"context"`` (which frames need an image).
        generator: default generator of :meth:`sample`.
        sources: keep only episodes whose ``source`` is one of these (a dataset mixture
            over one store uses one sampler per source, see :class:`MixtureSampler`).

    Example:
        >>> import tempfile
        >>> from pijepa_trl.data.episodes import Episode, write_episode
        >>> root = tempfile.mkdtemp()
        >>> _ = write_episode(root, Episode("a", np.zeros((5, 2, 2, 3), np.uint8), np.zeros((5, 3))))
        >>> s = WindowSampler(EpisodeStore(root), split="train", context=2, horizon=1,
        ...                   generator=torch.Generator().manual_seed(0))
        >>> len(s), s.sample(4).shape
        (3, torch.Size([4, 2]))
    """

    def __init__(
        self,
        store: EpisodeStore,
        *,
        split: str | None,
        context: int,
        horizon: int,
        image_frames: ImageFrames = "all",
        generator: torch.Generator | None = None,
        sources: Sequence[str] | None = None,
    ):
        self.store = store
        self.split = split
        self.config = WindowConfig(context=context, horizon=horizon, image_frames=image_frames)
        self.generator = generator
        self.sources = None if sources is None else list(sources)
        self._windows = valid_windows(
            store,
            split=split,
            context=self.config.context,
            horizon=self.config.horizon,
            image_frames=self.config.image_frames,
            sources=sources,
        )
        if len(self._windows) == 0:
            raise ValueError(
                f"{store.root}: no valid window of {self.config.length} frames "
                f"(context={context}, horizon={horizon}, image_frames={image_frames!r}) in split "
                f"{split!r}{'' if sources is None else f' for sources {self.sources}'} "
                f"({_split_lengths(store, split, sources)}); use shorter windows or another split"
            )

    @property
    def context(self) -> int:
        """Context frames w."""
        return self.config.context

    @property
    def horizon(self) -> int:
        """Future steps H."""
        return self.config.horizon

    @property
    def length(self) -> int:
        """Frames per window."""
        return self.config.length

    def __len__(self) -> int:
        return len(self._windows)

    def valid_windows(self) -> torch.Tensor:
        """(M, 2) int64 every window this sampler can return."""
        return self._windows.clone()

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, 2) int64 random windows ``(episode_index, start)``.

        Args:
            batch_size: number of windows B.
            generator: overrides the sampler's generator for this call.
        """
        if int(batch_size) < 0:
            raise ValueError(f"batch_size: expected an integer >= 0, found {batch_size!r}")
        gen = self.generator if generator is None else generator
        idx = torch.randint(len(self._windows), (int(batch_size),), generator=gen)
        return self._windows[idx]


def eval_windows(
    store: EpisodeStore,
    *,
    split: str,
    context: int,
    horizon: int,
    count: int,
    seed: int,
    image_frames: ImageFrames = "all",
    sources: Sequence[str] | None = None,
    min_start: Callable[[int], int] | None = None,
) -> torch.Tensor:
    """A deterministic list of evaluation windows spread uniformly across episodes.

    Episodes with at least one valid window are visited in a seeded random
    order, round robin, so that every episode contributes ``count // E`` or
    ``count // E + 1`` windows (E eligible episodes); within an episode the
    starts are drawn without replacement. No window is padded or contains a
    placeholder frame where an image is needed. When the split holds fewer
    than ``count`` distinct windows, all of them are returned. ``min_start``
    maps an episode index to its smallest allowed window start (e.g. to skip a
    lead-in the instruction does not describe).

    Returns:
        (N, 2) int64 ``(episode_index, start)``, sorted, N = min(count, #windows).

    Example:
        >>> import tempfile
        >>> from pijepa_trl.data.episodes import Episode, write_episode
        >>> root = tempfile.mkdtemp()
        >>> for k, n in enumerate([10, 30]):
        ...     _ = write_episode(root, Episode(f"e{k}", np.zeros((n, 2, 2, 3), np.uint8), np.zeros((n, 3))))
        >>> w = eval_windows(EpisodeStore(root), split="train", context=1, horizon=8, count=6, seed=0)
        >>> w[:, 0].tolist()  # episode 0 has only 2 windows of 9 frames
        [0, 0, 1, 1, 1, 1]
    """
    if int(count) < 1:
        raise ValueError(f"count: expected an integer >= 1, found {count!r}")
    config = WindowConfig(context=context, horizon=horizon, image_frames=image_frames)
    gen = torch.Generator().manual_seed(int(seed))
    per_episode = {}
    for i in _episodes(store, split, sources):
        starts = episode_valid_starts(store, i, config)
        if min_start is not None:
            starts = starts[starts >= min_start(i)]
        if len(starts):
            per_episode[i] = starts
    if not per_episode:
        raise ValueError(
            f"{store.root}: no valid evaluation window of {config.length} frames in split "
            f"{split!r} ({_split_lengths(store, split, sources)}); use shorter windows, or "
            "put longer episodes in that split (GNM import: raise holdout_fraction, or give "
            "split files)"
        )
    eligible = list(per_episode)
    order = [eligible[k] for k in torch.randperm(len(eligible), generator=gen).tolist()]
    # A seeded permutation of every episode's starts: round robin takes them in this order.
    shuffled = {
        i: per_episode[i][torch.randperm(len(per_episode[i]), generator=gen).numpy()] for i in order
    }
    taken = dict.fromkeys(order, 0)
    chosen: list[tuple[int, int]] = []
    total = sum(len(s) for s in per_episode.values())
    target = min(int(count), total)
    while len(chosen) < target:
        for i in order:
            if len(chosen) >= target:
                break
            if taken[i] < len(shuffled[i]):
                chosen.append((i, int(shuffled[i][taken[i]])))
                taken[i] += 1
    return torch.tensor(sorted(chosen), dtype=torch.long).reshape(-1, 2)


def check_windows(
    store: EpisodeStore, windows: torch.Tensor, length: int, offset: int = 0
) -> torch.Tensor:
    """``windows`` (B, 2) ``(episode_index, start)`` as int64, once each one's frames
    ``start + offset .. + length - 1`` are known to lie in its episode (else a clear error)."""
    windows = torch.as_tensor(windows, dtype=torch.long)
    if windows.ndim != 2 or windows.shape[1] != 2:
        raise ValueError(
            f"windows: expected (B, 2) as (episode_index, start), found {tuple(windows.shape)}"
        )
    if int(length) < 1:
        raise ValueError(f"length: expected an integer >= 1, found {length!r}")
    lengths = torch.from_numpy(store.lengths())
    ep, first = windows[:, 0], windows[:, 1] + offset
    bad_ep = (ep < 0) | (ep >= len(store))
    if bad_ep.any():
        e = int(ep[bad_ep][0])
        raise IndexError(f"windows: episode index {e} outside the store's {len(store)} episodes")
    bad = (first < 0) | (first + length > lengths[ep])
    if bad.any():
        b = int(torch.nonzero(bad)[0])
        e, f = int(ep[b]), int(first[b])
        raise IndexError(
            f"windows: frames [{f}, {f + length}) outside episode "
            f"{store.info(e)['episode_id']!r} of {int(lengths[e])} steps"
        )
    return windows


def window_poses(
    store: EpisodeStore, windows: torch.Tensor, length: int, *, offset: int = 0
) -> torch.Tensor:
    """(B, length, 3) float64 poses ``start + offset .. start + offset + length - 1`` of each window.

    Poses are in the store's world frame (metres, radians); use
    :func:`pijepa_trl.geometry.relative_poses` to express them in the start frame.
    """
    windows = check_windows(store, windows, length, offset)
    first = store.offsets()[windows[:, 0].numpy()] + windows[:, 1].numpy() + offset  # (B,)
    idx = first[:, None] + np.arange(int(length))[None, :]  # (B, L) rows of all_poses
    return torch.from_numpy(store.all_poses()[idx])  # (B, L, 3)


def window_actions(
    store: EpisodeStore, windows: torch.Tensor, length: int, frame: Frame, *, offset: int = 0
) -> torch.Tensor:
    """(B, length - 1, 4) float64 actions between the ``length`` poses of each window.

    ``frame="local"`` gives world-model actions, ``frame="start"`` policy chunks
    (displacements in the body frame of the first of the ``length`` poses).
    """
    if frame not in FRAMES:
        raise ValueError(f"frame: expected one of {FRAMES}, found {frame!r}")
    if int(length) < 2:
        raise ValueError(f"length: expected >= 2 poses to derive actions, found {length!r}")
    return poses_to_actions(window_poses(store, windows, length, offset=offset), frame)


def window_frames(
    store: EpisodeStore, windows: torch.Tensor, length: int, *, offset: int = 0
) -> torch.Tensor:
    """(B, length, H, W, 3) uint8 frames of each window (all episodes must share one image size)."""
    windows = check_windows(store, windows, length, offset)
    if len(windows) == 0:
        return torch.zeros(0, int(length), 0, 0, 3, dtype=torch.uint8)
    rows = windows.tolist()
    shape = tuple(store.pixels(rows[0][0]).shape[1:])
    out = torch.empty(len(rows), int(length), *shape, dtype=torch.uint8)  # (B, L, H, W, 3)
    view = out.numpy()
    for b, (ep, start) in enumerate(rows):
        px = store.pixels(ep)
        if tuple(px.shape[1:]) != shape:
            raise ValueError(
                f"windows: episode {store.info(ep)['episode_id']!r} has images of shape "
                f"{tuple(px.shape[1:])}, another {shape}; resize on import"
            )
        s = start + offset
        view[b] = px[s : s + length]  # one copy, memmap -> batch
    return out


def window_placeholders(
    store: EpisodeStore, windows: torch.Tensor, length: int, *, offset: int = 0
) -> torch.Tensor:
    """(B, length) bool placeholder flags of each window's frames."""
    windows = check_windows(store, windows, length, offset)
    out = np.empty((len(windows), int(length)), dtype=bool)
    for b, (ep, start) in enumerate(windows.tolist()):
        s = start + offset
        out[b] = store.placeholder(ep)[s : s + length]
    return torch.from_numpy(out)


def sample_instructions(
    store: EpisodeStore,
    episode_indices: torch.Tensor | Sequence[int],
    generator: torch.Generator | None = None,
    *,
    starts: torch.Tensor | Sequence[int] | None = None,
) -> list[str]:
    """One instruction per episode index, drawn uniformly among the episode's alternatives.

    With ``starts`` (the start frame of each window), episodes labelled from
    their poses (:mod:`pijepa_trl.data.labels`, e.g. GNM imports) give a
    paraphrase of the behaviour of that start; other episodes ignore it.
    Episodes without instructions give ``""``.
    """
    episodes = torch.as_tensor(episode_indices).reshape(-1).tolist()
    if starts is None:
        firsts: list[int | None] = [None] * len(episodes)
    else:
        firsts = torch.as_tensor(starts).reshape(-1).tolist()
        if len(firsts) != len(episodes):
            raise ValueError(
                f"starts: expected one per episode index ({len(episodes)}), found {len(firsts)}"
            )
    return [
        draw_instruction(store.info(ep), start, generator) for ep, start in zip(episodes, firsts)
    ]


def fit_action_normalizer(
    store: EpisodeStore,
    *,
    frame: Frame,
    horizon: int | None = None,
    per_step: bool = False,
    split: str = "train",
    max_windows: int = 200_000,
    seed: int = 0,
    sources: Sequence[str] | None = None,
    image_frames: ImageFrames = "none",
) -> BoundsNormalizer:
    """Fit the 1st/99th-percentile bounds of one action space on the train split.

    Args:
        store: the episode store.
        frame: ``"local"`` (world model) or ``"start"`` (policy chunks).
        horizon: chunk length H. ``None`` pools every single step (one action per
            consecutive pose pair, where both frames agree).
        per_step: per-chunk-step bounds (H, 4), as Octo does; needs ``horizon``.
        split: must be ``"train"`` (statistics never see val/test data).
        max_windows: at most this many chunks (a seeded subsample) enter the fit.
        seed: seed of that subsample.
        sources: restrict to episodes of these sources.
        image_frames: which chunks count: ``"none"`` (default) every chunk of poses,
            including those over placeholder frames (poses are real there);
            ``"context"`` only chunks starting at a real image, as a policy
            trained with ``WindowSampler(..., context=1, image_frames="context")`` sees.

    Returns:
        A :class:`~pijepa_trl.normalization.BoundsNormalizer` with ``action_space=frame``.
    """
    if split != "train":
        raise ValueError(
            f"split: action statistics come from the train split only, found {split!r}"
        )
    if frame not in FRAMES:
        raise ValueError(f"frame: expected one of {FRAMES}, found {frame!r}")
    if per_step and horizon is None:
        raise ValueError(
            "per_step=True needs a horizon (the number of chunk steps), found horizon=None"
        )
    steps = 1 if horizon is None else int(horizon)
    if steps < 1:
        raise ValueError(f"horizon: expected an integer >= 1 or None, found {horizon!r}")
    windows = valid_windows(
        store, split=split, context=1, horizon=steps, image_frames=image_frames, sources=sources
    )
    if len(windows) == 0:
        raise ValueError(
            f"{store.root}: no train episode has {steps + 1} poses to fit action statistics"
        )
    if len(windows) > max_windows:
        gen = torch.Generator().manual_seed(int(seed))
        windows = windows[torch.randperm(len(windows), generator=gen)[: int(max_windows)]]
    actions = window_actions(store, windows, steps + 1, frame).float()  # (N, H, 4)
    norm = BoundsNormalizer.fit(
        actions if per_step else actions.reshape(-1, 4),  # (N, H, 4) or (N * H, 4)
        per_step=per_step,
        action_space=frame,
        split=split,
    )
    norm.extra.update(
        {"horizon": horizon, "windows": len(windows), "store": str(store.root), "sources": sources}
    )
    return norm


class WindowNeed(NamedTuple):
    """Windows a stage reads: ``context + horizon`` frames of ``split`` (``reader`` names
    the stage in errors)."""

    reader: str
    split: str
    context: int
    horizon: int
    image_frames: ImageFrames = "all"

    @property
    def length(self) -> int:
        """Frames per window."""
        return self.context + self.horizon


def require_windows(store: EpisodeStore, needs: Iterable[WindowNeed]) -> None:
    """``ValueError`` (``data: ...``) unless ``store`` holds a window of every need, naming
    the stage that reads it: a command checks it before any work rather than fail once
    its store is encoded or its training has started."""
    try:
        store.all_poses()  # every window reads them: damaged ones are found here, not in a loss
    except ValueError as e:
        raise ValueError(f"data: {e}") from None
    for need in needs:
        try:
            WindowSampler(
                store,
                split=need.split,
                context=need.context,
                horizon=need.horizon,
                image_frames=need.image_frames,
            )
        except ValueError as e:
            raise ValueError(
                f"data: {need.reader} reads windows of {need.length} frames: {e}"
            ) from None
