"""Learning-rate schedule: linear warm-up then cosine decay."""

from __future__ import annotations

import math


def warmup_cosine(step: int, *, total: int, warmup: int, min_ratio: float) -> float:
    """Multiplier of the peak learning rate at optimisation ``step`` (0-based).

    Linear warm-up over ``warmup`` steps (from ``1 / warmup`` to 1), then cosine
    decay from 1 to ``min_ratio`` at ``total``.

    Example:
        >>> [round(warmup_cosine(s, total=10, warmup=2, min_ratio=0.0), 3) for s in (0, 1, 2, 6, 10)]
        [0.5, 1.0, 1.0, 0.5, 0.0]
    """
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    decay_steps = max(total - warmup, 1)
    progress = min(max(step - warmup, 0) / decay_steps, 1.0)
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
