"""The frozen-encoder interface: a TensorDictModule ``pixels -> latent``.

Every image encoder of the library (DINOv2, V-JEPA 2, the embedded NavWorld
default) is a *backbone* (an ``nn.Module`` mapping normalised float images
``(B, 3, H, W)`` to tokens ``(B, n, d)``) wrapped by :class:`FrozenEncoder`,
which adds what every consumer needs:

- preprocessing: uint8 ``(..., H, W, 3)`` -> float in [0, 1] -> resize to the
  backbone's resolution with the shared resize policy (``resize_policy``:
  centre crop to the aspect ratio then resize, or squash; the importers apply
  the same one, :mod:`pijepa_trl.data.resize`) -> per-channel mean/std
  (ImageNet by default);
- freezing: the backbone's parameters are turned into non-persistent buffers
  (:func:`freeze_module`). They never require grad, never appear in
  ``.parameters()`` of the encoder or of any module that holds it (so an
  optimiser built from a parent's parameters cannot touch them), are not part
  of a parent's ``state_dict`` (a world-model checkpoint does not carry a
  300M-parameter encoder), and still follow ``.to(device)``;
- eval mode forced: ``.train()`` is a no-op, so dropout/drop-path stay off;
- an optional LayerNorm without affine on the output tokens (the paper's);
- chunked batching over any leading batch shape, on the module's device.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn

from pijepa_trl import keys
from pijepa_trl.configuration import check_field_types
from pijepa_trl.data.resize import (
    DEFAULT_RESIZE,
    check_image_size,
    check_resize_policy,
    resize_tensor,
)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_RESIZE_MODES = ("bilinear", "bicubic", "area", "nearest")


@dataclass
class FrozenEncoderConfig:
    """Preprocessing and output options shared by every frozen image encoder."""

    image_size: tuple[int, int] | int = (224, 224)
    """(H, W) (or one int, square) the backbone sees; inputs of another size are resized to it."""
    mean: tuple[float, float, float] = IMAGENET_MEAN
    """Per-channel mean subtracted after scaling pixels to [0, 1]."""
    std: tuple[float, float, float] = IMAGENET_STD
    """Per-channel std divided after subtracting the mean."""
    layer_norm: bool = True
    """Apply a LayerNorm without affine parameters to every output token (the paper does)."""
    chunk_size: int = 64
    """Frames per backbone call; larger batches are split into chunks of this size."""
    resize_mode: str = "bilinear"
    """Interpolation used to resize inputs: bilinear, bicubic (both antialiased), area or nearest."""
    resize_policy: str = DEFAULT_RESIZE
    """How inputs of another aspect ratio are resized: ``"crop"`` (centre crop, then resize)
    or ``"squash"`` (:mod:`pijepa_trl.data.resize`, the importers' policy)."""
    out_dtype: torch.dtype = torch.float32
    """dtype of the returned tokens (the backbone may run in another one)."""

    def __post_init__(self) -> None:
        check_field_types(self)  # the values may come from JSON (encode --options)
        self.image_size = check_image_size(self.image_size)
        check_resize_policy(self.resize_policy)
        if len(self.mean) != 3 or len(self.std) != 3:
            raise ValueError(f"mean and std need 3 values (RGB), found {self.mean} and {self.std}")
        if min(self.std) <= 0:
            raise ValueError(f"std must be positive, found {self.std}")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, found {self.chunk_size}")
        if self.resize_mode not in _RESIZE_MODES:
            raise ValueError(
                f"resize_mode must be one of {_RESIZE_MODES}, found {self.resize_mode!r}"
            )


def freeze_module(module: nn.Module) -> nn.Module:
    """Turn every parameter of ``module`` into a non-persistent buffer, in place.

    The values are kept; they stop being parameters, so no optimiser built from
    ``.parameters()`` (of ``module`` or of any parent) can see them, they never
    require grad, and they are left out of ``state_dict``. ``.to()`` still moves
    them. Returns ``module``.

    Example:
        >>> lin = freeze_module(nn.Linear(2, 3))
        >>> list(lin.parameters()), lin.weight.requires_grad, lin(torch.ones(1, 2)).shape
        ([], False, torch.Size([1, 3]))
    """
    for sub in module.modules():
        for name, param in list(sub._parameters.items()):
            if param is None:  # e.g. Linear(bias=False): None entries are not parameters
                continue
            del sub._parameters[name]
            sub.register_buffer(name, param.detach().requires_grad_(False), persistent=False)
    return module.eval()


@dataclass
class EncoderSpec:
    """How an encoder was built: recorded in feature caches so they can be checked."""

    name: str
    """Registry name (``navworld``, ``dinov2_vits14``, ``vjepa2_vitl``...)."""
    weights: str | None = None
    """The weights file or folder it was loaded from (None for embedded encoders)."""
    options: dict = field(default_factory=dict)
    """The keyword options it was built with (JSON-serialisable)."""

    def to_json(self) -> dict:
        """A JSON-serialisable dict."""
        return {"name": self.name, "weights": self.weights, "options": dict(self.options)}


class _EncoderCore(nn.Module):
    """uint8 ``(..., H, W, 3)`` -> tokens ``(..., n, d)``: preprocess, backbone, norm."""

    def __init__(self, *, backbone: nn.Module, config: FrozenEncoderConfig):
        super().__init__()
        self.config = config
        self.backbone = freeze_module(backbone)
        mean = torch.tensor(config.mean, dtype=torch.float32).view(1, 3, 1, 1)
        std = torch.tensor(config.std, dtype=torch.float32).view(1, 3, 1, 1)
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)

    def train(self, mode: bool = True) -> _EncoderCore:
        return super().train(False)

    @property
    def device(self) -> torch.device:
        return self.mean.device

    def tokens_shape(self) -> tuple[int, int]:
        return tuple(int(s) for s in self.backbone.tokens_shape(self.config.image_size))

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 -> (B, 3, h, w) normalised float on the module's device."""
        x = frames.to(self.device, non_blocking=True)
        x = x.permute(0, 3, 1, 2).float().div_(255.0)  # (B, 3, H, W)
        x = resize_tensor(
            x, self.config.image_size, self.config.resize_policy, mode=self.config.resize_mode
        )
        x = (x - self.mean) / self.std
        for buf in self.backbone.buffers():  # run in the backbone's float dtype (e.g. half)
            if buf.is_floating_point():
                return x.to(buf.dtype)
        return x

    @torch.no_grad()
    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if not isinstance(pixels, torch.Tensor):
            raise TypeError(
                f"{keys.PIXELS}: expected a uint8 tensor (..., H, W, 3), found {type(pixels).__name__}"
            )
        if pixels.ndim < 3 or pixels.shape[-1] != 3:
            raise ValueError(
                f"{keys.PIXELS}: expected shape (..., H, W, 3), found {tuple(pixels.shape)}"
            )
        if pixels.dtype != torch.uint8:
            raise ValueError(f"{keys.PIXELS}: expected dtype uint8, found {pixels.dtype}")
        lead = pixels.shape[:-3]
        flat = pixels.reshape(-1, *pixels.shape[-3:])  # (B, H, W, 3)
        n, d = self.tokens_shape()
        out = torch.empty(flat.shape[0], n, d, dtype=self.config.out_dtype, device=self.device)
        step = self.config.chunk_size
        for start in range(0, flat.shape[0], step):
            tokens = self.backbone(self.preprocess(flat[start : start + step]))  # (b, n, d)
            if self.config.layer_norm:
                tokens = F.layer_norm(tokens.float(), (tokens.shape[-1],))
            out[start : start + step] = tokens.to(self.config.out_dtype)
        return out.reshape(*lead, n, d)  # (..., n, d)


