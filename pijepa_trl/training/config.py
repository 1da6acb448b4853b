"""Configuration of the shared trainer."""

from __future__ import annotations

from dataclasses import dataclass

LOGGERS = ("csv", "tensorboard", "none")


@dataclass
class TrainerConfig:
    """Hyper-parameters of :class:`~pijepa_trl.training.Trainer`.

    Example:
        >>> TrainerConfig(steps=10, batch_size=4).warmup_steps
        0
        >>> TrainerConfig(steps=0)
        Traceback (most recent call last):
        ...
        ValueError: steps: expected a positive int, found 0
    """

    steps: int = 1000
    """Total number of optimisation steps."""
    batch_size: int = 64
    """GLOBAL batch size returned by ``sample_batch``; each DDP rank trains on its shard."""
    lr: float = 3e-4
    """Peak learning rate (reached after warm-up)."""
    weight_decay: float = 0.01
    """AdamW weight decay, applied to matrices only (not biases, norms, 1-d parameters)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas."""
    warmup_steps: int = 0
    """Linear warm-up steps from 0 to ``lr``."""
    min_lr_ratio: float = 0.1
    """Cosine decay floor as a fraction of ``lr``."""
    grad_clip: float | None = 1.0
    """Max global gradient norm; None disables clipping."""
    log_every: int = 50
    """Log training scalars every this many steps."""
    eval_every: int = 0
    """Run ``evaluate`` every this many steps (0: only at the end)."""
    ckpt_every: int = 0
    """Write the resumable checkpoint every this many steps (0: only at the end)."""
    out_dir: str | None = None
    """Folder for ``checkpoint.pt`` and logs; None writes nothing."""
    seed: int = 0
    """Seed of the sampling generator and of torch's global RNG."""
    device: str = "cpu"
    """Device the model and batches are moved to."""
    logger: str = "csv"
    """One of ``"csv"``, ``"tensorboard"``, ``"none"`` (torchrl loggers under ``out_dir/logs``)."""
    exp_name: str = "train"
    """Experiment name used by the logger."""
    progress: bool = True
    """Show a tqdm progress bar (rank 0 only)."""
    resume: bool = True
    """Resume from ``out_dir/checkpoint.pt`` when it exists."""
    stop_after: int | None = None
    """Stop (after checkpointing) once this step is reached, without changing the schedule
    (used to split a run in parts; None runs to ``steps``)."""

    def __post_init__(self) -> None:
        def positive(name: str, allow_zero: bool = False) -> None:
            v = getattr(self, name)
            ok = (
                isinstance(v, int) and not isinstance(v, bool) and (v >= 0 if allow_zero else v > 0)
            )
            if not ok:
                kind = "a non-negative" if allow_zero else "a positive"
                raise ValueError(f"{name}: expected {kind} int, found {v!r}")

        positive("steps")
        positive("batch_size")
        for name in ("warmup_steps", "log_every", "eval_every", "ckpt_every"):
            positive(name, allow_zero=True)
        if self.log_every == 0:
            raise ValueError("log_every: expected a positive int, found 0")
        if not self.lr > 0:
            raise ValueError(f"lr: expected > 0, found {self.lr!r}")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay: expected >= 0, found {self.weight_decay!r}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"min_lr_ratio: expected in [0, 1], found {self.min_lr_ratio!r}")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ValueError(f"grad_clip: expected > 0 or None, found {self.grad_clip!r}")
        if self.warmup_steps > self.steps:
            raise ValueError(
                f"warmup_steps: expected <= steps ({self.steps}), found {self.warmup_steps}"
            )
        if self.logger not in LOGGERS:
            raise ValueError(f"logger: expected one of {LOGGERS}, found {self.logger!r}")
        if self.stop_after is not None and not 0 < self.stop_after <= self.steps:
            raise ValueError(
                f"stop_after: expected None or in [1, steps={self.steps}], found {self.stop_after!r}"
            )
        self.betas = tuple(float(b) for b in self.betas)

    @classmethod
    def from_cli(cls, args, **overrides) -> TrainerConfig:
        """Build from the optimisation flags the training subcommands share.

        Reads ``steps, batch_size, lr, weight_decay, warmup_steps, grad_clip,
        log_every, eval_every, ckpt_every, out, seed, device, logger`` from
        ``args`` (warm-up capped at ``steps``); ``overrides`` set the rest.
        """
        return cls(
            steps=args.steps,
            batch_size=args.batch_size,
            lr=args.lr,
            weight_decay=args.weight_decay,
            warmup_steps=min(args.warmup_steps, args.steps),
            grad_clip=args.grad_clip,
            log_every=args.log_every,
            eval_every=args.eval_every,
            ckpt_every=args.ckpt_every,
            out_dir=args.out,
            seed=args.seed,
            device=args.device,
            logger=args.logger,
            **overrides,
        )
