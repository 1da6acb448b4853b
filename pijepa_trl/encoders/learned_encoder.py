"""The embedded learned encoder: a small CNN trained self-supervised on NavWorld frames.

It is the analogue, on the embedded benchmark, of a frozen foundation encoder
(DINOv2, V-JEPA 2): trained once from frames alone (no poses, no actions; see
:mod:`pijepa_trl.encoders.self_supervised`), then frozen. Its weights ship with
the package (``pijepa_trl/encoders/weights/navworld_learned.pt``, 1.0 MB),
with the command that reproduces them in their metadata.

Architecture (``LearnedEncoderConfig``): ``len(channels)`` stride-2 convolutions
with GELU (5x5 first, 3x3 after) take a 64x64 frame to a 4x4 feature map; a
1x1 convolution maps each cell to ``dim`` channels, one token per cell
(16 x 64 by default, like the random-feature encoder, so a world model sized
for one fits the other). :class:`~pijepa_trl.encoders.frozen.FrozenEncoder`
applies its usual preprocessing and per-token LayerNorm around it; training
goes through the same LayerNorm, so the distance it learns is the planner's
cost.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from pijepa_trl.encoders.checkpoints import load_error
from pijepa_trl.io import atomic_torch_save

#: The shipped weights (reproduced by the command in their ``metadata``).
SHIPPED_WEIGHTS = Path(__file__).with_name("weights") / "navworld_learned.pt"


#: Attention heads of each token-mixing block (``LearnedEncoderConfig.mixing``).
MIXING_HEADS = 4


@dataclass
class LearnedEncoderConfig:
    """Architecture of the embedded learned encoder."""

    image_size: tuple[int, int] = (64, 64)
    """(H, W) the frames are resized to."""
    channels: tuple[int, ...] = (32, 64, 128, 128)
    """Channels of the stride-2 convolutions (5x5 first, 3x3 after)."""
    dim: int = 64
    """Channels per output token."""
    pool: int = 1
    """Average-pooling factor before the token projection (2: an 8x8 map pooled to 4x4
    tokens, which anti-aliases them: a small move changes them smoothly)."""
    mixing: int = 0
    """Transformer blocks over the tokens after the projection (0: none, the shipped
    encoder). The convolutions give each token about half the frame; a block lets every
    token see all of it, so a token can describe the place rather than its cell."""

    def __post_init__(self) -> None:
        self.image_size = tuple(int(s) for s in self.image_size)
        self.channels = tuple(int(c) for c in self.channels)
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"image_size must be (H, W) positive, found {self.image_size}")
        if not self.channels or min(self.channels) < 1:
            raise ValueError(f"channels must be non-empty and positive, found {self.channels}")
        if self.dim < 1 or self.pool < 1:
            raise ValueError(f"dim and pool must be >= 1, found {self.dim}, {self.pool}")
        if self.mixing < 0:
            raise ValueError(f"mixing must be >= 0, found {self.mixing}")
        if self.mixing and self.dim % MIXING_HEADS:
            raise ValueError(f"dim must be a multiple of {MIXING_HEADS} to mix, found {self.dim}")
        stride = 2 ** len(self.channels) * self.pool
        if self.image_size[0] % stride or self.image_size[1] % stride:
            raise ValueError(
                f"image_size {self.image_size} must be divisible by 2**len(channels) * pool "
                f"= {stride}"
            )

    def grid(self) -> tuple[int, int]:
        """(rows, cols) of the token grid."""
        stride = 2 ** len(self.channels) * self.pool
        return self.image_size[0] // stride, self.image_size[1] // stride


class LearnedConvBackbone(nn.Module):
    """Normalised ``(B, 3, H, W)`` -> ``(B, rows * cols, dim)`` tokens of a trained CNN.

    Example:
        >>> net = LearnedConvBackbone(config=LearnedEncoderConfig())
        >>> net(torch.zeros(2, 3, 64, 64)).shape, net.tokens_shape((64, 64))
        (torch.Size([2, 16, 64]), (16, 64))
    """

    def __init__(self, *, config: LearnedEncoderConfig | None = None):
        super().__init__()
        self.config = config = config or LearnedEncoderConfig()
        convs, c_in = [], 3
        for i, c_out in enumerate(config.channels):
            k = 5 if i == 0 else 3
            convs.append(nn.Conv2d(c_in, c_out, k, stride=2, padding=k // 2))
            c_in = c_out
        self.convs = nn.ModuleList(convs)
        self.head = nn.Conv2d(c_in, config.dim, 1)
        rows, cols = config.grid()
        if config.mixing:  # a learned position per cell: the blocks alone do not know them
            self.position = nn.Parameter(torch.zeros(1, rows * cols, config.dim))
        self.mixers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                config.dim,
                MIXING_HEADS,
                dim_feedforward=2 * config.dim,
                dropout=0.0,
                activation="gelu",
                batch_first=True,
                norm_first=True,
            )
            for _ in range(config.mixing)
        )

    def tokens_shape(self, image_hw=None) -> tuple[int, int]:
        """(n, d): fixed by the grid and dim (inputs are resized to ``image_size``)."""
        rows, cols = self.config.grid()
        return rows * cols, self.config.dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv in self.convs:
            x = F.gelu(conv(x))  # (B, C, H / 2^k, W / 2^k)
        if self.config.pool > 1:
            x = F.avg_pool2d(x, self.config.pool)  # (B, C, rows, cols)
        x = self.head(x)  # (B, dim, rows, cols): a 1x1 conv commutes with the pooling
        x = x.flatten(2).transpose(1, 2)  # (B, rows * cols, dim)
        if self.mixers:
            x = x + self.position
            for block in self.mixers:
                x = block(x)  # every token attends to every cell
        return x


def save_backbone(path: str | Path, backbone: LearnedConvBackbone, metadata: dict) -> None:
    """Write ``{"config", "state_dict", "metadata"}`` atomically (plain types only)."""
    state = {
        "format": "pijepa_trl.learned_encoder/1",
        "config": dataclasses.asdict(backbone.config),
        "state_dict": {k: v.detach().cpu().clone() for k, v in backbone.state_dict().items()},
        "metadata": metadata,
    }
    atomic_torch_save(path, state)


def load_backbone(path: str | Path) -> tuple[LearnedConvBackbone, dict]:
    """(backbone, metadata) from a file written by :func:`save_backbone` (never runs code)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: expected a learned-encoder checkpoint (pijepa train-encoder)"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a corrupt file or a pickle that is not plain data
        raise ValueError(
            f"{path}: expected a learned-encoder checkpoint (pijepa train-encoder), found a "
            f"file that does not load ({load_error(e)})"
        ) from e
    if not isinstance(state, dict) or state.get("format") != "pijepa_trl.learned_encoder/1":
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(
            f"{path}: expected a learned-encoder checkpoint (format "
            f"'pijepa_trl.learned_encoder/1', written by pijepa train-encoder), found {found!r}"
        )
    backbone = LearnedConvBackbone(config=LearnedEncoderConfig(**state["config"]))
    backbone.load_state_dict(state["state_dict"])
    return backbone, dict(state.get("metadata", {}))
