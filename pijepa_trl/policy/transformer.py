"""Octo's block-causal transformer: token layout, attention rules, mask built once.

Token layout of one sequence (Octo's order), with ``L`` task (language)
tokens, ``w`` observation steps of ``n`` observation tokens and ``R`` readout
tokens each::

    [task_1..task_L] [obs_1,1..obs_1,n  readout_1,1..readout_1,R] ... [obs_w,* readout_w,*]

Attention rules (Octo's ``AttentionRule.CAUSAL`` between token groups):

* task tokens attend to task tokens only;
* observation tokens of step ``t`` attend to task tokens and to observation
  tokens of steps ``<= t``;
* readout tokens of step ``t`` attend to task tokens, observation tokens of
  steps ``<= t`` and readout tokens of steps ``<= t`` (themselves included);
* no token other than a readout attends to a readout, so readouts never
  change the task or observation embeddings.

The (S, S) rule mask depends only on ``(L, w, n, R)``: it is built once, at
construction, as a buffer. Per call, only padding (language padding, missing
history steps) is combined with it, by broadcasting.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

#: Token kinds of :func:`block_causal_mask`.
TASK, OBS, READOUT = 0, 1, 2


@dataclass
class TransformerConfig:
    """Sizes of the block-causal transformer."""

    dim: int = 128
    """Token width d_model."""
    depth: int = 4
    """Number of transformer blocks."""
    heads: int = 4
    """Attention heads (must divide ``dim``)."""
    mlp_ratio: float = 4.0
    """MLP hidden width as a multiple of ``dim``."""
    dropout: float = 0.0
    """Dropout on attention weights and MLP outputs (training only)."""

    def __post_init__(self) -> None:
        for name in ("dim", "depth", "heads"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(
                    f"TransformerConfig.{name}: expected a positive int, found {value!r}"
                )
        if self.dim % self.heads:
            raise ValueError(
                f"TransformerConfig: heads ({self.heads}) must divide dim ({self.dim})"
            )
        if self.mlp_ratio <= 0:
            raise ValueError(f"TransformerConfig.mlp_ratio: expected > 0, found {self.mlp_ratio}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"TransformerConfig.dropout: expected in [0, 1), found {self.dropout}")

    @classmethod
    def octo_small(cls) -> TransformerConfig:
        """Octo-Small: 384-d, 12 layers, 6 heads, MLP 1536."""
        return cls(dim=384, depth=12, heads=6, mlp_ratio=4.0)


def token_layout(
    num_task: int, num_steps: int, num_obs: int, num_readout: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Kind (TASK/OBS/READOUT) and time step (-1 for task) of every token, in order.

    Returns:
        ``kind`` (S,) long and ``step`` (S,) long, ``S = L + w * (n + R)``.

    Example:
        >>> kind, step = token_layout(2, 2, 1, 1)
        >>> kind.tolist(), step.tolist()
        ([0, 0, 1, 2, 1, 2], [-1, -1, 0, 0, 1, 1])
    """
    per_step_kind = torch.tensor([OBS] * num_obs + [READOUT] * num_readout)  # (n + R,)
    kind = torch.cat((torch.full((num_task,), TASK), per_step_kind.repeat(num_steps)))
    step = torch.cat(
        (
            torch.full((num_task,), -1),
            torch.arange(num_steps).repeat_interleave(num_obs + num_readout),
        )
    )
    return kind.long(), step.long()


def block_causal_mask(
    num_task: int, num_steps: int, num_obs: int, num_readout: int
) -> torch.Tensor:
    """The (S, S) boolean rule mask: ``mask[i, j]`` is True where token i may attend to j.

    Example:
        >>> m = block_causal_mask(1, 2, 1, 1)  # [task, obs0, ro0, obs1, ro1]
        >>> m.int().tolist()
        [[1, 0, 0, 0, 0], [1, 1, 0, 0, 0], [1, 1, 1, 0, 0], [1, 1, 0, 1, 0], [1, 1, 1, 1, 1]]
    """
    kind, step = token_layout(num_task, num_steps, num_obs, num_readout)
    ki, kj = kind[:, None], kind[None, :]  # (S, 1), (1, S)
    causal = step[None, :] <= step[:, None]  # (S, S) key step <= query step
    task_key = kj == TASK
    obs_key = (kj == OBS) & causal
    readout_key = (kj == READOUT) & causal
    return torch.where(
        ki == TASK,
        task_key,
        torch.where(ki == OBS, task_key | obs_key, task_key | obs_key | readout_key),
    )


class _Block(nn.Module):
    """Pre-norm transformer block: LN -> attention -> residual, LN -> MLP -> residual."""

    def __init__(self, config: TransformerConfig):
        super().__init__()
        self.heads = config.heads
        self.dropout = config.dropout
        self.norm1 = nn.LayerNorm(config.dim)
        self.qkv = nn.Linear(config.dim, 3 * config.dim)
        self.proj = nn.Linear(config.dim, config.dim)
        self.norm2 = nn.LayerNorm(config.dim)
        hidden = int(config.dim * config.mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(config.dim, hidden),
            nn.GELU(),
            nn.Linear(hidden, config.dim),
            nn.Dropout(config.dropout),
        )

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor) -> torch.Tensor:
        b, s, d = x.shape
        qkv = self.qkv(self.norm1(x)).view(b, s, 3, self.heads, d // self.heads)  # (B, S, 3, h, dh)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, h, S, dh)
        p = self.dropout if self.training else 0.0
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=p)
        att = att.transpose(1, 2).reshape(b, s, d)  # (B, S, d)
        x = x + self.proj(att)
        return x + self.mlp(self.norm2(x))


