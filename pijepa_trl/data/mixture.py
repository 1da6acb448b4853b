"""Weighted mixtures of window samplers (datasets, sources or stores).

The paper trains on a mixture of CAST's filtered, counterfactual and six
atomic datasets. Each component is a :class:`~pijepa_trl.data.windows.WindowSampler`
(over its own store, or over one ``source`` of a shared store); every sample
first draws a component with probability proportional to its weight, then a
window uniformly within it.

Example:
    >>> import tempfile
    >>> from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode
    >>> from pijepa_trl.data.windows import WindowSampler
    >>> root = tempfile.mkdtemp()
    >>> for k, src in enumerate(["a", "a", "b"]):
    ...     _ = write_episode(root, Episode(f"e{k}", np.zeros((6, 2, 2, 3), np.uint8), np.zeros((6, 3)), source=src))
    >>> store = EpisodeStore(root)
    >>> mix = MixtureSampler(
    ...     [(WindowSampler(store, split="train", context=1, horizon=2, sources=[s]), w) for s, w in [("a", 1.0), ("b", 3.0)]],
    ...     generator=torch.Generator().manual_seed(0),
    ... )
    >>> out = mix.sample(1000)
    >>> out.shape, abs(float((out[:, 0] == 1).float().mean()) - 0.75) < 0.05  # weight 3 of 4
    (torch.Size([1000, 3]), True)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np  # noqa: F401  (used by the doctest)
import torch

from pijepa_trl.data.windows import WindowSampler


class MixtureSampler:
    """Sample windows from several samplers with fixed mixture weights.

    Args:
        components: ``[(sampler, weight), ...]``; weights are non-negative, not all zero,
            and are normalised to probabilities.
        generator: default ``torch.Generator`` of :meth:`sample`.

    ``sample(B)`` returns a ``(B, 3)`` LongTensor ``(component, episode_index, start)``:
    ``component`` indexes ``components`` (and so the store to read from,
    ``mixture.samplers[component].store``).
    """

    def __init__(
        self,
        components: Sequence[tuple[WindowSampler, float]],
        generator: torch.Generator | None = None,
    ):
        if len(components) == 0:
            raise ValueError("components: expected at least one (sampler, weight) pair, found none")
        samplers, weights = [], []
        for k, pair in enumerate(components):
            if len(pair) != 2:
                raise ValueError(
                    f"components[{k}]: expected a (sampler, weight) pair, found {pair!r}"
                )
            sampler, weight = pair
            if not hasattr(sampler, "sample"):
                raise ValueError(
                    f"components[{k}]: expected a sampler with .sample(n), found {type(sampler).__name__}"
                )
            weight = float(weight)
            if not weight >= 0 or weight == float("inf"):
                raise ValueError(
                    f"components[{k}]: expected a finite weight >= 0, found {weight!r}"
                )
            samplers.append(sampler)
            weights.append(weight)
        total = sum(weights)
        if total <= 0:
            raise ValueError(f"weights: expected at least one positive weight, found {weights}")
        self.samplers = samplers
        self.weights = torch.tensor(weights, dtype=torch.float64) / total
        self.generator = generator

    def __len__(self) -> int:
        return len(self.samplers)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, 3) int64 ``(component, episode_index, start)``."""
        batch_size = int(batch_size)
        if batch_size < 0:
            raise ValueError(f"batch_size: expected an integer >= 0, found {batch_size}")
        gen = self.generator if generator is None else generator
        out = torch.empty(batch_size, 3, dtype=torch.long)
        if batch_size == 0:
            return out
        comp = torch.multinomial(self.weights, batch_size, replacement=True, generator=gen)  # (B,)
        for k, sampler in enumerate(self.samplers):
            rows = torch.nonzero(comp == k).flatten()
            if len(rows):
                out[rows, 0] = k
                out[rows, 1:] = sampler.sample(len(rows), generator=gen)
        return out

    @classmethod
    def from_sources(
        cls,
        store,
        weights: dict[str, float],
        *,
        generator: torch.Generator | None = None,
        **window_kwargs,
    ) -> MixtureSampler:
        """One :class:`WindowSampler` per ``source`` of ``store``, mixed with ``weights``.

        ``window_kwargs`` go to every sampler (``split``, ``context``, ``horizon``,
        ``image_frames``). E.g. ``{"cast_filtered_dataset": 1.0, "cast_counterfactual_dataset": 1.0}``.
        """
        found = {info.get("source", "") for info in store.infos}
        missing = [s for s in weights if s not in found]
        if missing:
            raise ValueError(
                f"{store.root}: sources {missing} not in the store; found {sorted(found)}"
            )
        return cls(
            [(WindowSampler(store, sources=[s], **window_kwargs), w) for s, w in weights.items()],
            generator=generator,
        )
