"""DINOv2 ViTs (pure torch), loading the official checkpoints and Hugging Face folders.

The module's parameter names are the facebookresearch/dinov2 state-dict layout
(``cls_token``, ``pos_embed``, ``mask_token``, ``register_tokens`` for ``*_reg``,
``patch_embed.proj``, ``blocks.N.{norm1, attn.qkv, attn.proj, ls1.gamma, norm2,
mlp.fc1, mlp.fc2 | mlp.w12, mlp.w3, ls2.gamma}``, ``norm``), so
``dinov2_vits14_pretrain.pth`` loads as is (``blocks.C.N.`` chunked keys and
``module.``/``backbone.`` prefixes are accepted). A Hugging Face ``Dinov2Model``
(or ``Dinov2WithRegistersModel``) folder is read with transformers and its
weights renamed into that layout.

Output: the final-normed patch tokens, without CLS and register tokens:
``(B, (H / 14) * (W / 14), dim)``, 256 x 384 for ViT-S/14 at 224x224.
Position embeddings (trained at 518 = 37 x 14) are interpolated bicubically to
the input's patch grid the way the source does it: the official non-register
models scale by ``(grid + 0.1) / 37`` without antialiasing; the register models
and Hugging Face folders resize to the grid (registers: antialiased). Outputs
therefore match the implementation the weights came from.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, fields
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from pijepa_trl.encoders.checkpoints import (
    arch_config,
    check_fits,
    check_hf_fields,
    join_fused,
    load_exact,
    quiet_transformers,
    read_state_dict,
    strip_prefixes,
    weights_path,
)
from pijepa_trl.encoders.vit_layers import Block

#: name -> (dim, depth, heads, ffn)
_SIZES = {
    "s": (384, 12, 6, "mlp"),
    "b": (768, 12, 12, "mlp"),
    "l": (1024, 24, 16, "mlp"),
    "g": (1536, 40, 24, "swiglu"),
}
DINOV2_ARCHS = {
    f"dinov2_vit{s}14{reg}": {
        "dim": d,
        "depth": n,
        "heads": h,
        "ffn": f,
        "num_registers": 4 if reg else 0,
        "interpolate_offset": 0.0 if reg else 0.1,
        "interpolate_antialias": bool(reg),
    }
    for s, (d, n, h, f) in _SIZES.items()
    for reg in ("", "_reg")
}


@dataclass
class DINOv2Config:
    """Architecture of a DINOv2 ViT (defaults: ViT-S/14)."""

    dim: int = 384
    """Token width."""
    depth: int = 12
    """Number of blocks."""
    heads: int = 6
    """Attention heads."""
    patch_size: int = 14
    """Patch side in pixels."""
    mlp_ratio: float = 4.0
    """MLP hidden width / dim."""
    ffn: str = "mlp"
    """``mlp`` (S/B/L) or ``swiglu`` (g, fused ``w12``/``w3``)."""
    num_registers: int = 0
    """Register tokens (4 for the ``*_reg`` models)."""
    pos_grid: int = 37
    """Side of the trained position-embedding grid (518 / 14 = 37)."""
    interpolate_offset: float = 0.1
    """Official interpolation: scale factor (grid + offset) / pos_grid; 0 resizes to the grid."""
    interpolate_antialias: bool = False
    """Antialiased bicubic interpolation of the position embeddings."""
    eps: float = 1e-6
    """LayerNorm epsilon."""

    def __post_init__(self) -> None:
        for name in ("dim", "depth", "heads", "patch_size", "pos_grid"):
            if getattr(self, name) < 1:
                raise ValueError(f"DINOv2Config.{name} must be >= 1, found {getattr(self, name)}")
        if self.dim % self.heads:
            raise ValueError(
                f"DINOv2Config: dim {self.dim} is not a multiple of heads {self.heads}"
            )
        if self.ffn not in ("mlp", "swiglu"):
            raise ValueError(f"DINOv2Config.ffn must be 'mlp' or 'swiglu', found {self.ffn!r}")
        if self.num_registers < 0:
            raise ValueError(f"DINOv2Config.num_registers must be >= 0, found {self.num_registers}")


class _PatchEmbed(nn.Module):
    def __init__(self, dim: int, patch: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # (B, N, D)


class DINOv2ViT(nn.Module):
    """DINOv2 backbone: normalised ``(B, 3, H, W)`` -> patch tokens ``(B, N, dim)``.

    Example:
        >>> net = DINOv2ViT(config=DINOv2Config(dim=32, depth=1, heads=2, pos_grid=4))
        >>> net(torch.zeros(2, 3, 28, 42)).shape, net.tokens_shape((224, 224))
        (torch.Size([2, 6, 32]), (256, 32))
    """

    def __init__(self, *, config: DINOv2Config | None = None):
        super().__init__()
        self.config = c = config or DINOv2Config()
        self.patch_embed = _PatchEmbed(c.dim, c.patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c.dim))
        self.pos_embed = nn.Parameter(torch.randn(1, 1 + c.pos_grid**2, c.dim) * 0.02)
        if c.num_registers:
            self.register_tokens = nn.Parameter(torch.zeros(1, c.num_registers, c.dim))
        self.mask_token = nn.Parameter(
            torch.zeros(1, c.dim)
        )  # unused at inference, part of the layout
        self.blocks = nn.ModuleList(
            Block(c.dim, c.heads, mlp_ratio=c.mlp_ratio, ffn=c.ffn, layer_scale=True, eps=c.eps)
            for _ in range(c.depth)
        )
        self.norm = nn.LayerNorm(c.dim, eps=c.eps)

    def tokens_shape(self, image_hw) -> tuple[int, int]:
        """(n, d) for an input of ``image_hw`` pixels."""
        p = self.config.patch_size
        return (image_hw[0] // p) * (image_hw[1] // p), self.config.dim

    def interpolate_pos_encoding(self, grid_h: int, grid_w: int) -> torch.Tensor:
        """(1, 1 + grid_h * grid_w, dim) position embeddings for a grid_h x grid_w patch grid."""
        c = self.config
        pos = self.pos_embed
        if grid_h * grid_w == c.pos_grid**2 and grid_h == grid_w:
            return pos
        cls_pos, patch_pos = pos[:, :1].float(), pos[:, 1:].float()
        patch_pos = patch_pos.reshape(1, c.pos_grid, c.pos_grid, c.dim).permute(
            0, 3, 1, 2
        )  # (1, D, M, M)
        if c.interpolate_offset:
            scale = (
                (grid_h + c.interpolate_offset) / c.pos_grid,
                (grid_w + c.interpolate_offset) / c.pos_grid,
            )
            kwargs = {"scale_factor": scale}
        else:
            kwargs = {"size": (grid_h, grid_w)}
        patch_pos = F.interpolate(
            patch_pos, mode="bicubic", antialias=c.interpolate_antialias, **kwargs
        )
        if tuple(patch_pos.shape[-2:]) != (grid_h, grid_w):
            raise ValueError(
                f"position interpolation gave {tuple(patch_pos.shape[-2:])}, expected {(grid_h, grid_w)}"
            )
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, c.dim)  # (1, N, D)
        return torch.cat([cls_pos, patch_pos], dim=1).to(pos.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, _, H, W = x.shape
        p = self.config.patch_size
        tokens = self.patch_embed(x)  # (B, N, D)
        tokens = torch.cat([self.cls_token.expand(B, -1, -1), tokens], dim=1)  # (B, 1 + N, D)
        tokens = tokens + self.interpolate_pos_encoding(H // p, W // p)
        r = self.config.num_registers
        if r:
            regs = self.register_tokens.expand(B, -1, -1)
            tokens = torch.cat([tokens[:, :1], regs, tokens[:, 1:]], dim=1)  # (B, 1 + R + N, D)
        for blk in self.blocks:
            tokens = blk(tokens)
        return self.norm(tokens)[:, 1 + r :]  # (B, N, D)


_CHUNKED = re.compile(r"^blocks\.\d+\.(\d+)\.")


def _official_keys(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    state = strip_prefixes(state, ["module.", "backbone."])
    # block_chunks > 0 checkpoints: blocks.<chunk>.<i>. -> blocks.<i>.
    return {_CHUNKED.sub(r"blocks.\1.", k): v for k, v in state.items()}


def hf_to_official(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename a Hugging Face ``Dinov2Model`` state dict into the official layout.

    Handles both transformers naming families (``attention.attention.query`` /
    ``attention.output.dense`` / ``mlp.weights_in``, and ``attention.q_proj`` /
    ``o_proj`` / ``mlp.gate_proj``+``up_proj``).
    """
    out: dict[str, torch.Tensor] = {}
    parts: dict[str, dict[str, torch.Tensor]] = {}
    simple = {
        "embeddings.cls_token": "cls_token",
        "embeddings.mask_token": "mask_token",
        "embeddings.position_embeddings": "pos_embed",
        "embeddings.register_tokens": "register_tokens",
        "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
        "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
        "layernorm.weight": "norm.weight",
        "layernorm.bias": "norm.bias",
    }
    layer_map = {
        "norm1": "norm1",
        "norm2": "norm2",
        "layer_scale1.lambda1": "ls1.gamma",
        "layer_scale2.lambda1": "ls2.gamma",
        "attention.output.dense": "attn.proj",
        "attention.o_proj": "attn.proj",
        "mlp.fc1": "mlp.fc1",
        "mlp.fc2": "mlp.fc2",
        "mlp.weights_in": "mlp.w12",
        "mlp.weights_out": "mlp.w3",
        "mlp.down_proj": "mlp.w3",
    }
    fused = {  # pieces concatenated along dim 0, in order
        "attention.attention.query": ("attn.qkv", 0),
        "attention.attention.key": ("attn.qkv", 1),
        "attention.attention.value": ("attn.qkv", 2),
        "attention.q_proj": ("attn.qkv", 0),
        "attention.k_proj": ("attn.qkv", 1),
        "attention.v_proj": ("attn.qkv", 2),
        "mlp.gate_proj": ("mlp.w12", 0),
        "mlp.up_proj": ("mlp.w12", 1),
    }
    for key, val in state.items():
        if key in simple:
            out[simple[key]] = val
            continue
        m = re.match(r"^encoder\.layer\.(\d+)\.(.+)\.(weight|bias|lambda1)$", key)
        if m is None:
            out[key] = val  # left as is: reported as unexpected by load_exact
            continue
        i, name, kind = m.groups()
        if kind == "lambda1":
            name, kind = f"{name}.lambda1", ""
        if name in layer_map:
            new = f"blocks.{i}.{layer_map[name]}"
            out[f"{new}.{kind}" if kind else new] = val
        elif name in fused:
            target, pos = fused[name]
            parts.setdefault(f"blocks.{i}.{target}.{kind}", {})[pos] = val
        else:
            out[key] = val
    return join_fused(out, parts)


