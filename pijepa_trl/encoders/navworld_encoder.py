"""The embedded default encoder: fixed-seed random convolutional features.

Construction (all weights drawn once from ``torch.Generator().manual_seed(seed)``,
never trained, nothing downloaded):

1. the frame, resized to ``image_size`` (64x64) and ImageNet-normalised, goes
   through ``len(channels)`` stride-2 5x5 convolutions with ReLU (He-normal
   weights, so activations keep their scale; (16, 32) channels by default);
2. the feature map is average-pooled onto a ``grid`` (4x4) of cells and a
   random 1x1 projection maps each cell to ``dim`` channels; each cell is one
   token, giving ``grid[0] * grid[1]`` tokens of ``dim`` values (16 x 64 by
   default). (Pooling first is exact: a 1x1 projection commutes with it.)

Why it serves planning: a random ReLU network is Lipschitz and, like a random
projection, roughly preserves distances between its inputs; the pooling makes
it a map of a *low-pass* version of the image, whose distance changes smoothly
with the camera pose (a small step or turn moves edges and colours a little),
while the 4x4 grid keeps *where* things are in view, so a turn (content moving
sideways) and a step forward (content growing) both move the tokens. The world
model then has a smooth target to predict, and the planning cost (squared
token distance to the goal) decreases as the pose approaches the goal's.
Measured (``benchmarks/bench_encoder.py``, tests/encoders/test_pose_metric.py):
over frame pairs of the same NavWorld episode < 2 m apart, Spearman(latent
distance, pose distance) is about 0.8 (raw 8x8-pooled pixels: the same). Over
random pose pairs from anywhere in a world with arbitrary turns it is only
about 0.2 (raw pixels too): what is in view dominates the size of the change.
It is not a semantic encoder: two places
that look alike get close latents, which is also true of a frozen DINOv2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from pijepa_trl.configuration import check_field_types


@dataclass
class NavWorldEncoderConfig:
    """Architecture of the embedded random-feature encoder."""

    image_size: tuple[int, int] = (64, 64)
    """(H, W) the frames are resized to before the convolutions."""
    grid: tuple[int, int] = (4, 4)
    """Token grid (rows, cols): the output has grid[0] * grid[1] tokens."""
    dim: int = 64
    """Channels per token."""
    channels: tuple[int, ...] = (16, 32)
    """Channels of the stride-2 5x5 convolutions, in order."""
    seed: int = 0
    """Seed of the weights; a different seed is a different encoder."""

    def __post_init__(self) -> None:
        check_field_types(self)  # the values may come from JSON (encode --options)
        self.image_size = tuple(self.image_size)  # JSON gives lists
        self.grid = tuple(self.grid)
        self.channels = tuple(self.channels)
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"image_size must be (H, W) positive, found {self.image_size}")
        if len(self.grid) != 2 or min(self.grid) < 1:
            raise ValueError(f"grid must be (rows, cols) positive, found {self.grid}")
        if self.dim < 1:
            raise ValueError(f"dim must be >= 1, found {self.dim}")
        if not self.channels or min(self.channels) < 1:
            raise ValueError(
                f"channels must be a non-empty tuple of positive ints, found {self.channels}"
            )
        stride = 2 ** len(self.channels)
        feat = (self.image_size[0] // stride, self.image_size[1] // stride)
        if feat[0] < self.grid[0] or feat[1] < self.grid[1]:
            raise ValueError(
                f"image_size {self.image_size} gives a {feat} feature map after {len(self.channels)} "
                f"stride-2 convolutions, smaller than the token grid {self.grid}; "
                "use a larger image_size, fewer channels entries or a smaller grid"
            )


class RandomConvBackbone(nn.Module):
    """Normalised ``(B, 3, H, W)`` -> ``(B, grid_h * grid_w, dim)`` random conv features.

    Example:
        >>> net = RandomConvBackbone(config=NavWorldEncoderConfig())
        >>> net(torch.zeros(2, 3, 64, 64)).shape, net.tokens_shape((64, 64))
        (torch.Size([2, 16, 64]), (16, 64))
    """

    def __init__(self, *, config: NavWorldEncoderConfig | None = None):
        super().__init__()
        self.config = config = config or NavWorldEncoderConfig()
        gen = torch.Generator().manual_seed(config.seed)
        layers = []
        c_in = 3
        for c_out in config.channels:
            layers.append(self._conv(c_in, c_out, 5, 2, gen))
            c_in = c_out
        self.convs = nn.ModuleList(layers)
        self.head = self._conv(c_in, config.dim, 1, 1, gen)

    @staticmethod
    def _conv(c_in: int, c_out: int, k: int, stride: int, gen: torch.Generator) -> nn.Conv2d:
        conv = nn.Conv2d(c_in, c_out, k, stride=stride, padding=k // 2)
        fan_in = c_in * k * k
        with torch.no_grad():
            conv.weight.copy_(
                torch.randn(conv.weight.shape, generator=gen) * math.sqrt(2.0 / fan_in)
            )
            conv.bias.copy_((torch.rand(conv.bias.shape, generator=gen) - 0.5) * 0.2)
        return conv

    def tokens_shape(self, image_hw) -> tuple[int, int]:
        """(n, d): fixed by the grid and dim."""
        return self.config.grid[0] * self.config.grid[1], self.config.dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv in self.convs:
            x = F.relu(conv(x))  # (B, C, H / 2^k, W / 2^k)
        x = F.adaptive_avg_pool2d(x, self.config.grid)  # (B, C, gh, gw)
        x = self.head(x)  # (B, dim, gh, gw): a 1x1 conv commutes with the average pooling
        return x.flatten(2).transpose(1, 2)  # (B, gh * gw, dim)