class BlockCausalTransformer(nn.Module):
    """Octo's transformer over ``[task | (obs, readout) x w]`` tokens.

    The token counts are fixed at construction; the rule mask is a buffer.

    Args:
        config: sizes.
        num_task: language tokens L.
        num_steps: observation steps w (history length).
        num_obs: observation tokens per step n.
        num_readout: readout tokens per step R.

    Example:
        >>> net = BlockCausalTransformer(
        ...     config=TransformerConfig(dim=8, depth=1, heads=2),
        ...     num_task=3, num_steps=1, num_obs=4, num_readout=1)
        >>> out = net(torch.zeros(2, 3, 8), torch.zeros(2, 1, 4, 8), torch.zeros(2, 1, 1, 8))
        >>> tuple(out.shape)  # readout embeddings (B, w, R, d)
        (2, 1, 1, 8)
    """

    def __init__(
        self,
        *,
        config: TransformerConfig,
        num_task: int,
        num_steps: int,
        num_obs: int,
        num_readout: int,
    ):
        super().__init__()
        for name, value in (
            ("num_task", num_task),
            ("num_steps", num_steps),
            ("num_obs", num_obs),
            ("num_readout", num_readout),
        ):
            if value < 1:
                raise ValueError(f"BlockCausalTransformer.{name}: expected >= 1, found {value}")
        self.config = config
        self.num_task, self.num_steps = num_task, num_steps
        self.num_obs, self.num_readout = num_obs, num_readout
        self.register_buffer(
            "rule_mask",
            block_causal_mask(num_task, num_steps, num_obs, num_readout),
            persistent=False,
        )
        self._sliced: dict[int, torch.Tensor] = {}
        self.blocks = nn.ModuleList(_Block(config) for _ in range(config.depth))
        self.norm = nn.LayerNorm(config.dim)

    @property
    def num_tokens(self) -> int:
        """Sequence length S."""
        return self.num_task + self.num_steps * (self.num_obs + self.num_readout)

    def rule_mask_for(self, num_task: int) -> torch.Tensor:
        """The (S', S') rule mask with only the first ``num_task`` task tokens.

        A slice of the mask built at construction (dropping trailing task
        tokens, e.g. padding no instruction of the batch uses), cached per size.
        """
        if num_task == self.num_task:
            return self.rule_mask
        if not 1 <= num_task <= self.num_task:
            raise ValueError(f"num_task: expected 1..{self.num_task}, found {num_task}")
        cached = self._sliced.get(num_task)
        if cached is None or cached.device != self.rule_mask.device:
            keep = torch.cat(
                (torch.arange(num_task), torch.arange(self.num_task, self.num_tokens))
            ).to(self.rule_mask.device)
            cached = self.rule_mask[keep][:, keep]
            self._sliced[num_task] = cached
        return cached

    def attention_mask(
        self,
        task_mask: torch.Tensor | None,
        step_mask: torch.Tensor | None,
        batch: int,
        num_task: int | None = None,
    ) -> torch.Tensor:
        """Rule mask combined with padding: (B, 1, S, S) bool, or (S, S) without padding.

        A padded key is masked for every query; every token always sees itself,
        so no row is empty (an all-padding instruction gives no NaN).
        """
        num_task = self.num_task if num_task is None else num_task
        rule = self.rule_mask_for(num_task)
        if task_mask is None and step_mask is None:
            return rule
        device = rule.device
        if task_mask is None:
            task_mask = torch.ones(batch, num_task, dtype=torch.bool, device=device)
        if step_mask is None:
            step_mask = torch.ones(batch, self.num_steps, dtype=torch.bool, device=device)
        per_step = step_mask.repeat_interleave(
            self.num_obs + self.num_readout, dim=1
        )  # (B, w(n+R))
        key_ok = torch.cat((task_mask.bool(), per_step.bool()), dim=1)  # (B, S)
        eye = torch.eye(rule.shape[0], dtype=torch.bool, device=device)
        mask = (rule & key_ok[:, None, :]) | eye  # (B, S, S)
        return mask[:, None]  # (B, 1, S, S) broadcast over heads

    def forward(
        self,
        task: torch.Tensor,
        obs: torch.Tensor,
        readout: torch.Tensor,
        task_mask: torch.Tensor | None = None,
        step_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Run the blocks; return the readout embeddings.

        Args:
            task: (B, L', d) embedded language tokens, L' <= L (trailing task
                tokens may be dropped when no row of the batch uses them).
            obs: (B, w, n, d) embedded observation tokens.
            readout: (B, w, R, d) readout tokens (position embeddings added).
            task_mask: (B, L') bool, True for real language tokens.
            step_mask: (B, w) bool, True for real (not padded) history steps.

        Returns:
            (B, w, R, d) readout embeddings after the final LayerNorm.
        """
        b, num_task = task.shape[0], task.shape[1]
        steps = torch.cat((obs, readout), dim=2)  # (B, w, n+R, d)
        x = torch.cat((task, steps.flatten(1, 2)), dim=1)  # (B, S', d)
        mask = self.attention_mask(task_mask, step_mask, b, num_task)
        for block in self.blocks:
            x = block(x, mask)
        x = self.norm(x)
        per_step = x[:, num_task:].view(b, self.num_steps, self.num_obs + self.num_readout, -1)
        return per_step[:, :, self.num_obs :]  # (B, w, R, d)
