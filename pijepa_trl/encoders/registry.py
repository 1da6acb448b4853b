"""``load_encoder(name, weights=None, **options)``: every frozen image encoder by name.

Names:

- ``navworld``: the embedded random-feature encoder (no weights; 16 x 64 tokens at 64x64).
- ``navworld_learned``: the embedded CNN trained self-supervised on NavWorld frames
  (:mod:`pijepa_trl.encoders.learned_encoder`; the shipped weights, or a file written by
  ``pijepa train-encoder``; 16 x 64 tokens at 64x64). The main job's default.
- ``dinov2_vits14``, ``dinov2_vitb14``, ``dinov2_vitl14``, ``dinov2_vitg14`` and
  their ``*_reg`` variants: DINOv2 from the official ``.pth`` state dict or a
  Hugging Face ``Dinov2Model`` folder (final-normed patch tokens, no CLS or
  registers; 256 x 384 for ViT-S/14 at 224x224).
- ``vjepa2_vitl`` (also ``vjepa2_vith``, ``vjepa2_vitg``): V-JEPA 2 from the
  official ``vitl.pt`` or a Hugging Face ``VJEPA2Model`` folder; a frame is
  duplicated into one 2-frame tubelet (256 x 1024 at 256x256).

Options common to all (:class:`~pijepa_trl.encoders.frozen.FrozenEncoderConfig`):
``image_size`` (an int or ``(H, W)``), ``mean``, ``std``, ``layer_norm`` (default True),
``chunk_size``, ``resize_mode``, ``resize_policy`` (``crop`` or ``squash``), plus ``device`` and ``dtype`` ("float32", "float16", "bfloat16").
Other options go to the backbone's config.
"""

from __future__ import annotations

import dataclasses
import os

import torch

from pijepa_trl.data.resize import check_image_size
from pijepa_trl.encoders.dinov2 import DINOV2_ARCHS, build_dinov2, check_dinov2_weights
from pijepa_trl.encoders.frozen import EncoderSpec, FrozenEncoder, FrozenEncoderConfig
from pijepa_trl.encoders.learned_encoder import SHIPPED_WEIGHTS, load_backbone
from pijepa_trl.encoders.navworld_encoder import NavWorldEncoderConfig, RandomConvBackbone
from pijepa_trl.encoders.vjepa2 import VJEPA2_ARCHS, build_vjepa2, check_vjepa2_weights
from pijepa_trl.io import file_digest

_FROZEN_FIELDS = {f.name for f in dataclasses.fields(FrozenEncoderConfig)} - {"out_dtype"}
_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


def _jsonable(value):
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    if isinstance(value, torch.dtype):
        return str(value).removeprefix("torch.")
    return value


#: The encoder of the main job and of ``pijepa encode`` when none is named: the embedded
#: self-supervised one (the random-feature ``navworld`` stays available by name).
DEFAULT_ENCODER = "navworld_learned"


def available_encoders() -> list[str]:
    """The names :func:`load_encoder` accepts."""
    return ["navworld", "navworld_learned", *DINOV2_ARCHS, *VJEPA2_ARCHS]


#: Short encoder names the commands accept -> registry names (the paper's encoders).
SHORT_NAMES = {"navworld": "navworld", "dinov2": "dinov2_vits14", "vjepa2": "vjepa2_vitl"}


def registry_name(name: str) -> str:
    """The registry name of a short one (:data:`SHORT_NAMES`); any other name as it is.

    Example:
        >>> registry_name("dinov2"), registry_name("dinov2_vitb14")
        ('dinov2_vits14', 'dinov2_vitb14')
    """
    return SHORT_NAMES.get(name, name)


def check_encoder_name(field_name: str, name: str) -> str:
    """The registry name of ``name``, a short one or a registry name; ``ValueError``
    naming both kinds when it is neither."""
    known = available_encoders()
    if registry_name(name) not in known:
        raise ValueError(
            f"{field_name}: expected one of {', '.join(SHORT_NAMES)} or a registry name "
            f"{known}, found {name!r}"
        )
    return registry_name(name)


def check_weights(field_name: str, name: str, weights: str | os.PathLike | None) -> None:
    """Raise before any work if encoder ``name`` can only be built from weights the user
    gives (DINOv2, V-JEPA 2) and none are, or if the weights given do not exist. The
    embedded encoders have their own (random features, shipped weights)."""
    if weights is None:
        if name in DINOV2_ARCHS or name in VJEPA2_ARCHS:
            raise ValueError(
                f"{field_name}: encoder {name!r} needs weights (its official checkpoint file or "
                "a Hugging Face folder; nothing is downloaded), found none"
            )
    elif not os.path.exists(weights):
        raise FileNotFoundError(
            f"{field_name}: expected an existing weights file or folder, found {str(weights)!r}"
        )


