"""The JEPA world-model predictor P_psi: a frame-causal AdaLN transformer with a KV cache.

Layout: the tokens of the frames in a sequence, ``(B, T, n, d)``, are projected
to width ``D`` and processed by ``depth`` blocks. Actions condition the tokens
of their frame through AdaLN (per-block shift, scale and gate, DiT's adaLN-Zero)
computed by the action encoder A_psi: the action ``a_t`` TAKEN at frame ``t``
modulates the tokens of frame ``t``, whose output predicts frame ``t + 1``.

Attention is frame-causal with a sliding window of ``w`` frames: a token of
frame ``t`` attends to every token of frames ``t-w+1 .. t`` (its own frame in
full, no future frame). Position is encoded by a learned spatial embedding
(one per token index, added to the input) and a learned per-layer, per-head
bias on the relative frame offset ``t - s`` in ``0 .. w-1`` added to the
attention logits. No absolute time index exists anywhere.

KV cache and eviction (the documented choice). Each block caches the keys and
values of the last ``w - 1`` frames; a step processes only the new frame and
evicts the oldest. Because positions are relative, evicting needs no
re-indexing and the cached computation is EXACTLY the uncached forward over
the same frame sequence with the same sliding-window mask (tested). What it is
not, and what no cache can be: a recomputation of the last ``w`` frames alone
from scratch. With depth > 1, a kept frame's keys at a deep layer were
computed while the frames before it were still visible, so its influence
reaches back ``depth * (w - 1)`` frames, as in sliding-window attention
language models. Training (teacher forcing and rollout, see
:class:`~pijepa_trl.world_model.WorldModelLoss`) and planning both use this
same definition, and :meth:`FrameCausalPredictor.predict` on a context of w
frames is exactly the first step of a rollout from that context.

Example:
    >>> cfg = PredictorConfig(num_tokens=4, token_dim=8, width=16, depth=1, heads=2, window=2, action_hidden=8)
    >>> model = FrameCausalPredictor(config=cfg)
    >>> z = torch.randn(3, 2, 4, 8)  # (B, w, n, d)
    >>> a = torch.zeros(3, 2, 4)  # (B, w, A)
    >>> model.predict(z, a).shape
    torch.Size([3, 4, 8])
    >>> model.rollout(z, torch.zeros(3, 5, 4), past_actions=a[:, :1]).shape
    torch.Size([3, 5, 4, 8])
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn

from pijepa_trl.checks import check_finite
from pijepa_trl.world_model.config import PredictorConfig

#: AdaLN chunks per block: shift, scale, gate for attention and for the MLP.
_MODS_PER_BLOCK = 6


def goal_cost(latent: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Eq. plan_cost, ``(1/n) sum_i ||z_i - z_g,i||^2``: (..., n, d) tokens against a
    broadcastable goal -> (...). The one definition every planner and probe scores with.

    Example:
        >>> goal_cost(torch.ones(2, 3, 4), torch.zeros(3, 4))
        tensor([4., 4.])
    """
    return (latent - goal).square().sum(-1).mean(-1)


def biased_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor
) -> torch.Tensor:
    """softmax(q k^T / sqrt(Dh) + bias) v for q (B, h, Lq, Dh), k, v (B, h, Lk, Dh), bias (h, Lq, Lk).

    On CPU two batched matmuls are about 4x faster than ``scaled_dot_product_attention``
    with an additive mask at these sizes (tens of tokens, head_dim 16-32, measured with
    torch 2.13); elsewhere the fused kernel is used.
    """
    if q.device.type != "cpu":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
    q = q * (q.shape[-1] ** -0.5)  # scaling q is cheaper than scaling the logits (Lk > Dh)
    logits = torch.matmul(q, k.transpose(-1, -2)).add_(bias)  # (B, h, Lq, Lk)
    return torch.matmul(logits.softmax(dim=-1), v)