def _config_for(name: str, overrides: dict) -> DINOv2Config:
    return arch_config(
        name, overrides, archs=DINOV2_ARCHS, config_cls=DINOv2Config, family="DINOv2"
    )


def _hf_config(folder: Path, expected: DINOv2Config, name: str) -> tuple[DINOv2Config, str]:
    cfg = json.loads((folder / "config.json").read_text())
    model_type = cfg.get("model_type")
    if model_type not in ("dinov2", "dinov2_with_registers"):
        raise ValueError(
            f"{folder}: expected a Dinov2Model folder (model_type 'dinov2'), found {model_type!r}"
        )
    found = {
        "dim": cfg.get("hidden_size", 768),
        "depth": cfg.get("num_hidden_layers", 12),
        "heads": cfg.get("num_attention_heads", 12),
        "patch_size": cfg.get("patch_size", 14),
        "ffn": "swiglu" if cfg.get("use_swiglu_ffn") else "mlp",
        "num_registers": cfg.get("num_register_tokens", 0)
        if model_type == "dinov2_with_registers"
        else 0,
    }
    check_hf_fields(folder, found, expected, name)
    image_size = cfg.get("image_size", 518)
    image_size = image_size[0] if isinstance(image_size, list) else image_size
    config = DINOv2Config(
        **{
            **{f.name: getattr(expected, f.name) for f in fields(DINOv2Config)},
            "pos_grid": image_size // found["patch_size"],
            "mlp_ratio": cfg.get("mlp_ratio", 4),
            "eps": cfg.get("layer_norm_eps", 1e-6),
            "interpolate_offset": 0.0,
            "interpolate_antialias": model_type == "dinov2_with_registers",
        }
    )
    return config, model_type