def verify_encoder(
    field_name: str | None, name: str, weights: str | os.PathLike | None, **options
) -> None:
    """Raise before any work if encoder ``name`` cannot be built from ``weights`` and
    ``options``: the checks of :func:`check_weights`, then the options and the file
    itself. The embedded encoders are built (milliseconds: random features, or a
    checkpoint of a few MB); for DINOv2 and V-JEPA 2 the options are checked and the
    checkpoint's keys and shapes compared with the architecture, without reading its
    weights. The message starts with ``field_name`` when one is given (the messages
    themselves name the file, or the options, at fault)."""
    check_weights(field_name or "weights", name, weights)
    options = {k: v for k, v in options.items() if k != "device"}
    try:
        if name not in ("navworld", "navworld_learned") and name in available_encoders():
            dtype_name = options.pop("dtype", "float32")
            if dtype_name not in _DTYPES:
                raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, found {dtype_name!r}")
            FrozenEncoderConfig(**{k: options.pop(k) for k in list(options) if k in _FROZEN_FIELDS})
            check = check_dinov2_weights if name.startswith("dinov2_") else check_vjepa2_weights
            check(name, weights, **options)
        else:
            load_encoder(name, weights, **options)
    except (ValueError, TypeError, FileNotFoundError) as e:
        raise ValueError(f"{field_name}: {e}" if field_name else str(e)) from e


def load_encoder(name: str, weights: str | os.PathLike | None = None, **options) -> FrozenEncoder:
    """Build a frozen image encoder: a TensorDictModule ``pixels -> latent``.

    Args:
        name: see the module docstring (``navworld``, ``dinov2_vits14``, ``vjepa2_vitl``...).
        weights: a checkpoint file or a Hugging Face folder (None for ``navworld``).
        **options: preprocessing options (``image_size`` as an int or ``(H, W)``,
            ``resize_policy``, ``layer_norm``, ``chunk_size``...), ``device``, ``dtype``, and backbone options
            (``grid``, ``dim``, ``seed`` for navworld; ``checkpoint_key`` for V-JEPA 2...).

    Raises:
        ValueError: unknown name, unknown option, or a checkpoint that does not
            fit the architecture (the message names the offending keys).

    Example:
        >>> enc = load_encoder("navworld", grid=(2, 2), dim=8)
        >>> enc.tokens_shape(), enc.spec.options["grid"]
        ((4, 8), [2, 2])
    """
    options = dict(options)
    if options.get("image_size") is not None:  # 64 or (64, 64): one form in the spec
        options["image_size"] = check_image_size(options["image_size"])
    device = options.pop("device", None)
    dtype_name = options.pop("dtype", "float32")
    if dtype_name not in _DTYPES:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, found {dtype_name!r}")
    spec = EncoderSpec(
        name=name,
        weights=None if weights is None else str(weights),
        options={k: _jsonable(v) for k, v in sorted(options.items())},
    )
    spec.options["dtype"] = dtype_name
    frozen_kwargs = {k: options.pop(k) for k in list(options) if k in _FROZEN_FIELDS}

    if name == "navworld":
        if weights is not None:
            raise ValueError(
                f"encoder 'navworld' is embedded and takes no weights, found {weights!r}"
            )
        backbone_fields = {f.name for f in dataclasses.fields(NavWorldEncoderConfig)}
        _check_options(name, options, backbone_fields)
        cfg = NavWorldEncoderConfig(image_size=frozen_kwargs.get("image_size", (64, 64)), **options)
        frozen_kwargs["image_size"] = cfg.image_size
        backbone = RandomConvBackbone(config=cfg)
    elif name == "navworld_learned":
        expected = options.pop("weights_sha256", None)
        _check_options(name, options, set())
        path = SHIPPED_WEIGHTS if weights is None else weights
        digest = file_digest(path)
        if expected is not None and expected != digest:
            raise ValueError(
                f"encoder 'navworld_learned': {path} has sha256 {digest[:12]}..., expected "
                f"{expected[:12]}... (the weights a feature cache or checkpoint was made with)"
            )
        backbone, _ = load_backbone(path)
        # the weights' digest is part of the spec, so feature caches notice retrained weights
        spec.options["weights_sha256"] = digest
        frozen_kwargs.setdefault("image_size", backbone.config.image_size)
    elif name.startswith("dinov2_"):
        backbone, default_size = build_dinov2(name, weights, **options)
        frozen_kwargs.setdefault("image_size", default_size)
        frozen_kwargs.setdefault("resize_mode", "bicubic")
    elif name.startswith("vjepa2_"):
        backbone, default_size = build_vjepa2(name, weights, **options)
        frozen_kwargs.setdefault("image_size", default_size)
        frozen_kwargs.setdefault("resize_mode", "bicubic")
    else:
        raise ValueError(f"unknown encoder {name!r}; expected one of {available_encoders()}")

    config = FrozenEncoderConfig(**frozen_kwargs)
    enc = FrozenEncoder(backbone=backbone.to(_DTYPES[dtype_name]), config=config, spec=spec)
    return enc.to(device) if device is not None else enc


def _check_options(name: str, options: dict, allowed: set[str]) -> None:
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ValueError(
            f"encoder {name!r}: unknown options {unknown}; expected preprocessing options "
            f"{sorted(_FROZEN_FIELDS)} or backbone options {sorted(allowed)}"
        )