def _frame_windows(x: torch.Tensor, frames: int, n: int, w: int) -> torch.Tensor:
    """(B, h, T*n, Dh) -> (B, h, T, w*n, Dh): for each frame, the tokens of it and the w-1 before.

    Frames before the first are zeros (their logits are masked by the band's bias).
    """
    B, h, _, Dh = x.shape
    padded = F.pad(x, (0, 0, (w - 1) * n, 0)).view(B, h, frames + w - 1, n, Dh)
    windows = padded.unfold(2, w, 1)  # (B, h, T, n, Dh, w): window slot last
    return windows.permute(0, 1, 2, 5, 3, 4).reshape(B, h, frames, w * n, Dh)


def banded_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor, *, n: int, w: int
) -> torch.Tensor:
    """Frame-causal sliding-window attention computed only inside the band.

    q, k, v (B, h, T*n, Dh) of T frames with no cached frame before them;
    ``bias`` (h, T, 1, w*n) is the relative-time bias of each frame's window
    (-inf on the slots before frame 0). Equal to :func:`biased_attention` with the
    full (T*n, T*n) mask, but computes T*n x w*n logits instead of (T*n)^2: the
    teacher-forced pass of training is about 3x cheaper in attention at T=10, w=3.
    """
    B, h, L, Dh = q.shape
    T = L // n
    kw, vw = _frame_windows(k, T, n, w), _frame_windows(v, T, n, w)  # (B, h, T, w*n, Dh)
    qf = q.view(B, h, T, n, Dh) * (Dh**-0.5)
    logits = torch.matmul(qf, kw.transpose(-1, -2)) + bias  # (B, h, T, n, w*n)
    return torch.matmul(logits.softmax(dim=-1), vw).reshape(B, h, L, Dh)


