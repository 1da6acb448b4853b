"""V-JEPA 2 ViTs (pure torch), loading the official ``vitl.pt`` and Hugging Face folders.

Architecture (facebookresearch/vjepa2 ``VisionTransformer`` with ``use_rope=True``):
a 3D tubelet patch embedding (``patch_embed.proj``: Conv3d, kernel = stride =
(tubelet 2, 16, 16)), no absolute position embedding, ``depth`` pre-norm blocks
(``blocks.N.{norm1, attn.qkv, attn.proj, norm2, mlp.fc1, mlp.fc2}``, GELU MLP,
no LayerScale) whose attention applies 3D rotary embeddings to q and k: the
head dimension is split into three equal even parts ``2 * ((head_dim // 3) // 2)``
rotated by the token's frame, row and column index (the rest is left as is),
with frequencies ``1 / 10000 ** (j / (D / 2))`` repeated as ``[f, f]`` across
the pair dimension exactly as the official code (and its pretrained weights)
do; and a final ``norm``.

An image is duplicated into one 2-frame tubelet (the paper's use), so a frame
gives ``(H / 16) * (W / 16)`` tokens: 256 x 1024 for ViT-L at 256x256.

``vitl.pt`` holds several state dicts; the encoder is read from ``checkpoint_key``
(default ``"encoder"``; torch.hub uses ``"target_encoder"``, the EMA copy),
``module.``/``backbone.`` prefixes are stripped, and a ``pos_embed`` entry (present
in some files although RoPE models do not use it) is ignored. A Hugging Face
``VJEPA2Model`` folder is read with transformers; only its encoder is used.
Hugging Face derives RoPE row/column ids from ``crop_size``, the official code
from the input: they agree at the model's resolution (256), which is the default.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import torch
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

VJEPA2_ARCHS = {
    "vjepa2_vitl": {"dim": 1024, "depth": 24, "heads": 16, "mlp_ratio": 4.0},
    "vjepa2_vith": {"dim": 1280, "depth": 32, "heads": 16, "mlp_ratio": 4.0},
    "vjepa2_vitg": {"dim": 1408, "depth": 40, "heads": 22, "mlp_ratio": 48 / 11},
}


@dataclass
class VJEPA2Config:
    """Architecture of a V-JEPA 2 encoder (defaults: ViT-L/16, 256 px)."""

    dim: int = 1024
    """Token width."""
    depth: int = 24
    """Number of blocks."""
    heads: int = 16
    """Attention heads."""
    mlp_ratio: float = 4.0
    """MLP hidden width / dim."""
    patch_size: int = 16
    """Spatial patch side in pixels."""
    tubelet_size: int = 2
    """Frames per tubelet; an image is repeated this many times."""
    eps: float = 1e-6
    """LayerNorm epsilon."""
    checkpoint_key: str = "encoder"
    """Top-level key of the official checkpoint holding the encoder (or ``target_encoder``)."""

    def __post_init__(self) -> None:
        for name in ("dim", "depth", "heads", "patch_size", "tubelet_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"VJEPA2Config.{name} must be >= 1, found {getattr(self, name)}")
        if self.dim % self.heads:
            raise ValueError(
                f"VJEPA2Config: dim {self.dim} is not a multiple of heads {self.heads}"
            )
        if (self.dim // self.heads) // 3 < 2:
            raise ValueError(
                f"VJEPA2Config: head dim {self.dim // self.heads} is too small for 3D RoPE (need >= 6)"
            )


def rotate_half_pairs(x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """V-JEPA 2's rotary embedding of ``x`` (..., N, D) by positions ``pos`` (N,).

    Frequencies ``omega_j = 1 / 10000 ** (j / (D / 2))``, j < D / 2; the angle
    table ``pos * omega`` (N, D/2) is tiled as ``[a, a]`` to (N, D) (the
    official layout) and applied to the interleaved pairs ``(x_2i, x_2i+1)``.
    """
    D = x.shape[-1]
    omega = torch.arange(D // 2, dtype=x.dtype, device=x.device) / (D / 2.0)
    omega = 1.0 / 10000**omega  # (D/2,)
    freq = pos.to(x.dtype)[:, None] * omega  # (N, D/2)
    sin = freq.sin().repeat(1, 2)  # (N, D)
    cos = freq.cos().repeat(1, 2)
    pairs = x.unflatten(-1, (-1, 2))  # (..., N, D/2, 2)
    rotated = torch.stack((-pairs[..., 1], pairs[..., 0]), dim=-1).flatten(-2)  # (..., N, D)
    return x * cos + rotated * sin


class _RoPE3D:
    """Callable ``(q, k) -> (q, k)`` rotating by (frame, row, column) of a T x H x W token grid."""

    def __init__(self, head_dim: int, grid: tuple[int, int, int], device: torch.device):
        self.part = 2 * ((head_dim // 3) // 2)
        T, H, W = grid
        ids = torch.arange(T * H * W, device=device)
        frame = ids // (H * W)
        row = (ids - frame * H * W) // W
        col = ids - frame * H * W - row * W
        self.positions = (frame, row, col)

    def _apply(self, x: torch.Tensor) -> torch.Tensor:
        s, parts = 0, []
        for pos in self.positions:
            parts.append(rotate_half_pairs(x[..., s : s + self.part], pos))
            s += self.part
        parts.append(x[..., s:])
        return torch.cat(parts, dim=-1)

    def __call__(self, q: torch.Tensor, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._apply(q), self._apply(k)


class _PatchEmbed3D(nn.Module):
    def __init__(self, dim: int, patch: int, tubelet: int):
        super().__init__()
        self.proj = nn.Conv3d(3, dim, (tubelet, patch, patch), stride=(tubelet, patch, patch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # (B, T' * H' * W', D)


class VJEPA2ViT(nn.Module):
    """V-JEPA 2 encoder: normalised images ``(B, 3, H, W)`` (or clips ``(B, 3, T, H, W)``) -> tokens.

    Example:
        >>> net = VJEPA2ViT(config=VJEPA2Config(dim=48, depth=1, heads=2))
        >>> net(torch.zeros(2, 3, 32, 48)).shape, net.tokens_shape((256, 256))
        (torch.Size([2, 6, 48]), (256, 48))
    """

    def __init__(self, *, config: VJEPA2Config | None = None):
        super().__init__()
        self.config = c = config or VJEPA2Config()
        self.patch_embed = _PatchEmbed3D(c.dim, c.patch_size, c.tubelet_size)
        self.blocks = nn.ModuleList(
            Block(c.dim, c.heads, mlp_ratio=c.mlp_ratio, layer_scale=False, eps=c.eps)
            for _ in range(c.depth)
        )
        self.norm = nn.LayerNorm(c.dim, eps=c.eps)

    def tokens_shape(self, image_hw) -> tuple[int, int]:
        """(n, d) for one image of ``image_hw`` pixels (one tubelet)."""
        p = self.config.patch_size
        return (image_hw[0] // p) * (image_hw[1] // p), self.config.dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = self.config
        if x.ndim == 4:  # an image: one tubelet of repeated frames
            x = x.unsqueeze(2).expand(-1, -1, c.tubelet_size, -1, -1)  # (B, 3, tubelet, H, W)
        _, _, T, H, W = x.shape
        grid = (T // c.tubelet_size, H // c.patch_size, W // c.patch_size)
        tokens = self.patch_embed(x)  # (B, N, D)
        rope = _RoPE3D(c.dim // c.heads, grid, tokens.device)
        for blk in self.blocks:
            tokens = blk(tokens, rope)
        return self.norm(tokens)


def hf_to_official(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename the encoder part of a Hugging Face ``VJEPA2Model`` state dict into the official layout.

    Predictor (``predictor.*``) and pooler weights are dropped.
    """
    out: dict[str, torch.Tensor] = {}
    parts: dict[str, dict[int, torch.Tensor]] = {}
    simple = {
        "encoder.embeddings.patch_embeddings.proj.weight": "patch_embed.proj.weight",
        "encoder.embeddings.patch_embeddings.proj.bias": "patch_embed.proj.bias",
        "encoder.layernorm.weight": "norm.weight",
        "encoder.layernorm.bias": "norm.bias",
    }
    fused = {"query": 0, "key": 1, "value": 2}
    for key, val in state.items():
        if not key.startswith("encoder."):
            continue
        if key in simple:
            out[simple[key]] = val
            continue
        m = re.match(r"^encoder\.layer\.(\d+)\.(.+)\.(weight|bias)$", key)
        if m is None:
            out[key] = val
            continue
        i, name, kind = m.groups()
        name = name.replace("attention.attention.", "attention.")
        if name.startswith("attention.") and name.split(".", 1)[1] in fused:
            parts.setdefault(f"blocks.{i}.attn.qkv.{kind}", {})[fused[name.split(".", 1)[1]]] = val
        elif name == "attention.proj":
            out[f"blocks.{i}.attn.proj.{kind}"] = val
        elif name in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
            out[f"blocks.{i}.{name}.{kind}"] = val
        else:
            out[key] = val
    return join_fused(out, parts)


