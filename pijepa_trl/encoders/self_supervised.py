"""Self-supervised training of the embedded learned encoder, from frames alone.

The loss sees only frames and their order within an episode: no poses, no
actions. It is a *soft temporal contrastive* loss. A batch holds every frame
of ``episodes_per_batch`` training episodes; for each frame ``i`` the model's
distribution over the other frames ``j`` of the batch is

    ``q_ij = softmax_j(-D(z_i, z_j) / tau)``,   ``D`` = the planner's cost
    (mean over tokens of the squared distance of LayerNormed tokens),

and its target is ``p_ij ∝ exp(-|t_i - t_j| / scale)`` over the frames of the
same episode (other episodes' frames get target 0, i.e. they are negatives).
Cross-entropy ``H(p, q)`` makes ``D`` grow linearly with the time between two
frames (``-D / tau ≈ -|dt| / scale + const``), so the planning cost becomes a
calibrated "steps apart" distance instead of an image difference whose size
depends on what is in view. Episodes of one NavWorld group start from the
same pose (and share their first frames): their frames are left out of each
other's softmax rather than counted as negatives. Mild photometric noise (brightness,
contrast, pixel noise) keeps the features off exact texture values.

Why not a library: this is a few lines of loss on top of torch; the trainer
is a plain AdamW loop. The shipped recipe (300 steps) took 489 s on 2 CPU
threads of a heavily loaded 2-core machine; the pooled variant took 208 s on a
quiet one.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pijepa_trl.configuration import RUNTIME, check_threads
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.encoders.frozen import IMAGENET_MEAN, IMAGENET_STD
from pijepa_trl.encoders.learned_encoder import (
    LearnedConvBackbone,
    LearnedEncoderConfig,
    save_backbone,
)
from pijepa_trl.encoders.resume import load_progress, resume_path, save_progress, settings_of
from pijepa_trl.navworld import ROBOT_RADIUS, renderer_of, world_of
from pijepa_trl.progress import progress_bar
from pijepa_trl.training.interrupt import StopRequests, TrainingInterrupted


@dataclass
class EncoderTrainingConfig:
    """How :func:`train_encoder` trains the embedded learned encoder."""

    steps: int = 300
    """Optimisation steps."""
    episodes_per_batch: int = 24
    """Episodes per batch; every frame of each is in the batch."""
    lr: float = 2e-3
    """AdamW learning rate (cosine decay after a short warm-up)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    scale: float = 2.0
    """Time scale (frames) of the soft targets exp(-|dt| / scale)."""
    tau: float = 0.05
    """Initial temperature of the distance logits (learned)."""
    noise: float = 0.03
    """Std of the photometric noise (brightness, contrast, pixels), in [0, 1] units."""
    max_shift: int = 0
    """Two views of each frame, shifted sideways by up to this many pixels each, count as
    the same instant (0: one view). A sideways shift is what a small turn of the camera
    does, so the cost learns to weigh where the robot is over small heading errors."""
    exploration: int = 0
    """Exploration sequences rendered per training world (0: the store's episodes only)."""
    exploration_length: int = 20
    """Frames per exploration sequence."""
    seed: int = 0
    """Seed of the batches, the noise, the exploration and the initial weights."""
    threads: int | None = field(default=None, metadata=RUNTIME)
    """torch CPU threads (None: torch's default); a resource, not a setting of the result."""
    ckpt_every: int = field(default=50, metadata=RUNTIME)
    """Steps between two writes of the training's progress to ``OUT.resume`` (0: only
    when a signal stops it); a resumed training ends with the same weights."""

    def __post_init__(self) -> None:
        for name in ("steps", "episodes_per_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, found {getattr(self, name)}")
        for name in ("lr", "scale", "tau"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, found {getattr(self, name)}")
        if self.noise < 0 or self.weight_decay < 0:
            raise ValueError(
                f"noise and weight_decay: expected >= 0, found {self.noise}, {self.weight_decay}"
            )
        for name in ("max_shift", "exploration", "ckpt_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, found {getattr(self, name)}")
        if self.exploration_length < 2:
            raise ValueError(
                f"exploration_length: expected >= 2 frames, found {self.exploration_length}"
            )
        check_threads(self.threads)


def pair_distances(tokens: torch.Tensor) -> torch.Tensor:
    """(B, B) planner costs between all pairs of LayerNormed tokens (B, n, d).

    ``D_ij = (1/n) sum_k ||z_ik - z_jk||^2 / d``: the planning cost divided by
    ``d`` so that it lies in [0, 4] whatever the width.
    """
    b, n, d = tokens.shape
    flat = tokens.reshape(b, n * d) / math.sqrt(n * d)  # (B, n*d), norm 1 per frame
    sq = flat.square().sum(-1)
    return (sq[:, None] + sq[None, :] - 2 * flat @ flat.T).clamp_min(0.0)  # (B, B)


def soft_temporal_loss(
    dist: torch.Tensor,
    episode: torch.Tensor,
    time: torch.Tensor,
    exclude: torch.Tensor,
    log_tau: torch.Tensor,
    scale: float,
) -> torch.Tensor:
    """Cross-entropy between soft temporal targets and softmax(-dist / tau), per frame.

    Args:
        dist: (B, B) pairwise distances.
        episode, time: (B,) episode index and frame index of each frame.
        exclude: (B, B) bool, pairs left out of the softmax (besides the diagonal).
        log_tau: scalar, log temperature.
        scale: time scale of the targets (frames).
    """
    same = episode[:, None] == episode[None, :]  # (B, B)
    eye = torch.eye(len(dist), dtype=torch.bool, device=dist.device)
    out = eye | (exclude & ~same)
    logits = (-dist / log_tau.exp()).masked_fill(out, -math.inf)
    dt = (time[:, None] - time[None, :]).abs().float()
    target_logits = (-dt / scale).masked_fill(~same | eye, -math.inf)
    target = target_logits.softmax(-1)  # (B, B)
    log_q = logits.log_softmax(-1)
    return -(target * log_q.masked_fill(out, 0.0)).sum(-1).mean()


def exploration_poses(world, sequences: int, length: int, rng: np.random.Generator) -> np.ndarray:
    """(sequences, length, 3) poses of a wandering robot in ``world``.

    Each step either turns in place by 0.06-0.2 rad or moves 0.08-0.25 m ahead
    (turning away when blocked), so the sequences hold the rotations on the spot
    and the mixed moves that expert episodes lack. Only the *frames* at these
    poses, and their order, reach the loss.
    """
    rows, cols = world.grid.shape
    out = np.empty((sequences, length, 3))
    for s in range(sequences):
        while True:
            xy = np.array([rng.uniform(0, cols), rng.uniform(0, rows)])
            if world.is_free(xy, ROBOT_RADIUS)[0]:
                break
        yaw, turn_sign = rng.uniform(-np.pi, np.pi), rng.choice([-1.0, 1.0])
        for t in range(length):
            out[s, t] = (*xy, yaw)
            if rng.uniform() < 0.1:
                turn_sign = -turn_sign
            ahead = xy + rng.uniform(0.08, 0.25) * np.array([np.cos(yaw), np.sin(yaw)])
            if rng.uniform() < 0.5 and world.segment_free(xy, ahead, ROBOT_RADIUS):
                xy = ahead
            else:
                yaw = yaw + turn_sign * rng.uniform(0.06, 0.2)
    return out


class _TrainFrames:
    """The training split's frames in memory, with episode/time/group indices.

    Episodes of the store come first; ``exploration`` sequences per training
    world (rendered with the store's camera) follow, each its own group.
    """

    def __init__(
        self,
        store,
        split: str = "train",
        *,
        image_size: tuple[int, int] | None = None,
        exploration: int = 0,
        length: int = 20,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.image_size = None if image_size is None else tuple(image_size)
        self.frames, self.episode, self.time, self.group = [], [], [], []
        self.spans: list[tuple[int, int]] = []
        groups: dict = {}  # group name -> id
        worlds: dict = {}
        for index in store.indices(split):
            keep = np.nonzero(~np.asarray(store.placeholder(index)))[0]
            if len(keep) < 2:
                continue
            meta = store.info(index).get("metadata", {})
            if "world_seed" in meta:
                worlds.setdefault(int(meta["world_seed"]), meta)
            gid = groups.setdefault(meta.get("group", f"episode-{index}"), len(groups))
            self._add(np.asarray(store.pixels(index))[keep], keep, gid)
        if exploration and worlds:
            rng = rng or np.random.default_rng(0)
            group = len(groups)  # each exploration sequence is a group of its own
            for _, meta in sorted(worlds.items()):
                world = world_of(meta)
                poses = exploration_poses(world, exploration, length, rng)
                for frames in renderer_of(meta).render(world, poses):  # (length, H, W, 3)
                    self._add(frames, np.arange(length), group)
                    group += 1
        if not self.spans:
            raise ValueError(f"{store.root}: no {split!r} episode with >= 2 real frames")
        self.frames = torch.from_numpy(np.concatenate(self.frames))  # (F, H, W, 3) uint8
        self.episode, self.time, self.group = (
            torch.from_numpy(np.concatenate(v)) for v in (self.episode, self.time, self.group)
        )

    def _add(self, frames: np.ndarray, times: np.ndarray, group: int) -> None:
        start = self.spans[-1][1] if self.spans else 0
        self.frames.append(self._sized(frames))
        self.episode.append(np.full(len(times), len(self.spans)))
        self.time.append(np.asarray(times))
        self.group.append(np.full(len(times), group))
        self.spans.append((start, start + len(times)))

    def _sized(self, frames: np.ndarray) -> np.ndarray:
        """(T, H, W, 3) uint8 frames at ``image_size`` (as :func:`_preprocess` resizes them),
        so that episodes of several image sizes (stores of several datasets) fit one array."""
        if self.image_size is None or tuple(frames.shape[1:3]) == self.image_size:
            return frames
        x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
        x = F.interpolate(
            x, size=self.image_size, mode="bilinear", antialias=True, align_corners=False
        )
        return x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()

    def batch(self, episodes: int, generator: torch.Generator) -> torch.Tensor:
        pick = torch.randperm(len(self.spans), generator=generator)[:episodes]
        return torch.cat([torch.arange(*self.spans[int(i)]) for i in pick])  # (B,) frame rows


def shift_sideways(x: torch.Tensor, max_shift: int, generator) -> torch.Tensor:
    """(B, C, H, W) images each shifted by a uniform integer in [-max_shift, max_shift] columns
    (edge columns repeated)."""
    if max_shift <= 0:
        return x
    b, _, _, w = x.shape
    shift = torch.randint(-max_shift, max_shift + 1, (b, 1), generator=generator)
    cols = (torch.arange(w)[None] - shift).clamp(0, w - 1)  # (B, W) source column
    index = cols[:, None, None, :].expand_as(x)
    return x.gather(-1, index)


def _preprocess(
    frames: torch.Tensor, image_size, noise: float, generator, max_shift: int = 0
) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> normalised (B, 3, h, w), with photometric noise when noise > 0."""
    x = frames.permute(0, 3, 1, 2).float().div(255.0)
    if tuple(x.shape[-2:]) != tuple(image_size):
        x = F.interpolate(x, size=image_size, mode="bilinear", antialias=True, align_corners=False)
    x = shift_sideways(x, max_shift, generator)
    if noise > 0:
        b = x.shape[0]
        gain = 1 + noise * torch.randn(b, 1, 1, 1, generator=generator)
        bias = noise * torch.randn(b, 1, 1, 1, generator=generator)
        x = (x * gain + bias + noise * torch.randn(x.shape, generator=generator)).clamp(0, 1)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def train_encoder(
    store,
    out,
    *,
    config: EncoderTrainingConfig | None = None,
    encoder_config: LearnedEncoderConfig | None = None,
    progress: bool = True,
    command: str | None = None,
) -> dict:
    """Train the learned encoder on ``store``'s train split; write ``out`` (a .pt file).

    A training stopped by Ctrl-C or SIGTERM writes its progress to ``OUT.resume``
    (:mod:`pijepa_trl.encoders.resume`) and raises
    :class:`~pijepa_trl.training.interrupt.TrainingInterrupted`; called again with the
    same settings it resumes there and writes the weights an uninterrupted run writes.

    Returns a summary dict (final loss, temperature, seconds, frames).
    """
    config = config or EncoderTrainingConfig()
    encoder_config = encoder_config or LearnedEncoderConfig()
    if not isinstance(store, EpisodeStore):
        store = EpisodeStore(store)
    settings = settings_of(config, encoder_config, store.root)
    saved = load_progress(out, config, encoder_config, store.root)  # before any work
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    data = _TrainFrames(
        store,
        image_size=encoder_config.image_size,
        exploration=config.exploration,
        length=config.exploration_length,
        rng=np.random.default_rng(config.seed),
    )
    model = LearnedConvBackbone(config=encoder_config)
    log_tau = torch.nn.Parameter(torch.tensor(math.log(config.tau)))
    opt = torch.optim.AdamW(
        [*model.parameters(), log_tau], lr=config.lr, weight_decay=config.weight_decay
    )
    warmup = max(1, config.steps // 20)

    def lr_at(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, config.steps - warmup)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    losses: list[float] = []
    step, seconds_before = 0, 0.0
    if saved is not None:
        model.load_state_dict(saved["model"])
        with torch.no_grad():
            log_tau.copy_(saved["log_tau"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        gen.set_state(saved["generator"])
        torch.set_rng_state(saved["torch"])
        losses, step, seconds_before = list(saved["losses"]), saved["step"], saved["seconds"]
    t0 = time.perf_counter()

    def keep_progress() -> Path:
        state = {
            "step": step,
            "model": {k: v.detach().clone() for k, v in model.state_dict().items()},
            "log_tau": log_tau.detach().clone(),
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "generator": gen.get_state(),
            "torch": torch.get_rng_state(),
            "losses": losses,
            "seconds": seconds_before + time.perf_counter() - t0,
        }
        return save_progress(out, state, settings)

    bar = progress_bar(total=config.steps, initial=step, desc="train-encoder", disable=not progress)
    try:
        with StopRequests() as signals:
            while step < config.steps:
                losses.append(_encoder_step(model, log_tau, opt, data, gen, config, encoder_config))
                sched.step()
                step += 1
                bar.update()
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
                if signals.requested:
                    raise TrainingInterrupted(
                        f"stopped by a signal at step {step} of {config.steps}; its progress "
                        f"is in {keep_progress()}; the same command resumes from it"
                    )
                if config.ckpt_every and step % config.ckpt_every == 0 and step < config.steps:
                    keep_progress()
    finally:
        bar.close()
    summary = {
        "loss": float(np.mean(losses[-20:])),
        "tau": float(log_tau.detach().exp()),
        "seconds": seconds_before + time.perf_counter() - t0,
        "frames": int(len(data.frames)),
        "training": asdict(config),
        "command": command,
        "store": str(store.root),
    }
    save_backbone(out, model.eval(), summary)
    resume_path(out).unlink(missing_ok=True)  # after the weights: a stop between keeps both
    return summary


def _encoder_step(model, log_tau, opt, data, gen, config, encoder_config) -> float:
    """One optimisation step on a fresh batch of episodes; returns its loss."""
    rows = data.batch(config.episodes_per_batch, gen)
    if config.max_shift > 0:
        rows = torch.cat((rows, rows))  # two views of every frame, same instant
    x = _preprocess(
        data.frames[rows], encoder_config.image_size, config.noise, gen, config.max_shift
    )
    tokens = F.layer_norm(model(x), (encoder_config.dim,))  # (B, n, d), as frozen
    group = data.group[rows]
    # episodes of one group share a start (and their first frames): their frames
    # are related in time in a way the targets do not know, so they are neither
    # positives nor negatives of each other
    exclude = (group[:, None] == group[None, :]) & (
        data.episode[rows][:, None] != data.episode[rows][None, :]
    )
    loss = soft_temporal_loss(
        pair_distances(tokens),
        data.episode[rows],
        data.time[rows],
        exclude,
        log_tau,
        config.scale,
    )
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.detach())