class _Block(nn.Module):
    """Pre-norm transformer block with AdaLN-Zero modulation and a KV cache."""

    def __init__(self, *, width: int, heads: int, mlp_hidden: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(width, mlp_hidden), nn.GELU(), nn.Linear(mlp_hidden, width)
        )

    def forward(
        self,
        x: torch.Tensor,
        mod: torch.Tensor,
        kv: tuple[torch.Tensor, torch.Tensor],
        bias: torch.Tensor,
        window: int | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """x (B, T, n, D), mod (B, T, 6, D), kv: cached keys and values (B, h, Lc, Dh) each,
        bias (h, T*n, Lc+T*n) -> x, (keys, values) (B, h, Lc+T*n, Dh) each.

        With ``window`` (only when nothing is cached), ``bias`` is the band's
        (h, T, 1, w*n) and attention runs on the band (:func:`banded_attention`).
        """
        B, T, n, D = x.shape
        # mod holds (shift, 1 + scale, gate) x 2; addcmul fuses each modulation into one op
        shift1, scale1, gate1, shift2, scale2, gate2 = mod[:, :, :, None].unbind(2)  # (B, T, 1, D)
        h = torch.addcmul(shift1, self.norm1(x), scale1)  # (B, T, n, D)
        qkv = self.qkv(h.reshape(B, T * n, D))  # (B, T*n, 3D)
        qkv = qkv.view(B, T * n, 3, self.heads, D // self.heads).permute(
            2, 0, 3, 1, 4
        )  # (3, B, h, T*n, Dh)
        q, k, v = qkv.unbind(0)  # (B, h, T*n, Dh)
        k = torch.cat((kv[0], k), dim=2)  # (B, h, Lc+T*n, Dh)
        v = torch.cat((kv[1], v), dim=2)
        if window is None:
            att = biased_attention(q, k, v, bias)  # (B, h, T*n, Dh)
        else:
            att = banded_attention(q, k, v, bias, n=n, w=window)
        att = att.transpose(1, 2).reshape(B, T, n, D)
        x = torch.addcmul(x, gate1, self.proj(att))
        h = torch.addcmul(shift2, self.norm2(x), scale2)
        x = torch.addcmul(x, gate2, self.mlp(h))
        return x, (k, v)


class FrameCausalPredictor(nn.Module):
    """P_psi with A_psi: predicts the next frame's latent tokens from a frame sequence.

    Args:
        config: a :class:`PredictorConfig`.

    Tensors (any leading batch dims ``*B``):
        latents ``(*B, T, n, d)``; actions ``(*B, T, A)`` where ``actions[..., t, :]``
        is taken at frame t; a KV cache ``(B, depth, 2, heads, Lc, head_dim)``
        holding ``Lc / n <= w - 1`` frames (flattened batch).

    Latents are standardised inside the model with the ``latent_mean`` /
    ``latent_std`` buffers (see :meth:`set_latent_stats`); inputs and outputs
    are in the encoder's own units.
    """

    def __init__(self, *, config: PredictorConfig) -> None:
        super().__init__()
        if not isinstance(config, PredictorConfig):
            raise TypeError(f"config: expected a PredictorConfig, found {type(config).__name__}")
        self.config = cfg = config
        D = cfg.width
        self.action_encoder = nn.Sequential(
            nn.Linear(cfg.action_dim, cfg.action_hidden),
            nn.SiLU(),
            nn.Linear(cfg.action_hidden, cfg.action_hidden),
        )
        # One projection gives every block's (shift, scale, gate) x 2 and the final (shift, scale).
        self.modulation = nn.Sequential(
            nn.SiLU(), nn.Linear(cfg.action_hidden, (cfg.depth * _MODS_PER_BLOCK + 2) * D)
        )
        self.in_proj = nn.Linear(cfg.token_dim, D)
        self.spatial_pos = nn.Parameter(torch.randn(cfg.num_tokens, D) * 0.02)
        self.time_bias = nn.Parameter(torch.zeros(cfg.depth, cfg.heads, cfg.window))
        hidden = max(1, round(cfg.mlp_ratio * D))
        self.blocks = nn.ModuleList(
            _Block(width=D, heads=cfg.heads, mlp_hidden=hidden) for _ in range(cfg.depth)
        )
        self.final_norm = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.out_proj = nn.Linear(D, cfg.token_dim)
        self.register_buffer("latent_mean", torch.zeros(cfg.token_dim))
        self.register_buffer("latent_std", torch.ones(cfg.token_dim))
        # 1 at every "scale" slot of the modulation (shift, scale, gate per block; shift,
        # scale at the end) so that the model's output is used as 1 + scale.
        offset = torch.zeros(cfg.depth * _MODS_PER_BLOCK + 2, 1)
        offset[1 : cfg.depth * _MODS_PER_BLOCK : 3] = 1.0
        offset[-1] = 1.0
        self.register_buffer("_scale_offset", offset, persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        # adaLN-Zero: every block starts as the identity, the head outputs zero.
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)
        nn.init.zeros_(self.out_proj.weight)
        if not self.config.predict_delta:
            nn.init.normal_(self.out_proj.weight, std=0.02)

    # ------------------------------------------------------------ statistics
    def set_latent_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Set the per-dimension latent standardisation (shape (d,) each, std > 0)."""
        d = self.config.token_dim
        mean, std = (
            torch.as_tensor(mean, dtype=torch.float32),
            torch.as_tensor(std, dtype=torch.float32),
        )
        if mean.shape != (d,) or std.shape != (d,):
            raise ValueError(
                f"latent stats: expected mean and std of shape ({d},), "
                f"found {tuple(mean.shape)} and {tuple(std.shape)}"
            )
        if not (std > 0).all():
            raise ValueError(f"latent std: expected > 0 everywhere, found min {std.min().item()}")
        self.latent_mean.copy_(mean)
        self.latent_std.copy_(std)

    # ------------------------------------------------------------ internals
    def empty_cache(self, batch: int, *, device=None, dtype=None) -> torch.Tensor:
        """A KV cache holding no frame: (batch, depth, 2, heads, 0, head_dim)."""
        cfg = self.config
        p = self.in_proj.weight
        return torch.zeros(
            batch,
            cfg.depth,
            2,
            cfg.heads,
            0,
            cfg.head_dim,
            device=device or p.device,
            dtype=dtype or p.dtype,
        )

    def _band_bias(self, T: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        """Per-layer band biases (depth, h, T, 1, w*n) for T frames with nothing cached.

        Window slot j of frame t holds frame t - (w-1) + j, at offset w-1-j;
        slots before frame 0 get -inf.
        """
        cfg, n, w = self.config, self.config.num_tokens, self.config.window
        slots = torch.arange(w, device=device)
        delta = w - 1 - slots  # (w,)
        valid = torch.arange(T, device=device)[:, None] - delta[None, :] >= 0  # (T, w)
        bias = self.time_bias[:, :, None, delta].expand(-1, -1, T, -1)  # (depth, h, T, w)
        bias = bias.masked_fill(~valid, float("-inf")).to(dtype)
        L, h = cfg.depth, cfg.heads
        return bias[..., None].expand(L, h, T, w, n).reshape(L, h, T, 1, w * n)

    def _attn_bias(self, T: int, Tc: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        """Per-layer float masks (depth, h, T*n, (Tc+T)*n): relative-time bias, -inf outside the window."""
        cfg, n = self.config, self.config.num_tokens
        q_frame = Tc + torch.arange(T, device=device)  # (T,)
        k_frame = torch.arange(Tc + T, device=device)  # (Tk,)
        delta = q_frame[:, None] - k_frame[None, :]  # (T, Tk)
        allowed = (delta >= 0) & (delta < cfg.window)
        bias = self.time_bias[:, :, delta.clamp(0, cfg.window - 1)]  # (depth, h, T, Tk)
        bias = bias.masked_fill(~allowed, float("-inf")).to(dtype)
        L, h, Tk = cfg.depth, cfg.heads, Tc + T
        bias = bias[:, :, :, None, :, None].expand(L, h, T, n, Tk, n)  # (depth, h, T, n, Tk, n)
        return bias.reshape(L, h, T * n, Tk * n)

    @staticmethod
    def _layers(cache: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Cache tensor (B, depth, 2, h, Lc, Dh) -> per-layer (keys, values) views."""
        return [(cache[:, i, 0], cache[:, i, 1]) for i in range(cache.shape[1])]

    @staticmethod
    def _stack(layers: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """Per-layer (keys, values) -> cache tensor (B, depth, 2, h, Lc, Dh)."""
        return torch.stack([torch.stack(kv, dim=1) for kv in layers], dim=1)

    def _forward_layers(
        self,
        latents: torch.Tensor,
        actions: torch.Tensor,
        layers: list[tuple[torch.Tensor, torch.Tensor]],
        *,
        keep_all: bool = False,
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        """latents (B, T, n, d), actions (B, T, A), per-layer cached (keys, values) -> pred, new layers.

        The returned cache holds the last w-1 frames (or, with ``keep_all``, every
        cached and new frame, for slicing by the caller). Kept as per-layer views
        so an autoregressive loop copies each layer's keys and values once per step.
        """
        cfg = self.config
        B, T, n, _ = latents.shape
        Tc = layers[0][0].shape[-2] // n
        D = cfg.width
        z = (latents - self.latent_mean) / self.latent_std  # (B, T, n, d)
        x = self.in_proj(z) + self.spatial_pos  # (B, T, n, D)
        mods = self.modulation(self.action_encoder(actions))  # (B, T, (6*depth+2)*D)
        mods = mods.view(B, T, cfg.depth * _MODS_PER_BLOCK + 2, D) + self._scale_offset
        # Long windows with nothing cached (teacher forcing): attention on the band only.
        banded = Tc == 0 and cfg.window < T
        if banded:
            bias = self._band_bias(T, x.device, x.dtype)  # (depth, h, T, 1, w*n)
        else:
            bias = self._attn_bias(T, Tc, x.device, x.dtype)  # (depth, h, T*n, Tk*n)
        keep = (Tc + T if keep_all else min(cfg.window - 1, Tc + T)) * n  # tokens kept in the cache
        new_layers = []
        for i, block in enumerate(self.blocks):
            mod = mods[:, :, i * _MODS_PER_BLOCK : (i + 1) * _MODS_PER_BLOCK]  # (B, T, 6, D)
            x, (k, v) = block(x, mod, layers[i], bias[i], cfg.window if banded else None)
            drop = k.shape[-2] - keep  # evict the oldest frames
            new_layers.append((k[..., drop:, :], v[..., drop:, :]))
        shift, scale = mods[:, :, -2:, None].unbind(2)  # (B, T, 1, D)
        out = self.out_proj(torch.addcmul(shift, self.final_norm(x), scale))  # (B, T, n, d)
        if cfg.predict_delta:
            out = z + out
        pred = out * self.latent_std + self.latent_mean
        return pred, new_layers  # (B, T, n, d), depth x (B, h, keep, Dh) twice

    def _forward(
        self,
        latents: torch.Tensor,
        actions: torch.Tensor,
        cache: torch.Tensor,
        *,
        keep_all: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_forward_layers` with the cache as one tensor (B, depth, 2, h, Lc, Dh)."""
        pred, layers = self._forward_layers(
            latents, actions, self._layers(cache), keep_all=keep_all
        )
        return pred, self._stack(layers)

    def _check(
        self, latents: torch.Tensor, actions: torch.Tensor, *, lat_name: str, act_name: str
    ) -> None:
        cfg = self.config
        if (
            not isinstance(latents, torch.Tensor)
            or latents.ndim < 3
            or tuple(latents.shape[-2:])
            != (
                cfg.num_tokens,
                cfg.token_dim,
            )
        ):
            shape = (
                tuple(latents.shape)
                if isinstance(latents, torch.Tensor)
                else type(latents).__name__
            )
            raise ValueError(
                f"{lat_name}: expected shape (*B, T, n={cfg.num_tokens}, d={cfg.token_dim}), found {shape}"
            )
        if (
            not isinstance(actions, torch.Tensor)
            or actions.ndim < 2
            or actions.shape[-1] != cfg.action_dim
        ):
            shape = (
                tuple(actions.shape)
                if isinstance(actions, torch.Tensor)
                else type(actions).__name__
            )
            raise ValueError(
                f"{act_name}: expected shape (*B, T, A={cfg.action_dim}), found {shape}"
            )
        if latents.shape[:-3] != actions.shape[:-2]:
            raise ValueError(
                f"{lat_name} {tuple(latents.shape)} and {act_name} {tuple(actions.shape)}: "
                "expected the same leading batch dims"
            )
        check_finite(latents, lat_name)
        check_finite(actions, act_name)

    # ------------------------------------------------------------ public API
    def forward(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Teacher-forced predictions for every frame: (*B, T, n, d) -> (*B, T, n, d).

        Output ``[..., t, :, :]`` predicts frame ``t + 1`` from frames ``<= t`` (the
        last ``w`` at each layer) and ``actions[..., :t+1, :]``.
        """
        self._check(latents, actions, lat_name="latents", act_name="actions")
        lead, (T, n, d) = latents.shape[:-3], latents.shape[-3:]
        z = latents.reshape(-1, T, n, d)  # (B, T, n, d)
        a = actions.reshape(-1, T, actions.shape[-1])  # (B, T, A)
        pred, _ = self._forward(z, a, self.empty_cache(z.shape[0], device=z.device, dtype=z.dtype))
        return pred.reshape(*lead, T, n, d)

    def predict(self, latent_context: torch.Tensor, action_context: torch.Tensor) -> torch.Tensor:
        """Next latent (*B, n, d) from ``latent_context`` (*B, T, n, d) and the actions
        ``action_context`` (*B, T, A) taken at those frames (the last is the new action)."""
        return self.forward(latent_context, action_context)[..., -1, :, :]

    def prefill(
        self, latent_context: torch.Tensor, past_actions: torch.Tensor | None
    ) -> torch.Tensor:
        """KV cache (B, depth, 2, h, Lc, Dh) of frames ``0 .. T-2`` of a context (B, T, n, d).

        ``past_actions`` (B, T-1, A) are the actions taken at those frames; the
        last context frame is processed by the first rollout step, with its action.
        """
        B, T = latent_context.shape[:2]
        if T == 1:
            return self.empty_cache(B, device=latent_context.device, dtype=latent_context.dtype)
        if past_actions is None or past_actions.shape[1] != T - 1:
            found = None if past_actions is None else tuple(past_actions.shape)
            raise ValueError(
                f"past_actions: a context of {T} frames needs the {T - 1} actions taken at its "
                f"first {T - 1} frames, shape (B, {T - 1}, A), found {found}"
            )
        _, cache = self._forward(
            latent_context[:, :-1],
            past_actions,
            self.empty_cache(B, device=latent_context.device, dtype=latent_context.dtype),
        )
        return cache

    def step(
        self, latent: torch.Tensor, action: torch.Tensor, cache: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One cached step: current frame (B, n, d) and its action (B, A) -> next frame, cache."""
        pred, cache = self._forward(latent[:, None], action[:, None], cache)
        return pred[:, 0], cache

    def iter_rollout(
        self,
        latent: torch.Tensor,
        actions: torch.Tensor,
        cache: torch.Tensor,
        *,
        bptt: int | None = None,
        first_step: int = 0,
    ) -> Iterator[torch.Tensor]:
        """Yield the predictions (B, n, d) of an autoregressive rollout, one per action.

        Starts from the current frame ``latent`` (B, n, d) and the cache of the
        frames before it; ``actions`` (B, H, A). Each prediction is fed back as
        the next input. With ``bptt=k`` the graph is cut every k steps (the fed
        back frame and the cache are detached): truncated backpropagation
        through time. ``None`` backpropagates through the whole unroll.
        ``first_step`` is the index of the first step in a longer unroll (it sets
        where the cuts fall when earlier steps were computed elsewhere).
        """
        if bptt is not None and bptt < 1:
            raise ValueError(f"bptt: expected None or a positive int, found {bptt!r}")
        z, layers = latent, self._layers(cache)
        for h in range(first_step, first_step + actions.shape[1]):
            if bptt is not None and h > 0 and h % bptt == 0:
                z = z.detach()
                layers = [(k.detach(), v.detach()) for k, v in layers]
            pred, layers = self._forward_layers(
                z[:, None], actions[:, h - first_step, None], layers
            )
            z = pred[:, 0]  # (B, n, d)
            yield z

    def final_prediction(
        self, latent: torch.Tensor, actions: torch.Tensor, cache: torch.Tensor
    ) -> torch.Tensor:
        """The last prediction (B, n, d) of :meth:`iter_rollout`, computed for inference.

        Same arguments and the same result as the last frame ``iter_rollout``
        yields (within float rounding: the query scaling is folded into the
        query weights), without autograd: the planners' path. Three changes make
        it faster:

        * the AdaLN modulation of all H steps comes from one batched projection
          of the (B, H, A) actions (actions do not depend on the rollout);
        * keys and values live in a preallocated ring buffer of w frames per
          layer: each step writes its new frame into the oldest slot, in place,
          and attends over the whole ring (no concatenation, no eviction copy);
          the relative-time bias is permuted to the slots instead;
        * the attention scale is folded into the query weights once per call.
        """
        return plan_rollout(self, latent, actions, cache)

    def plan_step_costs(
        self, latent: torch.Tensor, actions: torch.Tensor, cache: torch.Tensor, goal: torch.Tensor
    ) -> torch.Tensor:
        """(B, H): ``(1/n) sum_i ||z_hat_{t+h,i} - goal_i||^2`` after each action, for goal (B, n, d).

        The rollout of :meth:`final_prediction`; each step's cost is taken as it
        goes, so no step's latents are kept.
        """
        return plan_rollout(self, latent, actions, cache, goal=goal)

    def rollout(
        self,
        latent_context: torch.Tensor,
        actions: torch.Tensor,
        *,
        past_actions: torch.Tensor | None = None,
        bptt: int | None = None,
    ) -> torch.Tensor:
        """KV-cached autoregressive rollout: (*B, T, n, d), (*B, H, A) -> (*B, H, n, d).

        ``actions[..., h, :]`` is taken at the h-th frame from the last context frame on;
        ``past_actions`` (*B, T-1, A) are the actions taken at the other context
        frames (required when T > 1). Output ``[..., h]`` is the frame after action h.
        """
        self._check(latent_context, actions, lat_name="latent_context", act_name="actions")
        lead, (T, n, d) = latent_context.shape[:-3], latent_context.shape[-3:]
        A, H = actions.shape[-1], actions.shape[-2]
        z = latent_context.reshape(-1, T, n, d)  # (B, T, n, d)
        a = actions.reshape(-1, H, A)  # (B, H, A)
        pa = None
        if past_actions is not None:
            self._check(
                latent_context[..., :1, :, :],
                past_actions,
                lat_name="latent_context",
                act_name="past_actions",
            )
            pa = past_actions.reshape(z.shape[0], past_actions.shape[-2], A)  # (B, T-1, A)
        cache = self.prefill(z, pa)
        preds = torch.stack(
            list(self.iter_rollout(z[:, -1], a, cache, bptt=bptt)), dim=1
        )  # (B, H, n, d)
        return preds.reshape(*lead, H, n, d)


def _scaled_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor
) -> torch.Tensor:
    """softmax(q k^T + bias) v with q already scaled: q (B, h, Lq, Dh), k, v (B, h, Lk, Dh), bias (h, 1, Lk).

    Two matmuls on CPU (faster than ``scaled_dot_product_attention`` at these sizes,
    see :func:`biased_attention`), the fused kernel elsewhere.
    """
    if q.device.type != "cpu":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=1.0)
    logits = torch.matmul(q, k.transpose(-1, -2)).add_(bias)  # (B, h, Lq, Lk)
    return torch.matmul(logits.softmax(dim=-1), v)


def _ring_biases(
    model: FrameCausalPredictor, Tc: int, H: int, dtype: torch.dtype
) -> tuple[torch.Tensor, ...]:
    """The relative-time bias of each of H steps over the ring's w slots: H x (depth, h, 1, w*n).

    Step t processes frame ``Tc + t``; ring slot s holds frame ``f`` with ``f % w == s``,
    at offset ``(Tc + t - s) % w`` from the query frame; -inf for slots whose frame
    does not exist yet. Computed for all steps at once (a handful of ops per call
    instead of per step).
    """
    cfg = model.config
    L, heads, w, n = cfg.depth, cfg.heads, cfg.window, cfg.num_tokens
    device = model.time_bias.device
    frames = Tc + torch.arange(H, device=device)  # (H,)
    delta = (frames[:, None] - torch.arange(w, device=device)) % w  # (H, w)
    valid = (frames[:, None] - delta) >= 0
    bias = model.time_bias[:, :, delta]  # (depth, h, H, w)
    bias = bias.masked_fill(~valid, float("-inf")).to(dtype)
    bias = bias[..., None].expand(L, heads, H, w, n).reshape(L, heads, H, 1, w * n)
    return bias.permute(2, 0, 1, 3, 4).unbind(0)


@torch.no_grad()
def plan_rollout(
    model: FrameCausalPredictor,
    latent: torch.Tensor,
    actions: torch.Tensor,
    cache: torch.Tensor,
    *,
    goal: torch.Tensor | None = None,
) -> torch.Tensor:
    """Inference rollout with a ring-buffer KV cache; see :meth:`FrameCausalPredictor.final_prediction`.

    latent (B, n, d), actions (B, H, A), cache (B, depth, 2, h, Lc, Dh) -> (B, n, d),
    or with ``goal`` (B, n, d) each step's latent distance to it (B, H). Inference
    only: no autograd graph is built, whatever the grad mode.

    The arithmetic is the blocks' own (``_Block.forward``), op for op; what is
    hoisted out of the step loop is only the Python around it (module calls,
    multi-dimensional indexing, per-step bias construction), which at the embedded
    default's sizes costs as much as a third of an eager step.
    """
    cfg = model.config
    B, n, _ = latent.shape
    H = actions.shape[1]
    L, heads, Dh, D, w = cfg.depth, cfg.heads, cfg.head_dim, cfg.width, cfg.window
    Tc = cache.shape[-2] // n  # frames already cached (<= w - 1)
    dtype, device = latent.dtype, latent.device
    # AdaLN modulation of every step at once, split per step: H x (B, 6*depth+2, 1, D)
    mods = model.modulation(model.action_encoder(actions))
    mods = mods.view(B, H, L * _MODS_PER_BLOCK + 2, D) + model._scale_offset
    step_mods = mods[:, :, :, None].unbind(1)
    # ring of w frames per layer: (depth, 2, B, h, w*n, Dh); slot of frame f is f % w
    ring = latent.new_zeros(L, 2, B, heads, w * n, Dh)
    for f in range(Tc):
        s = (f % w) * n
        ring[:, :, :, :, s : s + n] = cache[:, :, :, :, f * n : (f + 1) * n].permute(
            1, 2, 0, 3, 4, 5
        )
    keys_, values = ring[:, 0].unbind(0), ring[:, 1].unbind(0)  # depth x (B, h, w*n, Dh)
    # depth x w views (2, B, h, n, Dh) of each slot, written in place (narrow: one view each)
    slot_views = [[ring[i].narrow(-2, s * n, n) for s in range(w)] for i in range(L)]
    biases = _ring_biases(model, Tc, H, dtype)
    # fold the 1/sqrt(Dh) attention scale into the query rows of each block's qkv projection
    scale = torch.ones(3 * D, dtype=dtype, device=device)
    scale[:D] = Dh**-0.5
    blocks = [
        (
            blk.qkv.weight * scale[:, None],  # (3D, D)
            blk.qkv.bias * scale,
            blk.proj.weight,
            blk.proj.bias,
            blk.mlp[0].weight,
            blk.mlp[0].bias,
            blk.mlp[2].weight,
            blk.mlp[2].bias,
            blk.norm1.eps,
            blk.norm2.eps,
        )
        for blk in model.blocks
    ]
    width = (D,)
    z, step_costs = latent, []
    for t in range(H):
        s = (Tc + t) % w  # ring slot written by this step
        zs = (z - model.latent_mean) / model.latent_std  # (B, n, d)
        x = F.linear(zs, model.in_proj.weight, model.in_proj.bias) + model.spatial_pos  # (B, n, D)
        m = step_mods[t].unbind(1)  # (6*depth+2) x (B, 1, D)
        for i, (qkv_w, qkv_b, proj_w, proj_b, fc1_w, fc1_b, fc2_w, fc2_b, eps1, eps2) in enumerate(
            blocks
        ):
            shift1, scale1, gate1, shift2, scale2, gate2 = m[
                i * _MODS_PER_BLOCK : (i + 1) * _MODS_PER_BLOCK
            ]
            hn = torch.addcmul(shift1, F.layer_norm(x, width, eps=eps1), scale1)  # (B, n, D)
            qkv = F.linear(hn, qkv_w, qkv_b).view(B, n, 3, heads, Dh)
            q = qkv[:, :, 0].transpose(1, 2)  # (B, h, n, Dh)
            slot_views[i][s].copy_(qkv[:, :, 1:].permute(2, 0, 3, 1, 4))  # (2, B, h, n, Dh)
            att = _scaled_attention(q, keys_[i], values[i], biases[t][i])  # (B, h, n, Dh)
            att = att.transpose(1, 2).reshape(B, n, D)
            x = torch.addcmul(x, gate1, F.linear(att, proj_w, proj_b))
            hn = torch.addcmul(shift2, F.layer_norm(x, width, eps=eps2), scale2)
            mlp = F.linear(F.gelu(F.linear(hn, fc1_w, fc1_b)), fc2_w, fc2_b)
            x = torch.addcmul(x, gate2, mlp)
        normed = F.layer_norm(x, width, eps=model.final_norm.eps)
        out = F.linear(
            torch.addcmul(m[-2], normed, m[-1]), model.out_proj.weight, model.out_proj.bias
        )
        if cfg.predict_delta:
            out = zs + out  # (B, n, d)
        z = out * model.latent_std + model.latent_mean
        if goal is not None:
            step_costs.append(goal_cost(z, goal))  # (B,)
    return z if goal is None else torch.stack(step_costs, dim=1)
