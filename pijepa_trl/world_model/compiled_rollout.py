"""The planners' inference rollout, one ``torch.compile``'d graph per step.

On a CPU the eager rollout (:func:`~pijepa_trl.world_model.predictor.plan_rollout`)
of the embedded world model spends more time between its matmuls than in them:
each of its ~35 small ops per step pays Python and dispatcher overhead and a
pass over memory. Compiled, the LayerNorms, AdaLN modulations, biases, residual
gates, softmax and GELU of a step fuse into a few vectorised C++ loops around
the same matmuls.

What is compiled is ONE step (every block of the predictor and the step's goal
cost), with every shape fixed but the batch, which is dynamic: H steps, any
horizon and any candidate chunk reuse one graph. The keys and values of the
w-1 frames before the current one live in a ring (frame f in slot f % (w-1))
that the graph only reads; attention over [ring, current frame] is one softmax
computed in two parts, and the caller writes the step's new keys and values
over the oldest slot, in place, outside the graph. (Measured alternatives:
concatenating and shifting the cache inside the graph costs a full copy of it
per step, 4 ms of a 16 ms rollout; an in-graph ``index_copy_`` into the ring is
lowered to a copy of the whole ring, worse still.)

Measured (``benchmarks/bench_planner.py --compile``, 2 cores): the MPPI stage
108 -> 65.5 ms and 100 -> 67 ms in two runs (1.5-1.65x); one thread, 64
candidates, an 8-step rollout 59 -> 42 ms.

Cost. The first call compiles (12-22 s on 2 cores for the default predictor);
inductor's on-disk graph cache (``TORCHINDUCTOR_CACHE_DIR``, by default a folder
under the system's temp dir) makes a later process's first call about 3-4 s.
On CPU inductor needs a C++ compiler on the PATH.

Numerics: the eager rollout's arithmetic, reordered by the compiler: costs and
plans agree within 1e-5 relative (tested).
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F
from torch._dynamo.exc import BackendCompilerFailed

from pijepa_trl.world_model.predictor import (
    _MODS_PER_BLOCK,
    FrameCausalPredictor,
    goal_cost,
)


class CompiledPlanRollout:
    """``plan_rollout`` of one predictor through a compiled step.

    Call it like :func:`~pijepa_trl.world_model.predictor.plan_rollout`:
    latent (B, n, d), actions (B, H, A), cache (B, depth, 2, h, Lc, Dh) with
    ``Lc / n <= w - 1`` frames, optional goal (B, n, d) -> the last prediction
    (B, n, d), or each step's eq. plan_cost (B, H). Inference only (no autograd).

    The batch dimension is dynamic from the first call on, so candidate chunks
    of any size share one compiled graph.

    Example:
        >>> from pijepa_trl.world_model import PredictorConfig
        >>> cfg = PredictorConfig(num_tokens=2, token_dim=4, width=8, depth=1, heads=2, window=2, action_hidden=8)
        >>> rollout = CompiledPlanRollout(FrameCausalPredictor(config=cfg).eval())
        >>> rollout.model.config.window
        2
    """

    def __init__(self, model: FrameCausalPredictor, *, backend="inductor") -> None:
        if not isinstance(model, FrameCausalPredictor):
            raise TypeError(f"model: expected a FrameCausalPredictor, found {type(model).__name__}")
        self.model = model
        # backend: torch.compile's ("aot_eager" debugs without a C++ compiler; tests count graphs)
        self._step = torch.compile(self._eager_step, fullgraph=True, dynamic=False, backend=backend)
        self.compiled = True
        """False once compilation failed (e.g. no C++ compiler): the eager step runs instead."""

    # ------------------------------------------------------------ the compiled step
    def _eager_step(
        self,
        z: torch.Tensor,
        ring: torch.Tensor,
        mods: torch.Tensor,
        ring_bias: torch.Tensor,
        goal: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step: z (B, n, d), ring (depth, 2, B, h, (w-1)*n, Dh) holding the keys and
        values of the w-1 frames before (read only), mods (B, 6*depth+2, 1, D) of this
        step's action, ring_bias (depth, h, 1, (w-1)*n) the relative-time bias of each
        ring slot (-inf where empty) -> next z, this frame's keys and values
        (depth, 2, B, h, n, Dh) for the caller to write over the oldest slot, the
        step's cost (B,) (always computed: one graph serves both kinds of rollout).

        Attention over [ring, this frame] is one softmax computed in two parts, so
        the ring is never concatenated or shifted inside the graph.
        """
        m, cfg = self.model, self.model.config
        B, n, _ = z.shape
        D, heads, Dh = cfg.width, cfg.heads, cfg.head_dim
        zs = (z - m.latent_mean) / m.latent_std  # (B, n, d) standardised
        x = _linear(zs, m.in_proj) + m.spatial_pos  # (B, n, D)
        new_kv = []
        for i, blk in enumerate(m.blocks):
            shift1, scale1, gate1, shift2, scale2, gate2 = mods[
                :, i * _MODS_PER_BLOCK : (i + 1) * _MODS_PER_BLOCK
            ].unbind(1)  # (B, 1, D) each
            h = torch.addcmul(shift1, blk.norm1(x), scale1)
            qkv = _linear(h, blk.qkv).view(B, n, 3, heads, Dh).permute(2, 0, 3, 1, 4)
            q, k, v = qkv[0] * Dh**-0.5, qkv[1], qkv[2]  # (B, h, n, Dh)
            own = q @ k.transpose(-1, -2) + m.time_bias[i, :, 0, None, None]  # (B, h, n, n)
            if ring.shape[-2]:  # a window of more than one frame
                past = q @ ring[i, 0].transpose(-1, -2) + ring_bias[i]  # (B, h, n, (w-1)*n)
                top = torch.maximum(past.amax(-1, keepdim=True), own.amax(-1, keepdim=True))
                e_past, e_own = (past - top).exp(), (own - top).exp()
                total = e_past.sum(-1, keepdim=True) + e_own.sum(-1, keepdim=True)
                att = (e_past @ ring[i, 1] + e_own @ v) / total  # (B, h, n, Dh)
            else:
                att = own.softmax(-1) @ v
            x = torch.addcmul(x, gate1, _linear(att.transpose(1, 2).reshape(B, n, D), blk.proj))
            h = torch.addcmul(shift2, blk.norm2(x), scale2)
            x = torch.addcmul(x, gate2, _linear(F.gelu(_linear(h, blk.mlp[0])), blk.mlp[2]))
            new_kv.append(qkv[1:])
        shift, scale = mods[:, -2:].unbind(1)  # (B, 1, D)
        out = _linear(torch.addcmul(shift, m.final_norm(x), scale), m.out_proj)  # (B, n, d)
        if cfg.predict_delta:
            out = zs + out
        z = out * m.latent_std + m.latent_mean
        return z, torch.stack(new_kv), goal_cost(z, goal)

    # ------------------------------------------------------------ the rollout
    def _ring_biases(self, Tc: int, H: int, device, dtype) -> torch.Tensor:
        """(H, depth, h, 1, (w-1)*n): each step's relative-time bias of the ring's slots.

        Slot j holds the latest frame f < the step's frame with f % (w-1) == j, at
        offset 1 .. w-1 from it; -inf while no such frame exists yet.
        """
        cfg = self.model.config
        L, heads, past, n = cfg.depth, cfg.heads, cfg.window - 1, cfg.num_tokens
        frames = Tc + torch.arange(H, device=device)[:, None]  # (H, 1) frame of each step
        delta = (frames - torch.arange(past, device=device) - 1) % past + 1  # (H, w-1)
        bias = self.model.time_bias[:, :, delta].to(dtype)  # (depth, h, H, w-1)
        bias = bias.masked_fill(frames - delta < 0, float("-inf")).permute(2, 0, 1, 3)
        return (
            bias[..., None, :, None]
            .expand(H, L, heads, 1, past, n)
            .reshape(H, L, heads, 1, past * n)
        )

    @torch.no_grad()
    def __call__(
        self,
        latent: torch.Tensor,
        actions: torch.Tensor,
        cache: torch.Tensor,
        goal: torch.Tensor | None = None,
    ) -> torch.Tensor:
        m, cfg = self.model, self.model.config
        B, n, _ = latent.shape
        H, L, past, D = actions.shape[1], cfg.depth, cfg.window - 1, cfg.width
        Tc = cache.shape[-2] // n
        if Tc > past:
            raise ValueError(
                f"cache: expected at most w-1={past} frames ({past * n} tokens), "
                f"found {cache.shape[-2]} tokens"
            )
        # the AdaLN modulation of every step at once: (B, H, 6*depth+2, 1, D)
        mods = m.modulation(m.action_encoder(actions)).view(B, H, L * _MODS_PER_BLOCK + 2, D)
        mods = (mods + m._scale_offset)[:, :, :, None]
        # ring of the w-1 frames before the current one, (depth, 2, B, h, (w-1)*n, Dh):
        # frame f in slot f % (w-1), each step overwrites the oldest
        ring = latent.new_zeros(L, 2, B, cfg.heads, past * n, cfg.head_dim)
        for f in range(Tc):
            s = (f % past) * n
            ring[..., s : s + n, :] = cache[..., f * n : (f + 1) * n, :].permute(1, 2, 0, 3, 4, 5)
        biases = self._ring_biases(Tc, H, latent.device, latent.dtype)
        z = latent.contiguous()
        scored = goal is not None
        goal = goal.contiguous() if scored else torch.zeros_like(z)  # unscored: cost unused
        pad = 2 - B if B < 2 else 0  # a batch of 1 would be specialised: run it as 2 rows
        if pad:
            z, ring, mods = _pad_rows(z, 0, pad), _pad_rows(ring, 2, pad), _pad_rows(mods, 0, pad)
            goal = _pad_rows(goal, 0, pad)
        step_mods = [m_t.contiguous() for m_t in mods.unbind(1)]  # H x (B, 6*depth+2, 1, D)
        # one graph for every batch size: the rows are the only dynamic dimension
        for tensor, dim in [(z, 0), (ring, 2), (goal, 0)] + [(m_t, 0) for m_t in step_mods]:
            torch._dynamo.mark_dynamic(tensor, dim)
        costs = []
        for t in range(H):
            z, kv, cost = self._run_step(z, ring, step_mods[t], biases[t], goal)
            if past:
                s = ((Tc + t) % past) * n  # the oldest frame's slot
                ring[..., s : s + n, :] = kv
            costs.append(cost)
        return torch.stack(costs, dim=1)[:B] if scored else z[:B]

    def _run_step(self, *args):
        """The compiled step; if compiling it fails, a warning and the same step eagerly."""
        if self.compiled:
            try:
                return self._step(*args)
            except BackendCompilerFailed as err:  # inductor's errors, e.g. no C++ compiler
                reason = str(err).strip().splitlines()[0]
                warnings.warn(
                    f"compile_rollout: torch.compile failed ({reason}); planning continues "
                    "with the eager step (same results within 1e-5)",
                    RuntimeWarning,
                    stacklevel=3,
                )
                self.compiled = False
                self._step = self._eager_step
        return self._step(*args)


def _linear(x: torch.Tensor, layer: torch.nn.Linear) -> torch.Tensor:
    """``layer(x)`` as a matmul and an add: the compiler fuses the bias into the next
    loop instead of copying it into the matmul's output first (measured: ~10% faster)."""
    return x @ layer.weight.t() + layer.bias


def _pad_rows(x: torch.Tensor, dim: int, pad: int) -> torch.Tensor:
    """``x`` with its first row along ``dim`` repeated ``pad`` more times."""
    extra = x.narrow(dim, 0, 1).expand(*[pad if i == dim else -1 for i in range(x.ndim)])
    return torch.cat((x, extra), dim=dim)