def load_hf_state(folder: Path, model_type: str) -> dict[str, torch.Tensor]:
    """The weights of a Hugging Face DINOv2 folder, read through transformers."""
    try:
        from transformers import Dinov2Model, Dinov2WithRegistersModel
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError(
            "loading a Hugging Face folder needs transformers: pip install 'pijepa-trl[hf]'"
        ) from e
    cls = Dinov2WithRegistersModel if model_type == "dinov2_with_registers" else Dinov2Model
    with quiet_transformers():
        model = cls.from_pretrained(folder, local_files_only=True, dtype=torch.float32)
    return model.state_dict()


def build_dinov2(
    name: str, weights: str | os.PathLike | None, **options
) -> tuple[DINOv2ViT, tuple[int, int]]:
    """Build DINOv2 ``name`` and load ``weights``; returns (backbone, default image size 224x224).

    ``weights``: the official state-dict file (``dinov2_vits14_pretrain.pth``) or a
    Hugging Face folder. ``options`` override :class:`DINOv2Config` fields (tests
    build tiny models this way).
    """
    config, state = _checkpoint(name, weights, options, mmap=False)
    model = DINOv2ViT(config=config)
    load_exact(model, state, source=f"{weights} (as {name})")
    return model.eval(), (224, 224)


def check_dinov2_weights(name: str, weights: str | os.PathLike | None, **options) -> None:
    """Raise what :func:`build_dinov2` would, without building the model or reading weights.

    A file's keys and shapes are compared with the architecture built on the meta
    device (the file memory-mapped); a Hugging Face folder's ``config.json`` with the
    architecture (its tensors are read by ``transformers`` only when loading).
    """
    config, state = _checkpoint(name, weights, options, mmap=True, read_hf_tensors=False)
    if Path(weights).is_dir():
        return
    with torch.device("meta"):
        model = DINOv2ViT(config=config)
    check_fits(model, state, source=f"{weights} (as {name})")


def _checkpoint(
    name: str, weights, options: dict, *, mmap: bool, read_hf_tensors: bool = True
) -> tuple[DINOv2Config, dict[str, torch.Tensor]]:
    """The architecture of ``name`` (with ``options``) fitted to ``weights``, and their tensors
    in the official layout (none for a folder when not ``read_hf_tensors``)."""
    path = weights_path(
        name, weights, official="dinov2_vits14_pretrain.pth", hf_model="Dinov2Model"
    )
    config = _config_for(name, options)
    if path.is_dir():
        config, model_type = _hf_config(path, config, name)
        if not read_hf_tensors:
            return config, {}
        return config, hf_to_official(load_hf_state(path, model_type))
    state = _official_keys(read_state_dict(path, mmap=mmap))
    grid = state.get("pos_embed")
    if grid is not None and "pos_grid" not in options:
        side = math.isqrt(grid.shape[1] - 1)
        if side * side == grid.shape[1] - 1:
            config = DINOv2Config(**{**config.__dict__, "pos_grid": side})
    return config, state
