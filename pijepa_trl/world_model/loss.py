"""World-model training loss: the multi-step rollout loss (eq. wm_loss), optionally + a teacher-forced one-step loss."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from pijepa_trl import keys
from pijepa_trl.compiling import CompiledOrEager
from pijepa_trl.world_model.predictor import FrameCausalPredictor


@dataclass
class WorldModelLossConfig:
    """Which terms :class:`WorldModelLoss` computes and how.

    Example:
        >>> WorldModelLossConfig(context=3, rollout_steps=4).min_frames
        7
        >>> WorldModelLossConfig(bptt=0)
        Traceback (most recent call last):
        ...
        ValueError: bptt: expected None or a positive int, found 0
    """

    context: int = 3
    """Ground-truth frames the rollout starts from (use the predictor's window w, as in planning)."""
    rollout_steps: int = 4
    """K_roll: autoregressive steps of the rollout loss (eq. wm_loss)."""
    bptt: int | None = None
    """Truncation length of backpropagation through the unroll (None: through all of it)."""
    one_step_weight: float = 0.0
    """Weight of a teacher-forced one-step loss over every frame of the window. It is not in
    the paper's eq. wm_loss, so 0 (off) by default; > 0 adds it (about 40% more compute
    per window)."""
    rollout_weight: float = 1.0
    """Weight of the rollout loss (0 disables it)."""

    def __post_init__(self) -> None:
        for name in ("context", "rollout_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: expected a positive int, found {v!r}")
        if self.bptt is not None and (not isinstance(self.bptt, int) or self.bptt < 1):
            raise ValueError(f"bptt: expected None or a positive int, found {self.bptt!r}")
        for name in ("one_step_weight", "rollout_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, found {getattr(self, name)!r}")
        if self.one_step_weight == 0 and self.rollout_weight == 0:
            raise ValueError("one_step_weight and rollout_weight are both 0: nothing to train")

    @property
    def min_frames(self) -> int:
        """Frames a training window needs: ``context + rollout_steps``."""
        return self.context + self.rollout_steps


class WorldModelLoss(LossModule):
    """K_roll-step rollout MSE with truncated BPTT (eq. wm_loss), + an optional one-step MSE.

    Reads a window of ``T >= context + rollout_steps`` frames, ``latent``
    (B, T, n, d), and the ``T - 1`` actions taken at its frames, ``action``
    (B, T-1, A) (normalised local frame). A shorter window raises a
    ``ValueError``: the loss never silently degrades to fewer rollout steps.

    * ``loss_one_step`` (only when ``one_step_weight > 0``): every frame predicted
      from the ground-truth frames before it (one parallel pass, frame-causal
      mask), averaged over the T-1 predictions.
    * ``loss_rollout``: eq. wm_loss: the predictor is unrolled for K_roll steps
      from the first ``context`` ground-truth frames, feeding back its own
      predictions (KV cached), and the per-step errors are SUMMED over k as in
      the paper. Gradients flow through the unroll, cut every ``bptt`` steps.

    Squared errors are averaged over tokens, dimensions and batch (the paper's
    squared L2 norm divided by the constant n*d). Also returned (no gradient):
    ``rollout_mse`` (K_roll,) per-step errors and ``copy_mse`` (K_roll,) of the
    copy-the-last-context-frame baseline.

    With ``compile=True`` the terms' arithmetic, forward and backward, runs
    through ``torch.compile(backend=backend)`` (a name or a backend callable). The
    input checks stay eager, and a failed compilation warns and trains on eagerly;
    see ``WorldModelTrainingConfig.compile`` for what it buys.

    Example:
        >>> from pijepa_trl.world_model import PredictorConfig, FrameCausalPredictor
        >>> pred = FrameCausalPredictor(config=PredictorConfig(num_tokens=2, token_dim=4, width=8, depth=1, heads=2, window=2, action_hidden=8))
        >>> loss = WorldModelLoss(predictor=pred, config=WorldModelLossConfig(context=2, rollout_steps=3, one_step_weight=1.0))
        >>> td = TensorDict({"latent": torch.randn(5, 5, 2, 4), "action": torch.randn(5, 4, 4)}, [5])
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_one_step', 'loss_rollout']
    """

    @dataclass
    class _AcceptedKeys:
        """Input keys: the frames' latent tokens and the actions taken at them."""

        latent: str = keys.LATENT
        action: str = keys.ACTION

    default_keys = _AcceptedKeys

    def __init__(
        self,
        *,
        predictor: FrameCausalPredictor,
        config: WorldModelLossConfig,
        compile: bool = False,
        backend="inductor",
    ) -> None:
        super().__init__()
        if not isinstance(config, WorldModelLossConfig):
            raise TypeError(
                f"config: expected a WorldModelLossConfig, found {type(config).__name__}"
            )
        self.predictor = predictor
        self.config = config
        # The input checks stay eager (a finiteness check branches on data); the
        # arithmetic, forward and backward, goes through torch.compile when asked.
        self._terms = (
            CompiledOrEager(
                self._loss_terms,
                what="compile",
                fallback="the world model trains with the eager loss",
                backend=backend,
            )
            if compile
            else self._loss_terms
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _read(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        cfg, pcfg = self.config, self.predictor.config
        z = td.get(self.tensor_keys.latent)
        a = td.get(self.tensor_keys.action)
        if z.ndim != 4:
            raise ValueError(
                f"{self.tensor_keys.latent}: expected a window of shape (B, T, n, d), found {tuple(z.shape)}"
            )
        B, T = z.shape[:2]
        if cfg.min_frames > T:
            raise ValueError(
                f"{self.tensor_keys.latent}: windows of {T} frames are too short for context={cfg.context} "
                f"+ rollout_steps={cfg.rollout_steps}; sample windows of at least {cfg.min_frames} frames "
                "(no silent fallback to fewer rollout steps)"
            )
        if tuple(a.shape) != (B, T - 1, pcfg.action_dim):
            raise ValueError(
                f"{self.tensor_keys.action}: expected the {T - 1} actions taken at the window's frames, "
                f"shape {(B, T - 1, pcfg.action_dim)}, found {tuple(a.shape)}"
            )
        return z, a

    def _teacher_forced(
        self, z: torch.Tensor, a: torch.Tensor, frames: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Teacher-forced predictions of frames 1..frames and every frame's KV (one parallel pass)."""
        p = self.predictor
        empty = p.empty_cache(z.shape[0], device=z.device, dtype=z.dtype)
        return p._forward(z[:, :frames], a[:, :frames], empty, keep_all=True)

    def rollout_predictions(
        self,
        z: torch.Tensor,
        a: torch.Tensor,
        teacher_forced: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> list[torch.Tensor]:
        """The K_roll rollout predictions (each (B, n, d)), graph kept as the loss uses it.

        The first prediction and the cache of the context are the teacher-forced
        pass's (identical computations, by frame causality), so only steps 2..K
        run again; ``teacher_forced`` passes that pass in when already computed.
        """
        cfg, w, n = self.config, self.predictor.config.window, self.predictor.config.num_tokens
        c, K = cfg.context, cfg.rollout_steps
        tf, kv = teacher_forced if teacher_forced is not None else self._teacher_forced(z, a, c)
        first = tf[:, c - 1]  # (B, n, d) prediction of frame c
        lo = max(0, c - (w - 1)) * n
        cache = kv[..., lo : c * n, :]  # (B, depth, 2, h, min(c, w-1)*n, Dh): frames up to c-1
        rest = self.predictor.iter_rollout(
            first, a[:, c : c - 1 + K], cache, bptt=cfg.bptt, first_step=1
        )
        return [first, *rest]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Loss terms of one batch of windows (see the class docstring)."""
        z, a = self._read(tensordict)
        self.predictor._check(
            z[:, 1:], a, lat_name=self.tensor_keys.latent, act_name=self.tensor_keys.action
        )
        return TensorDict(self._terms(z, a), [])

    def _loss_terms(self, z: torch.Tensor, a: torch.Tensor) -> dict[str, torch.Tensor]:
        """The loss terms of checked windows z (B, T, n, d), a (B, T-1, A)."""
        cfg = self.config
        c, K = cfg.context, cfg.rollout_steps
        out = {}
        T = z.shape[1]
        tf = self._teacher_forced(z, a, T - 1 if cfg.one_step_weight > 0 else c)
        if cfg.one_step_weight > 0:
            # (B, T-1, n, d) predicts frames 1..T-1
            out["loss_one_step"] = cfg.one_step_weight * (tf[0] - z[:, 1:]).pow(2).mean()
        if cfg.rollout_weight > 0:
            preds = torch.stack(self.rollout_predictions(z, a, tf), dim=1)  # (B, K, n, d)
            target = z[:, c : c + K]  # (B, K, n, d)
            per_step = (preds - target).pow(2).mean(dim=(0, 2, 3))  # (K,)
            out["loss_rollout"] = cfg.rollout_weight * per_step.sum()
            out["rollout_mse"] = per_step.detach()
        copy = z[:, c - 1 : c].expand(-1, K, -1, -1)  # (B, K, n, d)
        out["copy_mse"] = (copy - z[:, c : c + K]).pow(2).mean(dim=(0, 2, 3)).detach()
        return out
