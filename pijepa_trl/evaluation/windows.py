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
    instructed segment) only keep windows whose start frame ``o_t`` is at or
    after it, so the instruction given to a method describes the motion it is
    scored on. Datasets without that key (CAST, GNM) keep every window.

    Returns:
        (N, 2) ``(episode_index, start)``, N <= count.
    """
    every = eval_windows(
        store, split=split, context=context, horizon=horizon, count=1 << 30, seed=seed
    )
    first_ok = torch.tensor(
        [
            int((store.info(ep).get("metadata") or {}).get(INSTRUCTION_START, 0))
            for ep in every[:, 0].tolist()
        ],
        dtype=torch.long,
    )
    start_frame = every[:, 1] + context - 1
    kept = every[start_frame >= first_ok]
    if len(kept) == 0:
        raise ValueError(
            f"{store.root}: no {split!r} window of {context}+{horizon} frames starts inside "
            "an instructed segment"
        )
    if len(kept) <= count:
        return kept
    # Spread the choice across episodes: round robin over episodes in a seeded order.
    gen = torch.Generator().manual_seed(seed)
    episodes = kept[:, 0].unique()
    order = episodes[torch.randperm(len(episodes), generator=gen)]
    pools = {int(e): kept[kept[:, 0] == e] for e in order}
    pools = {e: w[torch.randperm(len(w), generator=gen)] for e, w in pools.items()}
    chosen, depth = [], 0
    while len(chosen) < count:
        for e in pools:
            if depth < len(pools[e]) and len(chosen) < count:
                chosen.append(pools[e][depth])
        depth += 1
    out = torch.stack(chosen)
    return out[torch.argsort(out[:, 0] * (1 << 20) + out[:, 1])]
