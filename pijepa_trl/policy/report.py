"""Instruction following on NavWorld, and open-loop ATE of the policy's mean chunk.

``instruction_following_report`` takes the validation starts that carry
counterfactual instruction pairs (episode groups with at least two different
behaviours from one start), samples N_pi chunks for each episode's
instruction, integrates them from the start pose and asks the NavWorld
checker whether they do what the instruction says. A row per behaviour gives
``n`` (cases: a start and one paraphrase of its instruction) and ``accuracy``
(fraction of sampled chunks that follow). ``examples/plan_cast.py`` writes the rows as ``instruction_following.csv``
with :func:`write_instruction_following_csv`.

``open_loop_ate`` compares the ATE XY Final (and every other error of
:func:`pijepa_trl.metrics.trajectory_errors`) of the mean chunk with a
constant "go straight" baseline at the train split's mean forward speed, on
seeded validation windows (docs/architecture.md, "Evaluation").
"""

from __future__ import annotations

import csv
import io
import os
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.windows import eval_windows, window_poses
from pijepa_trl.geometry import actions_to_poses, relative_poses
from pijepa_trl.io import atomic_write_text
from pijepa_trl.metrics import aggregate, trajectory_errors
from pijepa_trl.navworld.checker import follows_instruction
from pijepa_trl.navworld.world import world_of
from pijepa_trl.policy.data import instruction_start, observation_latents
from pijepa_trl.policy.train import mean_forward_step

#: Columns of ``instruction_following.csv``.
CSV_COLUMNS = ("behaviour", "n", "accuracy")
#: The behaviours that need neither a landmark nor a wall (the >= 85% target).
ATOMIC_BEHAVIOURS = ("forward", "turn_left", "turn_right", "adjust_left", "adjust_right", "stop")


@dataclass(frozen=True)
class InstructionFollowingRow:
    """One behaviour's result over ``n`` cases (start, instruction).

    ``accuracy`` is the fraction of the cases' sampled chunks (N_pi each) that follow.
    """

    behaviour: str
    n: int
    accuracy: float
    mean_chunk_accuracy: float
    """Fraction of starts whose MEAN chunk follows the instruction."""


def counterfactual_starts(store: EpisodeStore, split: str = "val") -> list[int]:
    """Episodes of ``split`` whose group holds at least two different behaviours.

    Example:
        >>> import tempfile
        >>> from pijepa_trl.data.episodes import Episode, write_episode
        >>> root = tempfile.mkdtemp()
        >>> for k, b in enumerate(["turn_left", "turn_right", "stop"]):
        ...     meta = {"group": 0 if k < 2 else 1, "behaviour": b}
        ...     _ = write_episode(root, Episode(f"e{k}", np.zeros((3, 2, 2, 3), np.uint8),
        ...                                     np.zeros((3, 3)), ["x"], split="val", metadata=meta))
        >>> counterfactual_starts(EpisodeStore(root))
        [0, 1]
    """
    groups: dict = defaultdict(list)
    for i in store.indices(split):
        meta = store.info(i).get("metadata", {}) or {}
        if "group" in meta and "behaviour" in meta:
            groups[meta["group"]].append(i)
    chosen = []
    for members in groups.values():
        behaviours = {store.info(i)["metadata"]["behaviour"] for i in members}
        if len(behaviours) >= 2:
            chosen.extend(members)
    return sorted(chosen)


def _observation_td(
    policy, store, cache, windows: torch.Tensor, instructions: list[str]
) -> TensorDict:
    cfg = policy.policy.config
    latent, mask = observation_latents(
        store.placeholder,
        cache.latent,
        windows,
        cfg.history,
        tokens_shape=(cfg.latent_tokens, cfg.latent_dim),
    )
    device = policy.policy.obs_proj.weight.device
    b = len(windows)
    td = TensorDict({}, batch_size=[b], device=device)
    if cfg.history == 1:
        td.set(keys.LATENT, latent[:, 0].to(device))
    else:
        td.set(keys.LATENT_CONTEXT, latent.to(device))
        td.set(keys.HISTORY_MASK, mask.to(device))
    td[keys.INSTRUCTION] = instructions
    return td


