"""The inputs of a training command: ``--data``, ``--features``, ``--out``, ``--threads``.

``pijepa train-wm`` and ``pijepa train-policy`` generate these flags from
:class:`TrainingInputs` with :func:`pijepa_trl.configuration.add_arguments`;
the training settings themselves come from the training config.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from pijepa_trl.configuration import (
    ReuseRefused,
    check_reuse,
    check_threads,
    check_writable,
    from_namespace,
)
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.windows import require_windows
from pijepa_trl.encoders.cache import FeatureCache
from pijepa_trl.training.checkpoint import CHECKPOINT_NAME, checkpoint_extras
from pijepa_trl.training.distributed import process_rank, shutdown_distributed


@dataclass(kw_only=True)
class TrainingInputs:
    """What a training reads and where it writes."""

    data: str
    """Episode store folder."""
    features: str
    """Feature cache of that store (``pijepa encode``)."""
    out: str
    """Output folder (checkpoint.pt, config.json, logs)."""
    threads: int | None = None
    """Torch CPU threads (None: torch's); 1 is much faster on a busy 2-core machine."""

    def __post_init__(self) -> None:
        check_threads(self.threads)

    def open(self) -> tuple[EpisodeStore, FeatureCache]:
        """(store, feature cache), checked (``ValueError`` / ``FileNotFoundError``); ``out``
        is left alone: a command creates it with :meth:`check_out` after its other checks."""
        store = EpisodeStore(self.data)
        features = FeatureCache(self.features, store=store)
        return store, features

    def check_out(self) -> None:
        """Create ``out`` when it is missing; ``ValueError`` unless it can be written."""
        check_writable(self.out)


def build_training(args: argparse.Namespace, config_cls: type, kind: str, *, resolve: bool):
    """What ``train-wm`` and ``train-policy`` check before any work, in this order: the
    settings (before ``--out`` is created), the store and its cache, a folder of another
    command or of other settings or inputs (refused), the windows the training reads
    (every episode long enough), then ``--out`` is created.

    Args:
        args: the command's parsed flags (:class:`TrainingInputs` and ``config_cls``).
        config_cls: the training's config dataclass.
        kind: its section in ``config.json`` (the checkpoint kind).
        resolve: complete the config from the feature cache (``config.resolve(features)``:
            the world model's token shape).

    Returns:
        ``(store, features, config, threads)``.
    """
    inputs = from_namespace(TrainingInputs, args)
    config = from_namespace(config_cls, args)
    store, features = inputs.open()
    config = dataclasses.replace(
        config, trainer=dataclasses.replace(config.trainer, out_dir=inputs.out)
    )
    if resolve:
        config = config.resolve(features)
    check_reuse(inputs.out, {kind: config}, what="the training")
    check_same_inputs(inputs.out, features)
    require_windows(store, config.windows_read())
    inputs.check_out()
    return store, features, config, inputs.threads


def inputs_digest(features: FeatureCache) -> str | None:
    """sha256 of what a training reads, wherever it lies: the episodes (ids and content
    fingerprints, as the cache records them) and the encoder that made their latents
    (None for latents that are not a feature cache's, which record none of it)."""
    meta = getattr(features, "meta", None)
    if not isinstance(meta, dict):
        return None
    content = {k: meta.get(k) for k in ("episode_ids", "fingerprints", "encoder", "dtype")}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def check_same_inputs(out: str | Path, features: FeatureCache) -> None:
    """Raise :class:`~pijepa_trl.configuration.ReuseRefused` when ``out`` holds a training
    (finished or started) on other inputs than ``features``. Its settings alone match: a
    finished one would be reported as trained on these, a started one resumed on them."""
    if not (Path(out) / CHECKPOINT_NAME).is_file():
        return
    saved = checkpoint_extras(out).get("inputs_digest")
    if saved is not None and saved != inputs_digest(features):  # None: trained before it
        raise ReuseRefused(
            f"the training in {out} was trained on other data (another store's episodes or "
            f"another encoder's latents than {features.root}); use another output folder, or "
            "delete that one to train again"
        )


def training_summary(out: str | Path, result: Mapping[str, Any], **metrics: Any) -> dict:
    """The one summary both training commands print: where the training is, how far it got
    (``trained_steps``: this call's; 0 when the folder held a finished training), its
    throughput, the last step's scalars and the last evaluation, then ``metrics``."""
    return {
        "out": str(out),
        "checkpoint": str(Path(out) / CHECKPOINT_NAME),
        "step": result["step"],
        "trained_steps": result["trained_steps"],
        "elapsed_s": round(result["elapsed_s"], 1),
        "samples_per_s": result["samples_per_s"],
        "train": dict(result["train"]),
        "eval": dict(result["eval"]),
        **metrics,
    }


def run_training(train: Callable[[], dict], threads: int | None) -> int:
    """Run a training command's ``train`` (it returns the :func:`training_summary`) on
    ``threads`` torch threads, end the process group, and print the summary as one JSON
    line on rank 0 (under torchrun, one line, not one per rank)."""
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        summary = train()
        rank = process_rank()
    finally:
        shutdown_distributed()
    if rank == 0:
        print(json.dumps(summary))
    return 0


__all__ = [
    "TrainingInputs",
    "build_training",
    "check_same_inputs",
    "inputs_digest",
    "run_training",
    "training_summary",
]