def _config_for(name: str, overrides: dict) -> VJEPA2Config:
    return arch_config(
        name, overrides, archs=VJEPA2_ARCHS, config_cls=VJEPA2Config, family="V-JEPA 2"
    )


def _check_hf_config(folder: Path, expected: VJEPA2Config, name: str) -> None:
    cfg = json.loads((folder / "config.json").read_text())
    if cfg.get("model_type") != "vjepa2":
        raise ValueError(
            f"{folder}: expected a VJEPA2Model folder (model_type 'vjepa2'), found {cfg.get('model_type')!r}"
        )
    found = {
        "dim": cfg.get("hidden_size"),
        "depth": cfg.get("num_hidden_layers"),
        "heads": cfg.get("num_attention_heads"),
        "patch_size": cfg.get("patch_size"),
        "tubelet_size": cfg.get("tubelet_size"),
    }
    check_hf_fields(folder, found, expected, name)


def build_vjepa2(
    name: str, weights: str | os.PathLike | None, **options
) -> tuple[VJEPA2ViT, tuple[int, int]]:
    """Build V-JEPA 2 ``name`` and load ``weights``; returns (backbone, default image size 256x256).

    ``weights``: the official checkpoint (``vitl.pt``) or a Hugging Face
    ``VJEPA2Model`` folder. ``options`` override :class:`VJEPA2Config` fields.
    """
    config, path = _checked_source(name, weights, options)
    if path.is_dir():
        try:
            from transformers import VJEPA2Model
        except ImportError as e:  # pragma: no cover - depends on the install
            raise ImportError(
                "loading a Hugging Face folder needs transformers: pip install 'pijepa-trl[hf]'"
            ) from e
        with quiet_transformers():
            hf = VJEPA2Model.from_pretrained(path, local_files_only=True, dtype=torch.float32)
        state, ignore = hf_to_official(hf.state_dict()), ()
    else:
        state, ignore = _official_state(path, config, mmap=False), _UNUSED_OFFICIAL_KEYS
    model = VJEPA2ViT(config=config)
    load_exact(model, state, source=f"{path} (as {name})", ignore=ignore)
    return model.eval(), (256, 256)