class _Worlds:
    """NavWorld worlds by seed, built once (wall following needs the walls)."""

    def __init__(self):
        self._worlds: dict = {}

    def __call__(self, meta: dict):
        if "world_seed" not in meta:
            return None
        return world_of(meta)


def instruction_following_report(
    policy,
    store: EpisodeStore,
    cache,
    *,
    split: str = "val",
    episodes: Sequence[int] | None = None,
    start_frame: int | None = None,
    batch_size: int = 64,
    generator: torch.Generator | None = None,
    checker: Callable | None = None,
    include_all: bool = True,
    all_instructions: bool = True,
) -> list[InstructionFollowingRow]:
    """Per behaviour, how often the policy's sampled chunks follow the given instruction.

    Args:
        policy: an :class:`~pijepa_trl.policy.module.OctoPolicyModule` with a text encoder.
        store: a NavWorld episode store (metadata ``behaviour``, ``group``, ...).
        cache: its feature cache.
        split: where the starts come from.
        episodes: evaluate these episodes (default :func:`counterfactual_starts`).
        start_frame: the frame of each episode the chunk starts from; default
            each episode's :func:`~pijepa_trl.policy.data.instruction_start`, the
            start pose shared by its counterfactual group.
        batch_size: cases per policy call.
        generator: noise source (default: seeded 0, so the report is reproducible).
        checker: ``(info, start_pose, poses) -> bool``; default the NavWorld checker.
        include_all: append a row ``"all"`` pooling every case.
        all_instructions: evaluate every stored paraphrase of each episode's
            instruction (one case each); False uses the first only.

    Returns:
        Rows sorted by behaviour (then ``"all"``).
    """
    if checker is None:
        worlds = _Worlds()

        def checker(info, start_pose, poses):
            meta = info.get("metadata", {})
            return follows_instruction(info, start_pose, poses, world=worlds(meta))

    generator = generator if generator is not None else torch.Generator().manual_seed(0)
    chosen = list(counterfactual_starts(store, split) if episodes is None else episodes)
    if not chosen:
        raise ValueError(
            f"{store.root}: no {split!r} episodes with counterfactual instruction pairs "
            "(groups of >= 2 behaviours sharing metadata 'group') to evaluate"
        )
    cases = []  # (episode, start frame, instruction)
    for ep in chosen:
        info = store.info(ep)
        t = instruction_start(info) if start_frame is None else int(start_frame)
        if not info["instructions"]:
            raise ValueError(f"episode {info['episode_id']!r}: empty instruction list")
        if not 0 <= t < info["length"]:
            raise ValueError(
                f"episode {info['episode_id']!r}: start frame {t} outside its {info['length']} steps"
            )
        texts = info["instructions"] if all_instructions else info["instructions"][:1]
        cases.extend((ep, t, text) for text in texts)
    per_sample: dict[str, list[float]] = defaultdict(list)
    per_mean: dict[str, list[float]] = defaultdict(list)
    for lo in range(0, len(cases), batch_size):
        batch = cases[lo : lo + batch_size]
        windows = torch.tensor([[ep, t] for ep, t, _ in batch], dtype=torch.long)
        td = _observation_td(policy, store, cache, windows, [text for _, _, text in batch])
        out = policy(td, generator=generator)
        chunks = out.get(keys.ACTION_CHUNKS).detach().cpu().double()  # (b, N, H, 4)
        mean = out.get(keys.ACTION_CHUNK_MEAN).detach().cpu().double()  # (b, H, 4)
        for row, (ep, t, _) in enumerate(batch):
            info = store.info(ep)
            start = torch.from_numpy(np.array(store.pose(ep)[t], dtype=np.float64))
            samples = actions_to_poses(
                chunks[row], "start", start=start, circle_tol=None
            )  # (N, H+1, 3)
            mean_poses = actions_to_poses(
                mean[row], "start", start=start, circle_tol=None
            )  # (H+1, 3)
            behaviour = info["metadata"]["behaviour"]
            ok = [bool(checker(info, start.numpy(), p[1:].numpy())) for p in samples]
            per_sample[behaviour].append(float(np.mean(ok)))
            per_mean[behaviour].append(float(checker(info, start.numpy(), mean_poses[1:].numpy())))
    rows = [
        InstructionFollowingRow(b, len(v), float(np.mean(v)), float(np.mean(per_mean[b])))
        for b, v in sorted(per_sample.items())
    ]
    if include_all:
        every = [x for v in per_sample.values() for x in v]
        every_mean = [x for v in per_mean.values() for x in v]
        rows.append(
            InstructionFollowingRow(
                "all", len(every), float(np.mean(every)), float(np.mean(every_mean))
            )
        )
    return rows


