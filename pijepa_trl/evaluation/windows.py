"""Choice of the evaluation windows: uniform across episodes, inside the instructed segment."""

from __future__ import annotations

import torch

from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.windows import eval_windows

#: Episode metadata key of the first step the instruction describes (NavWorld's lead-in ends there).
INSTRUCTION_START = "instruction_start"


def instructed_eval_windows(
    store: EpisodeStore,
    *,
    split: str,
    context: int,
    horizon: int,
    count: int,
    seed: int,
) -> torch.Tensor:
    """Deterministic evaluation windows whose start frame lies where the instruction applies.

    Windows come from :func:`pijepa_trl.data.windows.eval_windows` (seeded,
    spread across episodes, never padded, no placeholder frame). Episodes whose
    metadata holds ``instruction_start`` (NavWorld's shared lead-in before the
    instructed segment) only keep windows whose start frame ``o_t`` (the last
    context frame) is at or after it, so the instruction given to a method
    describes the motion it is scored on. Datasets without that key (CAST,
    GNM) keep every window.

    Returns:
        (N, 2) ``(episode_index, start)``, N <= count.
    """

    def min_start(episode: int) -> int:
        meta = store.info(episode).get("metadata") or {}
        return int(meta.get(INSTRUCTION_START, 0)) - (context - 1)

    return eval_windows(
        store,
        split=split,
        context=context,
        horizon=horizon,
        count=count,
        seed=seed,
        min_start=min_start,
    )