def check_vjepa2_weights(name: str, weights: str | os.PathLike | None, **options) -> None:
    """Raise what :func:`build_vjepa2` would, without building the model or reading weights
    (a file's keys and shapes against the architecture on the meta device; a Hugging Face
    folder's ``config.json``)."""
    config, path = _checked_source(name, weights, options)
    if path.is_dir():
        return
    state = _official_state(path, config, mmap=True)
    with torch.device("meta"):
        model = VJEPA2ViT(config=config)
    check_fits(model, state, source=f"{path} (as {name})", ignore=_UNUSED_OFFICIAL_KEYS)


#: Keys of the official checkpoints that the model recomputes (sin-cos positions).
_UNUSED_OFFICIAL_KEYS = ("pos_embed",)


def _checked_source(name: str, weights, options: dict) -> tuple[VJEPA2Config, Path]:
    path = weights_path(name, weights, official="vitl.pt", hf_model="VJEPA2Model")
    config = _config_for(name, options)
    if path.is_dir():
        _check_hf_config(path, config, name)
    return config, path


def _official_state(path: Path, config: VJEPA2Config, *, mmap: bool) -> dict[str, torch.Tensor]:
    state = read_state_dict(path, key=config.checkpoint_key, mmap=mmap)
    return strip_prefixes(state, ["module.", "backbone."])
