"""Configuration of the JEPA world-model predictor."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class PredictorConfig:
    """Shape and size of :class:`~pijepa_trl.world_model.FrameCausalPredictor`.

    Example:
        >>> PredictorConfig(num_tokens=4, token_dim=8, width=16, depth=1, heads=2).head_dim
        8
        >>> PredictorConfig(width=30, heads=4)
        Traceback (most recent call last):
        ...
        ValueError: width: expected a multiple of heads=4, found 30
    """

    num_tokens: int = 16
    """n: spatial tokens per frame (the encoder's tokens_shape[0])."""
    token_dim: int = 64
    """d: dimension of each latent token (the encoder's tokens_shape[1])."""
    width: int = 64
    """D: transformer width the tokens are projected to."""
    depth: int = 2
    """Number of transformer blocks. 2 rather than 3: trained for the same time (2150
    steps against 1500), 2 blocks predict better on the seed-7 tuning store (8-step MSE
    0.410 / 0.414 of copying against 0.418 / 0.422, two training seeds), and a plan
    costs about a quarter less (docs/results.md, "More data for the world model")."""
    heads: int = 4
    """Attention heads per block."""
    window: int = 3
    """w: frames a token attends to (its own and the w-1 before); also the env's context length."""
    action_dim: int = 4
    """A: action dimension (dx, dy, sin dpsi, cos dpsi), normalised local frame."""
    action_hidden: int = 64
    """Hidden width of the action encoder MLP A_psi."""
    mlp_ratio: float = 2.0
    """Hidden width of each block's MLP as a multiple of ``width``."""
    predict_delta: bool = True
    """Predict z_{t+1} - z_t (so the untrained model copies the last frame) instead of z_{t+1}."""

    def __post_init__(self) -> None:
        for name in (
            "num_tokens",
            "token_dim",
            "width",
            "depth",
            "heads",
            "window",
            "action_dim",
            "action_hidden",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: expected a positive int, found {v!r}")
        if self.width % self.heads:
            raise ValueError(
                f"width: expected a multiple of heads={self.heads}, found {self.width}"
            )
        if not self.mlp_ratio > 0:
            raise ValueError(f"mlp_ratio: expected > 0, found {self.mlp_ratio!r}")

    @property
    def head_dim(self) -> int:
        """Width of one attention head."""
        return self.width // self.heads

    @property
    def cache_shape(self) -> tuple[int, int, int, int, int]:
        """Per-sample shape of a full KV cache: (depth, 2, heads, (w-1)*n, head_dim)."""
        return (self.depth, 2, self.heads, (self.window - 1) * self.num_tokens, self.head_dim)