class FrozenEncoder(TensorDictModule):
    """A frozen image encoder: reads ``keys.PIXELS`` (..., H, W, 3) uint8, writes ``keys.LATENT`` (..., n, d).

    Build one with :func:`pijepa_trl.encoders.load_encoder`; this class wraps
    any backbone with a ``tokens_shape((H, W)) -> (n, d)`` method.

    Args:
        backbone: maps normalised ``(B, 3, H, W)`` float images to ``(B, n, d)`` tokens.
        config: preprocessing/output options.
        spec: how it was built (name, weights, options), recorded by feature caches.
        in_key / out_key: TensorDict keys (default ``keys.PIXELS`` / ``keys.LATENT``).

    Example:
        >>> from tensordict import TensorDict
        >>> from pijepa_trl.encoders import load_encoder
        >>> enc = load_encoder("navworld")
        >>> td = TensorDict({"pixels": torch.zeros(2, 5, 64, 64, 3, dtype=torch.uint8)}, [2, 5])
        >>> enc(td)["latent"].shape, enc.tokens_shape(), list(enc.parameters())
        (torch.Size([2, 5, 16, 64]), (16, 64), [])
    """

    def __init__(
        self,
        *,
        backbone: nn.Module,
        config: FrozenEncoderConfig,
        spec: EncoderSpec | None = None,
        in_key=keys.PIXELS,
        out_key=keys.LATENT,
    ):
        super().__init__(
            module=_EncoderCore(backbone=backbone, config=config),
            in_keys=[in_key],
            out_keys=[out_key],
        )
        self.config = config
        self.spec = spec if spec is not None else EncoderSpec(name=type(backbone).__name__)

    def train(self, mode: bool = True) -> FrozenEncoder:
        """No-op: a frozen encoder always stays in eval mode."""
        return super().train(False)

    @property
    def device(self) -> torch.device:
        """The device the encoder runs on (move it with ``.to(device)``)."""
        return self.module.device

    @property
    def backbone(self) -> nn.Module:
        """The wrapped backbone (frozen)."""
        return self.module.backbone

    def tokens_shape(self, image_hw: Sequence[int] | None = None) -> tuple[int, int]:
        """(n, d) of the output tokens. Inputs are resized, so ``image_hw`` does not change it."""
        return self.module.tokens_shape()

    def encode(self, pixels: torch.Tensor) -> torch.Tensor:
        """Tensor in, tensor out: uint8 ``(..., H, W, 3)`` -> float ``(..., n, d)``."""
        return self.module(pixels)
