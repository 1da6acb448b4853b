"""Instruction following on NavWorld, and open-loop ATE of the policy's mean chunk.

``instruction_following_report`` takes the validation starts that carry
counterfactual instruction pairs (episode groups with at least two different
behaviours from one start), samples N_pi chunks for each episode's
instruction, integrates them from the start pose and asks the NavWorld
checker whether they do what the instruction says. A row per behaviour gives
``n`` (cases: a start and one paraphrase of its instruction) and ``accuracy``
(fraction of sampled chunks that follow). Beside it, the same checker scores
driving straight ahead from each start: ``straight_accuracy`` is how often
that alone follows, and ``turn_accuracy`` the policy's accuracy on the
``turn_n`` cases where it does not, i.e. where following takes more than
going on (a wall that ends within the chunk, say). An accuracy no better than
``straight_accuracy`` with a low ``turn_accuracy`` is a policy that does not
read the scene. ``examples/plan_cast.py`` writes the rows as ``instruction_following.csv``
with :func:`write_instruction_following_csv`.

``input_reliance`` asks how much the policy's diffusion loss on held-out
windows rises when each window's latents, or its instruction, are swapped with
another window's (the same noise throughout): a policy whose loss does not
move when the frames are swapped does not look at them.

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
from pijepa_trl.metrics import aggregate, grouped_bootstrap_interval, trajectory_errors
from pijepa_trl.navworld.checker import follows_instruction
from pijepa_trl.navworld.world import world_of
from pijepa_trl.policy.data import (
    COUNTERFACTUAL,
    ORIGINAL,
    PolicyBatchSampler,
    instruction_start,
    observation_latents,
)
from pijepa_trl.policy.loss import DiffusionPolicyLoss
from pijepa_trl.policy.train import mean_forward_step

#: Columns of ``instruction_following.csv``.
CSV_COLUMNS = (
    "behaviour",
    "n",
    "accuracy",
    "straight_accuracy",
    "turn_n",
    "turn_accuracy",
    "episodes",
    "accuracy_low",
    "accuracy_high",
)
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
    straight_accuracy: float | None = None
    """Fraction of cases where driving straight ahead (the train split's mean speed) follows."""
    turn_n: int | None = None
    """Cases where driving straight ahead does not follow."""
    turn_accuracy: float | None = None
    """``accuracy`` over those ``turn_n`` cases (None when there are none)."""
    episodes: int | None = None
    """Distinct episodes (a start and its instruction) among the ``n`` cases; the cases of
    one episode are the paraphrases of its instruction."""
    accuracy_low: float | None = None
    """Lower end of the 95% bootstrap interval of ``accuracy``, resampling whole episodes (the
    paraphrases of one instruction from one start are not independent cases)."""
    accuracy_high: float | None = None
    """Upper end of that interval."""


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
    forward_step: float | None = None,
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
        forward_step: metres per step of the straight-ahead baseline (default: the
            checkpoint's ``mean_forward_step``, else the store's train-split mean).

    Returns:
        Rows sorted by behaviour (then ``"all"``).
    """
    if checker is None:
        worlds = _Worlds()

        def checker(info, start_pose, poses):
            meta = info.get("metadata", {})
            return follows_instruction(info, start_pose, poses, world=worlds(meta))

    generator = generator if generator is not None else torch.Generator().manual_seed(0)
    horizon = policy.policy.config.horizon
    straight = _straight_chunk(policy, store, horizon, forward_step)  # (H, 4)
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
    per_straight: dict[str, list[bool]] = defaultdict(list)
    per_episode: dict[str, list[int]] = defaultdict(list)  # each case's episode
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
            per_episode[behaviour].append(ep)
            per_mean[behaviour].append(float(checker(info, start.numpy(), mean_poses[1:].numpy())))
            ahead = actions_to_poses(straight, "start", start=start, circle_tol=None)  # (H+1, 3)
            per_straight[behaviour].append(bool(checker(info, start.numpy(), ahead[1:].numpy())))
    groups = sorted(per_sample)
    tables = (per_sample, per_mean, per_straight, per_episode)
    rows = [_row(b, *(d[b] for d in tables)) for b in groups]
    if include_all:
        rows.append(_row("all", *([x for b in groups for x in d[b]] for d in tables)))
    return rows


def _row(behaviour: str, sample_acc, mean_ok, straight_ok, episodes) -> InstructionFollowingRow:
    """One behaviour's row from its cases' sample accuracies, mean-chunk and straight-ahead
    checks and episodes; the interval resamples episodes, with its own fixed seed."""
    turn = [acc for acc, ok in zip(sample_acc, straight_ok) if not ok]
    _, low, high = grouped_bootstrap_interval(
        torch.tensor(sample_acc),
        torch.tensor(episodes),
        generator=torch.Generator().manual_seed(0),
    )
    return InstructionFollowingRow(
        behaviour,
        len(sample_acc),
        float(np.mean(sample_acc)),
        float(np.mean(mean_ok)),
        straight_accuracy=float(np.mean(straight_ok)),
        turn_n=len(turn),
        turn_accuracy=float(np.mean(turn)) if turn else None,
        episodes=len(set(episodes)),
        accuracy_low=low,
        accuracy_high=high,
    )


def _straight_chunk(policy, store: EpisodeStore, horizon: int, forward_step) -> torch.Tensor:
    """(H, 4) float64 start-frame chunk driving straight ahead at ``forward_step`` m/step
    (default: the checkpoint's ``mean_forward_step``, else the train split's mean)."""
    if forward_step is None:
        forward_step = (getattr(policy, "extras", None) or {}).get("mean_forward_step")
    if forward_step is None:
        forward_step = mean_forward_step(store, "train")
    chunk = torch.zeros(horizon, 4, dtype=torch.float64)
    chunk[:, 0], chunk[:, 3] = float(forward_step), 1.0  # (dx, dy, sin, cos) per step
    return chunk


def input_reliance(
    policy,
    store: EpisodeStore,
    cache,
    *,
    split: str = "val",
    batches: int = 4,
    batch_size: int = 256,
    repeats: int = 8,
    seed: int = 0,
) -> dict[str, float]:
    """The policy's diffusion loss on ``split`` windows, and with its inputs swapped between windows.

    Draws ``batches`` batches of the split's windows as training draws them (original and
    counterfactual segments with the checkpoint's dataset weights, a paraphrase per window), and scores each three times with
    the same noise: as drawn, with the latents permuted across the batch, and with the
    instructions permuted across the batch. A loss that rises little when the latents are
    swapped belongs to a policy that acts on the words alone (or to data whose chunks the
    words already decide: the synthetic test store's, say).

    Args:
        policy: an :class:`~pijepa_trl.policy.module.OctoPolicyModule` with a text encoder
            (goal-only policies have no instruction to swap: its figure equals the loss).
        store, cache: the episode store and its feature cache.
        split: where the windows come from.
        batches, batch_size: how many windows, in batches.
        repeats: noise draws per window.
        seed: windows, permutations and noise.

    Returns:
        ``{"loss", "loss_latents_swapped", "loss_instructions_swapped", "windows"}``.
    """
    net = policy.policy
    cfg = net.config
    trained = (getattr(policy, "extras", None) or {}).get("config") or {}  # its training config
    goal_only = bool(trained.get("goal_only", False))
    if policy.text_encoder is None and not goal_only:
        raise ValueError("input_reliance: the policy has no text encoder to encode instructions")
    sampler = PolicyBatchSampler(
        store=store,
        cache=cache,
        normalizer=policy.normalizer,
        text_encoder=policy.text_encoder,
        horizon=cfg.horizon,
        history=cfg.history,
        split=split,
        weights={
            ORIGINAL: trained.get("original_weight", 1.0),
            COUNTERFACTUAL: trained.get("counterfactual_weight", 1.0),
        },
        batch_size=batch_size,
        preload=False,
        goal_only=goal_only,
    )
    latent_key = keys.LATENT if cfg.history == 1 else keys.LATENT_CONTEXT
    draws = torch.Generator().manual_seed(seed)
    device = net.obs_proj.weight.device
    totals = {"loss": 0.0, "loss_latents_swapped": 0.0, "loss_instructions_swapped": 0.0}
    was_training = net.training
    net.eval()
    try:
        for _ in range(batches):
            batch = sampler(draws).to(device)
            perm = torch.randperm(batch.batch_size[0], generator=draws).to(device)
            noise_seed = int(torch.randint(1 << 30, (), generator=draws))
            swapped_latents = batch.clone()
            swapped_latents.set(latent_key, batch.get(latent_key)[perm])
            if keys.HISTORY_MASK in batch.keys(include_nested=True):
                swapped_latents.set(keys.HISTORY_MASK, batch.get(keys.HISTORY_MASK)[perm])
            swapped_text = batch.clone()
            for key in (keys.INSTRUCTION_TOKENS, keys.INSTRUCTION_MASK):
                swapped_text.set(key, batch.get(key)[perm])
            for name, td in (
                ("loss", batch),
                ("loss_latents_swapped", swapped_latents),
                ("loss_instructions_swapped", swapped_text),
            ):
                loss = DiffusionPolicyLoss(
                    policy=net,
                    repeats=repeats,
                    generator=torch.Generator(device=device).manual_seed(noise_seed),
                )
                with torch.no_grad():
                    totals[name] += float(loss(td)["loss_diffusion"]) / batches
    finally:
        net.train(was_training)
    return {**totals, "windows": batches * batch_size}


def instruction_following_csv(rows: Sequence[InstructionFollowingRow]) -> str:
    """The rows as CSV text with the columns of ``CSV_COLUMNS`` (an empty cell where a rate is None).

    Example:
        >>> row = InstructionFollowingRow("stop", 3, 2 / 3, 1.0, straight_accuracy=0.0, turn_n=3, turn_accuracy=2 / 3)
        >>> print(instruction_following_csv([row]), end="")
        behaviour,n,accuracy,straight_accuracy,turn_n,turn_accuracy,episodes,accuracy_low,accuracy_high
        stop,3,0.6667,0.0000,3,0.6667,,,
    """
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for r in rows:
        writer.writerow(
            [r.behaviour, r.n, _rate(r.accuracy), _rate(r.straight_accuracy)]
            + ["" if r.turn_n is None else r.turn_n, _rate(r.turn_accuracy)]
            + ["" if r.episodes is None else r.episodes, _rate(r.accuracy_low)]
            + [_rate(r.accuracy_high)]
        )
    return buf.getvalue()


def _rate(x: float | None) -> str:
    return "" if x is None else f"{x:.4f}"


def write_instruction_following_csv(
    path: str | os.PathLike, rows: Sequence[InstructionFollowingRow]
) -> None:
    """Write ``instruction_following.csv`` (the columns of ``CSV_COLUMNS``) atomically."""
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
    straight = _straight_chunk(policy, store, horizon, forward_step)  # (H, 4)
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
    straight_poses = actions_to_poses(straight, "start")[1:].expand_as(gt_poses)
    g = torch.Generator().manual_seed(seed)
    return {
        "policy": aggregate(trajectory_errors(pred_poses, gt_poses), generator=g),
        "straight": aggregate(trajectory_errors(straight_poses, gt_poses), generator=g),
    }
