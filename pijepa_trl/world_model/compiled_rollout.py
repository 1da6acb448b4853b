"""The planners' inference rollout through ``torch.compile``'d graphs of one or more steps.

On a CPU the eager rollout (:func:`~pijepa_trl.world_model.predictor.plan_rollout`)
of the embedded world model spends more time between its matmuls than in them:
each of its ~35 small ops per step pays Python and dispatcher overhead and a
pass over memory. Compiled, the LayerNorms, AdaLN modulations, biases, residual
gates, softmax and GELU fuse into a few vectorised C++ loops around the same
matmuls.

What is compiled is a chunk of ``steps_per_graph`` steps (the action encoding,
every block of the predictor and each step's goal cost), with every shape fixed
but the batch, which is dynamic: candidate chunks of any size reuse one graph,
and an H-step rollout runs H // k calls of it (and, when k does not divide H,
the remaining steps through a one-step graph). Keys and values are kept per
frame: the graph takes those of the w-1 frames before its first step (zeros and
a -inf mask for frames that do not exist yet, so the first steps of an episode
share the graph) and returns those of the last w-1 frames it made, so no cache is
concatenated, shifted or copied; attention over [past frames, current frame] is
one softmax computed in parts. (Measured alternatives: concatenating and
shifting the cache inside the graph costs a full copy of it per step, 4 ms of a
16 ms rollout; an in-graph ``index_copy_`` into a ring is lowered to a copy of
the whole ring, worse still.)

Measured on 2 cores (Xeon, AVX-512), the embedded default, 32 candidates, 8 steps:

| steps per graph | rollout | MPPI stage (J=4) | first call, cold | from the disk cache |
|---|---|---|---|---|
| eager (``plan_rollout``) | 24-26 ms | 93-119 ms | | |
| 1 (``compile_rollout=True``) | 15-17 ms | 65.5-67 ms | 12-22 s | 3-4 s |
| 8 (the whole plan horizon) | 11-13 ms | 57-65 ms | 65-110 s | about 11 s |

``benchmarks/bench_planner.py --compile [--compile-steps 8]`` measures the
MPPI stage. Inductor's on-disk graph cache (``TORCHINDUCTOR_CACHE_DIR``, by
default a folder under the system's temp dir) serves later processes. On CPU
inductor needs a C++ compiler on the PATH; without one the same steps run
eagerly after a warning.

Numerics: the eager rollout's arithmetic, reordered by the compiler: costs and
plans agree within 1e-5 relative (tested).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pijepa_trl.compiling import CompiledOrEager
from pijepa_trl.world_model.predictor import (
    _MODS_PER_BLOCK,
    FrameCausalPredictor,
    goal_cost,
)


class CompiledPlanRollout:
    """``plan_rollout`` of one predictor through compiled graphs of ``steps_per_graph`` steps.

    Call it like :func:`~pijepa_trl.world_model.predictor.plan_rollout`:
    latent (B, n, d), actions (B, H, A), cache (B, depth, 2, h, Lc, Dh) with
    ``Lc / n <= w - 1`` frames, optional goal (B, n, d) -> the last prediction
    (B, n, d), or each step's eq. plan_cost (B, H). Inference only (no autograd).

    Args:
        model: the predictor (its weights are graph inputs: later changes reach the graph).
        steps_per_graph: steps per compiled graph (1: one graph serves every horizon
            and compiles in seconds; the plan's H: the fastest rollout, compiled in
            minutes; see the module's table).
        backend: ``torch.compile``'s (tests count graphs with a counting backend).

    Example:
        >>> from pijepa_trl.world_model import PredictorConfig
        >>> cfg = PredictorConfig(num_tokens=2, token_dim=4, width=8, depth=1, heads=2, window=2, action_hidden=8)
        >>> rollout = CompiledPlanRollout(FrameCausalPredictor(config=cfg).eval(), steps_per_graph=4)
        >>> rollout.steps_per_graph
        4
    """

    def __init__(
        self, model: FrameCausalPredictor, *, steps_per_graph: int = 1, backend="inductor"
    ) -> None:
        if not isinstance(model, FrameCausalPredictor):
            raise TypeError(f"model: expected a FrameCausalPredictor, found {type(model).__name__}")
        if isinstance(steps_per_graph, bool) or not isinstance(steps_per_graph, int):
            raise TypeError(f"steps_per_graph: expected an int, found {steps_per_graph!r}")
        if steps_per_graph < 1:
            raise ValueError(f"steps_per_graph: expected >= 1, found {steps_per_graph}")
        self.model = model
        self.steps_per_graph = steps_per_graph
        self._steps = CompiledOrEager(
            self._eager_steps,
            what="compile_rollout",
            fallback="planning continues with the eager steps (same results within 1e-5)",
            fullgraph=True,
            dynamic=False,
            backend=backend,
        )

    @property
    def compiled(self) -> bool:
        """False once compilation failed (e.g. no C++ compiler): the eager steps run instead."""
        return self._steps.compiled

    # ------------------------------------------------------------ the compiled steps
    def _eager_steps(
        self,
        z: torch.Tensor,
        actions: torch.Tensor,
        past: list[torch.Tensor],
        past_mask: torch.Tensor,
        goal: torch.Tensor,
    ) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor]:
        """k steps: z (B, n, d), actions (B, k, A), past the keys and values
        (depth, 2, B, h, n, Dh) of each of the w-1 frames before the first step, oldest
        first, past_mask (w-1,) 0 for a frame that exists and -inf for one that does not
        -> the k-th prediction, the keys and values of the last min(k, w-1) frames it
        made (same layout), the steps' costs (B, k) (always computed: one graph serves
        both kinds of rollout).
        """
        m, cfg = self.model, self.model.config
        B, k = actions.shape[:2]
        n, D, heads, Dh, w = cfg.num_tokens, cfg.width, cfg.heads, cfg.head_dim, cfg.window
        mods = m.modulation(m.action_encoder(actions)).view(B, k, -1, D)
        mods = (mods + m._scale_offset)[:, :, :, None]  # (B, k, 6*depth+2, 1, D)
        # every frame a step may attend to: (each block's keys and values, lag, mask),
        # where step j's offset from the frame is j + lag; the past frames first, oldest
        # first. The frames made here stay views of their qkv projections: only those
        # returned are copied into the caller's layout.
        frames = [
            ([(kv[i, 0], kv[i, 1]) for i in range(cfg.depth)], w - 1 - p, past_mask[p])
            for p, kv in enumerate(past)
        ]
        costs = []
        for j in range(k):
            seen = [(kv, j + lag, mask) for kv, lag, mask in frames if j + lag <= w - 1]
            zs = (z - m.latent_mean) / m.latent_std  # (B, n, d) standardised
            x = _linear(zs, m.in_proj) + m.spatial_pos  # (B, n, D)
            new_kv = []
            for i, blk in enumerate(m.blocks):
                shift1, scale1, gate1, shift2, scale2, gate2 = mods[
                    :, j, i * _MODS_PER_BLOCK : (i + 1) * _MODS_PER_BLOCK
                ].unbind(1)  # (B, 1, D) each
                h = torch.addcmul(shift1, blk.norm1(x), scale1)
                qkv = _linear(h, blk.qkv).view(B, n, 3, heads, Dh).permute(2, 0, 3, 1, 4)
                q = qkv[0] * Dh**-0.5  # (B, h, n, Dh)
                keys = [qkv[1]] + [kv[i][0] for kv, _, _ in seen]
                values = [qkv[2]] + [kv[i][1] for kv, _, _ in seen]
                biases = [m.time_bias[i, :, 0, None, None]] + [
                    m.time_bias[i, :, lag, None, None] + mask for _, lag, mask in seen
                ]  # (h, 1, 1) each
                att = _attention_in_parts(q, keys, values, biases)  # (B, h, n, Dh)
                x = torch.addcmul(x, gate1, _linear(att.transpose(1, 2).reshape(B, n, D), blk.proj))
                h = torch.addcmul(shift2, blk.norm2(x), scale2)
                x = torch.addcmul(x, gate2, _linear(F.gelu(_linear(h, blk.mlp[0])), blk.mlp[2]))
                new_kv.append((qkv[1], qkv[2]))
            shift, scale = mods[:, j, -2:].unbind(1)  # (B, 1, D)
            out = _linear(torch.addcmul(shift, m.final_norm(x), scale), m.out_proj)  # (B, n, d)
            if cfg.predict_delta:
                out = zs + out
            z = out * m.latent_std + m.latent_mean
            costs.append(goal_cost(z, goal))
            frames.append((new_kv, -j, past_mask.new_zeros(())))
        kept = frames[len(past) :][-(w - 1) :] if w > 1 else []
        new = [torch.stack([torch.stack(pair) for pair in kv]) for kv, _, _ in kept]
        return z, new, torch.stack(costs, dim=1)

    # ------------------------------------------------------------ the rollout
    @torch.no_grad()
    def __call__(
        self,
        latent: torch.Tensor,
        actions: torch.Tensor,
        cache: torch.Tensor,
        goal: torch.Tensor | None = None,
    ) -> torch.Tensor:
        cfg = self.model.config
        B, n, _ = latent.shape
        H, past_frames = actions.shape[1], cfg.window - 1
        Tc = cache.shape[-2] // n
        if Tc > past_frames:
            raise ValueError(
                f"cache: expected at most w-1={past_frames} frames ({past_frames * n} tokens), "
                f"found {cache.shape[-2]} tokens"
            )
        # keys and values per frame, (depth, 2, B, h, n, Dh); zeros for frames before the first
        kv = cache.permute(1, 2, 0, 3, 4, 5)  # (depth, 2, B, h, Lc, Dh)
        # (one tensor per missing frame: aliased inputs would be a graph of their own)
        past = [kv.new_zeros(*kv.shape[:4], n, kv.shape[-1]) for _ in range(past_frames - Tc)] + [
            kv[..., f * n : (f + 1) * n, :].contiguous() for f in range(Tc)
        ]
        mask = [float("-inf")] * (past_frames - Tc) + [0.0] * Tc
        z = latent.contiguous()
        scored = goal is not None
        goal = goal.contiguous() if scored else torch.zeros_like(z)  # unscored: cost unused
        actions = actions.contiguous()
        pad = 2 - B if B < 2 else 0  # a batch of 1 would be specialised: run it as 2 rows
        if pad:
            z, actions, goal = (_pad_rows(x, 0, pad) for x in (z, actions, goal))
            past = [_pad_rows(x, 2, pad) for x in past]
        costs, t = [], 0
        while t < H:
            k = self.steps_per_graph if H - t >= self.steps_per_graph else 1
            chunk = actions[:, t : t + k].contiguous()
            # one graph for every batch size: the rows are the only dynamic dimension
            for tensor, dim in [(z, 0), (chunk, 0), (goal, 0)] + [(x, 2) for x in past]:
                torch._dynamo.mark_dynamic(tensor, dim)
            past_mask = latent.new_tensor(mask)
            z, new, cost = self._steps(z, chunk, past, past_mask, goal)
            past, mask = (past + new)[len(new) :], (mask + [0.0] * len(new))[len(new) :]
            costs.append(cost)
            t += k
        return torch.cat(costs, dim=1)[:B] if scored else z[:B]


def _attention_in_parts(
    q: torch.Tensor, keys: list[torch.Tensor], values: list[torch.Tensor], biases: list
) -> torch.Tensor:
    """softmax(q [K_1 .. K_p]^T + bias) [V_1 .. V_p] without concatenating the parts:
    q (B, h, n, Dh), each K_i, V_i (B, h, m_i, Dh), each bias broadcast to (B, h, n, m_i)."""
    logits = [q @ k.transpose(-1, -2) + b for k, b in zip(keys, biases)]
    top = logits[0].amax(-1, keepdim=True)
    for part in logits[1:]:
        top = torch.maximum(top, part.amax(-1, keepdim=True))
    weights = [(part - top).exp() for part in logits]
    total = sum(e.sum(-1, keepdim=True) for e in weights)
    return sum(e @ v for e, v in zip(weights, values)) / total


def _linear(x: torch.Tensor, layer: torch.nn.Linear) -> torch.Tensor:
    """``layer(x)`` as a matmul and an add: the compiler fuses the bias into the next
    loop instead of copying it into the matmul's output first (measured: ~10% faster)."""
    return x @ layer.weight.t() + layer.bias


def _pad_rows(x: torch.Tensor, dim: int, pad: int) -> torch.Tensor:
    """``x`` with its first row along ``dim`` repeated ``pad`` more times."""
    extra = x.narrow(dim, 0, 1).expand(*[pad if i == dim else -1 for i in range(x.ndim)])
    return torch.cat((x, extra), dim=dim)