def instruction_following_csv(rows: Sequence[InstructionFollowingRow]) -> str:
    """The rows as CSV text with columns ``behaviour, n, accuracy``.

    Example:
        >>> print(instruction_following_csv([InstructionFollowingRow("stop", 3, 2 / 3, 1.0)]), end="")
        behaviour,n,accuracy
        stop,3,0.6667
    """
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for r in rows:
        writer.writerow([r.behaviour, r.n, f"{r.accuracy:.4f}"])
    return buf.getvalue()


def write_instruction_following_csv(
    path: str | os.PathLike, rows: Sequence[InstructionFollowingRow]
) -> None:
    """Write ``instruction_following.csv`` (columns ``behaviour, n, accuracy``) atomically."""
    atomic_write_text(path, instruction_following_csv(rows))


def open_loop_ate(
    policy,
    store: EpisodeStore,
    cache,
    *,
    split: str = "val",
    count: int = 256,
    seed: int = 0,
    forward_step: float | None = None,
    batch_size: int = 64,
    generator: torch.Generator | None = None,
    skip_prefix: bool = True,
) -> dict[str, dict[str, dict[str, float]]]:
    """Open-loop errors of the policy's mean chunk and of a constant "go straight" chunk.

    Windows come from :func:`pijepa_trl.data.windows.eval_windows` (seeded,
    spread across episodes, no placeholder frames); each window's instruction
    is its episode's first. The straight baseline moves ``forward_step``
    metres per step (default: the checkpoint's ``mean_forward_step``, the
    train split's mean). With ``skip_prefix`` no window starts inside an
    episode's shared prefix (before ``instruction_start``), whose motion the
    instruction does not describe.

    Returns:
        ``{"policy": aggregate(errors), "straight": aggregate(errors)}``, each
        ``{error_key: {"mean", "low", "high", "n"}}`` (see :func:`pijepa_trl.metrics.aggregate`).
    """
    horizon = policy.policy.config.horizon
    if forward_step is None:
        forward_step = (getattr(policy, "extras", None) or {}).get("mean_forward_step")
    if forward_step is None:
        forward_step = mean_forward_step(store, "train")
    generator = generator if generator is not None else torch.Generator().manual_seed(seed)
    first = (lambda i: instruction_start(store.info(i))) if skip_prefix else None
    windows = eval_windows(
        store, split=split, context=1, horizon=horizon, count=count, seed=seed, min_start=first
    )
    pred, gt = [], []
    for lo in range(0, len(windows), batch_size):
        w = windows[lo : lo + batch_size]
        texts = []
        for ep in w[:, 0].tolist():
            alts = store.info(ep)["instructions"]
            if not alts:
                raise ValueError(
                    f"episode {store.info(ep)['episode_id']!r}: empty instruction list"
                )
            texts.append(alts[0])
        out = policy(_observation_td(policy, store, cache, w, texts), generator=generator)
        mean = out.get(keys.ACTION_CHUNK_MEAN).detach().cpu().double()  # (b, H, 4)
        pred.append(actions_to_poses(mean, "start", circle_tol=None)[:, 1:])  # (b, H, 3)
        poses = window_poses(store, w, horizon + 1)  # (b, H+1, 3) world
        gt.append(relative_poses(poses[:, 1:], poses[:, 0]))  # (b, H, 3) start frame
    pred_poses, gt_poses = torch.cat(pred), torch.cat(gt)
    straight = torch.zeros(horizon, 4, dtype=torch.float64)
    straight[:, 0], straight[:, 3] = float(forward_step), 1.0
    straight_poses = actions_to_poses(straight, "start")[1:].expand_as(gt_poses)
    g = torch.Generator().manual_seed(seed)
    return {
        "policy": aggregate(trajectory_errors(pred_poses, gt_poses), generator=g),
        "straight": aggregate(trajectory_errors(straight_poses, gt_poses), generator=g),
    }
