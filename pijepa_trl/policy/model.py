"""The Octo-style language-conditioned diffusion policy network.

Frozen-encoder latent tokens (one frame or a short history) pass through a
learnable projection ``W_proj``; text-encoder tokens (16 by default) through
another; learned readout tokens are appended per step. The block-causal
transformer runs ONCE per observation; the diffusion head then samples N_pi
normalised action chunks from the last step's readout embedding in one
batched call.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from pijepa_trl.policy.diffusion import (
    DiffusionActionHead,
    DiffusionHeadConfig,
    Variance,
    check_dropout,
)
from pijepa_trl.policy.transformer import BlockCausalTransformer, TransformerConfig


@dataclass
class OctoPolicyConfig:
    """Everything that fixes the shapes of an :class:`OctoPolicy`."""

    latent_tokens: int
    """Observation tokens per frame n of the frozen encoder."""
    latent_dim: int
    """Width d of the frozen encoder's tokens."""
    text_dim: int
    """Width d_text of the text encoder's tokens."""
    text_tokens: int = 16
    """Language tokens L (the text encoder pads / truncates to this)."""
    history: int = 1
    """Observation steps w fed to the transformer (1 = current frame only)."""
    horizon: int = 8
    """Action chunk length H."""
    action_dim: int = 4
    """Action width A: (dx, dy, sin dpsi, cos dpsi)."""
    readout_tokens: int = 1
    """Readout tokens R per step."""
    obs_pool: int | None = None
    """Average-pool the n latent tokens to this many before projection (None = keep all)."""
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    """Transformer sizes."""
    head: DiffusionHeadConfig = field(default_factory=DiffusionHeadConfig)
    """Diffusion head sizes and schedule."""
    readout_regression: float = 0.0
    """Weight of an auxiliary training loss: the normalised target chunk regressed from the
    readout embedding by a small MLP (MSE), beside the diffusion loss; 0 builds no regressor.
    The epsilon loss barely depends on the observation (README, "What limits planning"):
    this direct target teaches the embedding what of the frames decides the chunk."""
    instruction_dropout: float = 0.0
    """Training only: the probability that a window's instruction is replaced by a learned
    null instruction, so that the policy also learns the chunks of a frame without words:
    what classifier-free guidance (``OctoPolicy.sample(guidance=...)``) steers away from.
    0 (Octo's) builds no null instruction."""

    def __post_init__(self) -> None:
        if isinstance(self.transformer, dict):
            self.transformer = TransformerConfig(**self.transformer)
        if isinstance(self.head, dict):
            self.head = DiffusionHeadConfig(**self.head)
        for name in (
            "latent_tokens",
            "latent_dim",
            "text_dim",
            "text_tokens",
            "history",
            "horizon",
            "action_dim",
            "readout_tokens",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(
                    f"OctoPolicyConfig.{name}: expected a positive int, found {value!r}"
                )
        if not self.readout_regression >= 0:
            raise ValueError(
                f"OctoPolicyConfig.readout_regression: expected >= 0, found {self.readout_regression!r}"
            )
        check_dropout(self.instruction_dropout, "OctoPolicyConfig.instruction_dropout")
        if self.obs_pool is not None and not 1 <= self.obs_pool <= self.latent_tokens:
            raise ValueError(
                f"OctoPolicyConfig.obs_pool: expected None or 1..latent_tokens ({self.latent_tokens}), "
                f"found {self.obs_pool}"
            )

    @property
    def obs_tokens(self) -> int:
        """Observation tokens per step after pooling."""
        return self.latent_tokens if self.obs_pool is None else self.obs_pool

    def to_dict(self) -> dict:
        """JSON-serialisable form (inverse: ``OctoPolicyConfig(**d)``)."""
        return asdict(self)

    @classmethod
    def embedded(
        cls, *, latent_tokens: int, latent_dim: int, text_dim: int, **overrides
    ) -> OctoPolicyConfig:
        """The small CPU default: 128-d, 4 layers, 4 heads; head 256 wide, 3 blocks."""
        base = dict(
            transformer=TransformerConfig(dim=128, depth=4, heads=4),
            head=DiffusionHeadConfig(hidden_dim=256, num_blocks=3),
        )
        base.update(overrides)
        return cls(latent_tokens=latent_tokens, latent_dim=latent_dim, text_dim=text_dim, **base)

    @classmethod
    def octo_small(
        cls, *, latent_tokens: int, latent_dim: int, text_dim: int, **overrides
    ) -> OctoPolicyConfig:
        """Octo-Small: 384-d, 12 layers, 6 heads; head 256 wide, 3 blocks (Octo's)."""
        base = dict(
            transformer=TransformerConfig.octo_small(),
            head=DiffusionHeadConfig(hidden_dim=256, num_blocks=3),
        )
        base.update(overrides)
        return cls(latent_tokens=latent_tokens, latent_dim=latent_dim, text_dim=text_dim, **base)


def _pool_tokens(x: torch.Tensor, out_tokens: int) -> torch.Tensor:
    """Average-pool (M, n, d) tokens to (M, out_tokens, d): 2-D when both counts are squares."""
    m, n, d = x.shape
    if out_tokens == n:
        return x
    side, out_side = math.isqrt(n), math.isqrt(out_tokens)
    if side * side == n and out_side * out_side == out_tokens:
        grid = x.transpose(1, 2).reshape(m, d, side, side)  # (M, d, s, s)
        pooled = F.adaptive_avg_pool2d(grid, out_side)  # (M, d, s', s')
        return pooled.flatten(2).transpose(1, 2)  # (M, out, d)
    return F.adaptive_avg_pool1d(x.transpose(1, 2), out_tokens).transpose(1, 2)  # (M, out, d)


class OctoPolicy(nn.Module):
    """Octo-style policy: projections, readouts, block-causal transformer, diffusion head.

    Works on NORMALISED action chunks; :class:`~pijepa_trl.policy.module.OctoPolicyModule`
    wraps it with the normaliser and the text encoder.

    Example:
        >>> cfg = OctoPolicyConfig(
        ...     latent_tokens=4, latent_dim=6, text_dim=5, text_tokens=3, horizon=2,
        ...     transformer=TransformerConfig(dim=8, depth=1, heads=2),
        ...     head=DiffusionHeadConfig(hidden_dim=8, num_blocks=1, diffusion_steps=4))
        >>> policy = OctoPolicy(config=cfg)
        >>> g = torch.Generator().manual_seed(0)
        >>> chunks = policy.sample(torch.zeros(3, 4, 6), torch.zeros(3, 3, 5), None, num_samples=2, generator=g)
        >>> tuple(chunks.shape)
        (3, 2, 2, 4)
    """

    def __init__(self, *, config: OctoPolicyConfig):
        super().__init__()
        self.config = config
        #: Drop trailing language tokens padded in every row (exact; faster on short instructions).
        self.trim_padding = True
        d = config.transformer.dim
        w, n, r, ll = config.history, config.obs_tokens, config.readout_tokens, config.text_tokens
        self.obs_proj = nn.Linear(config.latent_dim, d)
        self.text_proj = nn.Linear(config.text_dim, d)
        self.obs_pos = nn.Parameter(torch.randn(w, n, d) * 0.02)
        self.text_pos = nn.Parameter(torch.randn(ll, d) * 0.02)
        self.readout = nn.Parameter(torch.randn(w, r, d) * 0.02)
        self.transformer = BlockCausalTransformer(
            config=config.transformer, num_task=ll, num_steps=w, num_obs=n, num_readout=r
        )
        self.head = DiffusionActionHead(
            config=config.head, cond_dim=d, horizon=config.horizon, action_dim=config.action_dim
        )
        if config.instruction_dropout > 0:  # the null instruction's one token
            self.null_instruction = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        if config.readout_regression > 0:  # training only: sampling never reads it
            h = config.head.hidden_dim
            self.readout_regressor = nn.Sequential(
                nn.Linear(d, h), nn.GELU(), nn.Linear(h, config.horizon * config.action_dim)
            )

    # -- input checks --------------------------------------------------------------------------
    def _split_latent(self, latent: torch.Tensor) -> tuple[torch.Size, torch.Tensor]:
        """(*B, [w,] n, d) -> batch shape and (M, w, n, d)."""
        cfg = self.config
        layout = (
            f"(..., {cfg.latent_tokens}, {cfg.latent_dim})"
            if cfg.history == 1
            else f"(..., {cfg.history}, {cfg.latent_tokens}, {cfg.latent_dim})"
        )
        if not isinstance(latent, torch.Tensor):
            raise TypeError(
                f"latent: expected a torch.Tensor {layout}, found {type(latent).__name__}"
            )
        if latent.ndim < 2 or tuple(latent.shape[-2:]) != (cfg.latent_tokens, cfg.latent_dim):
            raise ValueError(
                f"latent: expected shape {layout} (tokens, dim of the encoder this policy was "
                f"built for), found shape {tuple(latent.shape)}"
            )
        if cfg.history == 1:
            batch = latent.shape[:-2]
            return batch, latent.reshape(-1, 1, cfg.latent_tokens, cfg.latent_dim)
        if latent.ndim < 3 or latent.shape[-3] != cfg.history:
            raise ValueError(
                f"latent: expected shape {layout} with a history of {cfg.history} frames, "
                f"found shape {tuple(latent.shape)}"
            )
        batch = latent.shape[:-3]
        return batch, latent.reshape(-1, cfg.history, cfg.latent_tokens, cfg.latent_dim)

    def _split_text(
        self, tokens: torch.Tensor, mask: torch.Tensor | None, batch: torch.Size
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        cfg = self.config
        layout = f"(..., {cfg.text_tokens}, {cfg.text_dim})"
        if not isinstance(tokens, torch.Tensor):
            raise TypeError(
                f"instruction_tokens: expected a torch.Tensor {layout}, found {type(tokens).__name__}"
            )
        if tokens.ndim < 2 or tuple(tokens.shape[-2:]) != (cfg.text_tokens, cfg.text_dim):
            raise ValueError(
                f"instruction_tokens: expected shape {layout}, found shape {tuple(tokens.shape)}"
            )
        m = math.prod(batch)
        try:
            tokens = tokens.expand(*batch, cfg.text_tokens, cfg.text_dim).reshape(
                m, cfg.text_tokens, -1
            )
        except RuntimeError:
            raise ValueError(
                f"instruction_tokens: batch shape {tuple(tokens.shape[:-2])} does not broadcast to "
                f"the latent's batch shape {tuple(batch)}"
            ) from None
        if mask is not None:
            if tuple(mask.shape[-1:]) != (cfg.text_tokens,):
                raise ValueError(
                    f"instruction_mask: expected shape (..., {cfg.text_tokens}), found {tuple(mask.shape)}"
                )
            mask = mask.bool().expand(*batch, cfg.text_tokens).reshape(m, cfg.text_tokens)
        return tokens, mask

    # -- forward parts -------------------------------------------------------------------------
    def embed(
        self,
        latent: torch.Tensor,
        instruction_tokens: torch.Tensor,
        instruction_mask: torch.Tensor | None = None,
        history_mask: torch.Tensor | None = None,
        null: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The readout embedding of the last step, the diffusion head's conditioning.

        Args:
            latent: (*B, n, d), or (*B, w, n, d) when ``config.history > 1``.
            instruction_tokens: (*B, L, d_text) (or broadcastable to the latent's batch).
            instruction_mask: (*B, L) bool, True for real tokens.
            history_mask: (*B, w) bool, False for padded history steps.
            null: (*B,) bool, True where the instruction is replaced by the learned null
                instruction (a policy built with ``instruction_dropout > 0``).

        Returns:
            (*B, d_model) embeddings.
        """
        cfg = self.config
        batch, lat = self._split_latent(latent)  # (M, w, n, d)
        tokens, mask = self._split_text(instruction_tokens, instruction_mask, batch)
        m = lat.shape[0]
        lat = lat.to(self.obs_proj.weight.dtype)
        if cfg.obs_pool is not None:
            lat = _pool_tokens(lat.flatten(0, 1), cfg.obs_tokens).view(
                m, cfg.history, cfg.obs_tokens, -1
            )
        obs = self.obs_proj(lat) + self.obs_pos  # (M, w, n', d_model)
        text_pos = self.text_pos
        if mask is not None and self.trim_padding:
            # Drop trailing language tokens that are padding in every row: they are
            # masked keys, so the result is unchanged and the sequence is shorter.
            used = int(mask.any(dim=0).nonzero().max()) + 1 if mask.any() else 1
            tokens, mask, text_pos = tokens[:, :used], mask[:, :used], text_pos[:used]
        task = self.text_proj(tokens.to(lat.dtype)) + text_pos  # (M, L', d_model)
        if null is not None:
            task, mask = self._null_rows(task, mask, null.expand(batch).reshape(m))
        readout = self.readout.expand(m, -1, -1, -1)  # (M, w, R, d_model)
        step_mask = None
        if history_mask is not None:
            step_mask = history_mask.bool().expand(*batch, cfg.history).reshape(m, cfg.history)
        out = self.transformer(task, obs, readout, mask, step_mask)  # (M, w, R, d_model)
        return out[:, -1].mean(dim=1).view(*batch, -1)  # (*B, d_model)

    def _null_rows(
        self, task: torch.Tensor, mask: torch.Tensor | None, null: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows ``null`` (M,) of the task tokens (M, L', d_model) become the null instruction:
        its token first, every other token masked out."""
        if not hasattr(self, "null_instruction"):
            raise ValueError(
                "null instruction: this policy was trained without instruction dropout "
                "(OctoPolicyConfig.instruction_dropout = 0), so it has none; retrain with "
                "instruction_dropout > 0 to sample with guidance"
            )
        m, length = task.shape[:2]
        if mask is None:
            mask = torch.ones(m, length, dtype=torch.bool, device=task.device)
        first = torch.arange(length, device=task.device) == 0  # (L',)
        null = null.to(device=task.device, dtype=torch.bool)
        task = torch.where(null[:, None, None] & first[:, None], self.null_instruction, task)
        return task, torch.where(null[:, None], first, mask)

    def sample(
        self,
        latent: torch.Tensor,
        instruction_tokens: torch.Tensor,
        instruction_mask: torch.Tensor | None = None,
        *,
        num_samples: int = 4,
        generator: torch.Generator | None = None,
        sampler: str = "ddpm",
        steps: int | None = None,
        eta: float = 0.0,
        variance: Variance = "beta",
        history_mask: torch.Tensor | None = None,
        guidance: float = 1.0,
    ) -> torch.Tensor:
        """N_pi normalised chunks per observation: (*B, N_pi, H, A).

        The transformer runs once per observation (twice with guidance); the head
        samples all ``num_samples`` chunks of all observations in one batch.
        ``guidance`` w != 1 is classifier-free guidance (Ho and Salimans): each
        denoising step uses eps_null + w (eps - eps_null), where eps_null is the
        prediction with the null instruction; it needs a policy trained with
        ``instruction_dropout > 0``.
        """
        # inference mode: less dispatch per op than no_grad (4-6% of a plan's prior, measured);
        # the clone on the way out makes the chunks an ordinary tensor again
        with torch.inference_mode():
            cond = self.embed(latent, instruction_tokens, instruction_mask, history_mask)  # (*B, d)
            batch = cond.shape[:-1]
            uncond = None
            if guidance != 1.0:
                everywhere = torch.ones((), dtype=torch.bool, device=cond.device)
                uncond = self.embed(
                    latent, instruction_tokens, instruction_mask, history_mask, null=everywhere
                ).reshape(-1, cond.shape[-1])  # (M, d)
            chunks = self.head.sample(
                cond.reshape(-1, cond.shape[-1]),
                uncond=uncond,
                guidance=guidance,
                num_samples=num_samples,
                generator=generator,
                sampler=sampler,
                steps=steps,
                eta=eta,
                variance=variance,
            )  # (M, N, H, A)
        return chunks.clone().view(*batch, *chunks.shape[1:])

    def loss(
        self,
        latent: torch.Tensor,
        instruction_tokens: torch.Tensor,
        instruction_mask: torch.Tensor | None,
        actions: torch.Tensor,
        *,
        history_mask: torch.Tensor | None = None,
        repeats: int = 1,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """DDPM epsilon loss on normalised target chunks ``actions`` (*B, H, A).

        ``repeats`` noise draws per observation share one transformer pass.
        """
        return self.losses(
            latent,
            instruction_tokens,
            instruction_mask,
            actions,
            history_mask=history_mask,
            repeats=repeats,
            generator=generator,
        )["diffusion"]

    def losses(
        self,
        latent: torch.Tensor,
        instruction_tokens: torch.Tensor,
        instruction_mask: torch.Tensor | None,
        actions: torch.Tensor,
        *,
        history_mask: torch.Tensor | None = None,
        repeats: int = 1,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """``{"diffusion": ...}`` as :meth:`loss`, and ``"readout_regression"`` (already
        weighted by ``config.readout_regression``) when the policy has a regressor; one
        transformer pass for both."""
        cfg = self.config
        expected = (cfg.horizon, cfg.action_dim)
        if actions.ndim < 2 or tuple(actions.shape[-2:]) != expected:
            raise ValueError(
                f"actions: expected normalised chunks (..., {expected[0]}, {expected[1]}), "
                f"found shape {tuple(actions.shape)}"
            )
        null = None
        if cfg.instruction_dropout > 0 and self.training:
            batch = actions.shape[:-2]
            device = generator.device if generator is not None else actions.device
            null = torch.rand(batch, generator=generator, device=device) < cfg.instruction_dropout
        cond = self.embed(
            latent, instruction_tokens, instruction_mask, history_mask, null=null
        )  # (*B, d)
        cond = cond.reshape(-1, cond.shape[-1])
        target = actions.reshape(-1, *expected).to(cond.dtype)  # (M, H, A)
        if target.shape[0] != cond.shape[0]:
            raise ValueError(
                f"actions: batch of {target.shape[0]} chunks for {cond.shape[0]} observations"
            )
        out = {}
        if cfg.readout_regression > 0:
            guess = self.readout_regressor(cond).view_as(target)  # (M, H, A)
            out["readout_regression"] = cfg.readout_regression * (guess - target).pow(2).mean()
        if repeats > 1:
            cond = cond.repeat_interleave(repeats, dim=0)
            target = target.repeat_interleave(repeats, dim=0)
        return {"diffusion": self.head.loss(cond, target, generator=generator), **out}
