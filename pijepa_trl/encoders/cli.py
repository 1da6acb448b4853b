"""``pijepa encode``: build a feature cache from an episode store (torchrun-aware).

The flags are generated from :class:`EncodeCommand`; the defaults of
``--batch-size`` and ``--dtype`` are :func:`~pijepa_trl.encoders.cache.encode_store`'s
(:data:`~pijepa_trl.encoders.cache.DEFAULT_BATCH_SIZE`,
:data:`~pijepa_trl.encoders.cache.DEFAULT_DTYPE`). Encoder options go to
:func:`~pijepa_trl.encoders.registry.load_encoder` as given (``--options
'{"grid": [4, 4]}'``), so a cache records only the options that were set.

The resolved command is saved as ``<out>/config.json`` once the cache is
written. Running again into the same folder resumes with the same settings
and is refused, naming the fields that differ, with other ones
(:func:`pijepa_trl.configuration.check_reuse`; the store path, batch size,
device and progress may change). The cache itself refuses latents of another
encoder or store (``cache.json``: encoder spec, probe frames, dtype, episode
ids) and re-encodes episodes whose content changed.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field
from typing import Any

import torch

from pijepa_trl.configuration import (
    RUNTIME,
    add_arguments,
    check_device,
    check_reuse,
    check_writable,
    from_namespace,
    write_config,
)
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.encoders.cache import (
    CACHE_DTYPES,
    DEFAULT_BATCH_SIZE,
    DEFAULT_DTYPE,
    check_cache_folder,
    encode_store,
)
from pijepa_trl.encoders.registry import (
    DEFAULT_ENCODER,
    check_encoder_name,
    check_weights,
    load_encoder,
    verify_encoder,
)

#: Section name of the command in ``<out>/config.json``.
SECTION = "encode"


@dataclass(kw_only=True)
class EncodeCommand:
    """What ``pijepa encode`` runs."""

    data: str = field(metadata=RUNTIME)  # the cache checks its episodes itself (ids, content)
    """Episode store folder."""
    out: str = field(metadata=RUNTIME)
    """Feature cache folder (created; running again resumes)."""
    encoder: str = DEFAULT_ENCODER
    """Encoder name (navworld_learned, the main job's; navworld, random features;
    dinov2 or vjepa2, the paper's dinov2_vits14 and vjepa2_vitl; dinov2_vitb14...)."""
    weights: str | None = None
    """Checkpoint file or Hugging Face folder (None: the encoder needs none, or its shipped ones)."""
    batch_size: int = field(default=DEFAULT_BATCH_SIZE, metadata=RUNTIME)
    """Frames per encoder call."""
    dtype: str = DEFAULT_DTYPE
    """Storage dtype of the cache: float16 or float32 (the compute dtype is the ``dtype``
    encoder option: bfloat16, float16 or float32)."""
    layer_norm: bool | None = None
    """LayerNorm the output tokens (None: the encoder's default)."""
    options: dict[str, Any] = field(default_factory=dict)
    """Further encoder options as JSON, e.g. ``{"grid": [4, 4], "dim": 32}``."""
    device: str | None = field(default=None, metadata=RUNTIME)
    """Device (None: cuda:LOCAL_RANK if available, else cpu)."""
    progress: bool = field(default=True, metadata=RUNTIME)
    """Show progress."""

    def __post_init__(self) -> None:
        self.encoder = check_encoder_name("encoder", self.encoder)  # config.json: the full name
        check_weights("weights", self.encoder, self.weights)
        if self.batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, found {self.batch_size}")
        if self.dtype not in CACHE_DTYPES:
            raise ValueError(f"dtype: expected one of {CACHE_DTYPES}, found {self.dtype!r}")
        if self.device is not None:
            check_device(self.device)

    def encoder_options(self) -> dict[str, Any]:
        """The options given to :func:`~pijepa_trl.encoders.registry.load_encoder`."""
        options = dict(self.options)
        if self.layer_norm is not None:
            options["layer_norm"] = self.layer_norm
        return options


def check_encode_args(args: argparse.Namespace) -> EncodeCommand:
    """``pijepa encode``'s command, validated before any work (``ValueError`` names the bad one)."""
    command = from_namespace(EncodeCommand, args)
    store = EpisodeStore(command.data)  # "not an episode store" otherwise
    verify_encoder(None, command.encoder, command.weights, **command.encoder_options())
    check_reuse(command.out, {SECTION: command}, what="the encoding", writes="cache.json")
    check_cache_folder(command.out, store, encoder=command.encoder, dtype=command.dtype)
    check_writable(command.out)
    return command


def run_encode(command: EncodeCommand) -> int:
    """Handler of ``pijepa encode``."""
    world = int(os.environ.get("WORLD_SIZE", 1))
    if world > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend=backend)
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    device = command.device or (f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and torch.distributed.is_initialized():
        torch.cuda.set_device(torch.device(device))
    try:
        encoder = load_encoder(command.encoder, command.weights, **command.encoder_options())
        cache = encode_store(
            command.data,
            encoder.to(device),
            command.out,
            batch_size=command.batch_size,
            dtype=command.dtype,
            progress=command.progress,
        )
        rank = torch.distributed.get_rank() if torch.distributed.is_initialized() else 0
        if rank == 0:
            # Saved once the cache accepted the folder (it refuses latents of another encoder).
            write_config(command.out, {SECTION: command})
            missing = cache.missing()
            n, d = cache.tokens_shape
            print(
                f"feature cache {command.out}: {len(cache) - len(missing)}/{len(cache)} "
                f"episodes, {n} x {d} tokens per frame, {cache.dtype}"
                + (f"; {len(missing)} not encoded yet (re-run to finish)" if missing else "")
            )
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    return 0


def register(subparsers) -> None:
    """Add the ``encode`` subcommand."""
    p = subparsers.add_parser(
        "encode",
        help="encode every frame of an episode store once into a feature cache",
        description=(
            "Encode every frame of an episode store with a frozen encoder into a memory-mapped "
            "feature cache. Resumable (re-run to finish an interrupted job). Under torchrun, "
            "ranks encode disjoint shards into the same --out."
        ),
    )
    add_arguments(p, EncodeCommand)
    p.set_defaults(build=check_encode_args, run=run_encode, parser=p)
