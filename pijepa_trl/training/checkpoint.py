"""Resumable training checkpoints: one atomic file holding everything needed.

A checkpoint is a dict saved with :func:`pijepa_trl.io.atomic_torch_save`:

* ``format``: :data:`CHECKPOINT_FORMAT`;
* ``kind``: what was trained (``"world_model"``, ``"policy"``, ...);
* ``model_config``: the JSON-able config of the trained component;
* ``model``: its ``state_dict`` (parameters and buffers, e.g. latent statistics);
* ``extras``: JSON-able extras, e.g. the action normaliser's ``state_dict()``;
* ``trainer_config``, ``optimizer``, ``scheduler``, ``rng``, ``step``: the resume state.

Everything is tensors and plain Python data, so :func:`load_checkpoint` reads it
with ``torch.load(..., weights_only=True)`` (:func:`safe_torch_load`): loading a
checkpoint never runs code from the file.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from pijepa_trl.io import atomic_torch_save

CHECKPOINT_FORMAT = "pijepa_trl.checkpoint/1"
#: File name of the resumable checkpoint inside a trainer's ``out_dir``.
CHECKPOINT_NAME = "checkpoint.pt"


def config_to_dict(config: Any) -> dict:
    """A plain dict from a dataclass config, a dict, or None (empty dict).

    Example:
        >>> from pijepa_trl.training import TrainerConfig
        >>> config_to_dict(TrainerConfig(steps=3))["steps"]
        3
    """
    if config is None:
        return {}
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return _plain(dataclasses.asdict(config))
    if isinstance(config, dict):
        return _plain(dict(config))
    raise TypeError(
        f"config: expected a dataclass instance or a dict, found {type(config).__name__}"
    )


def _plain(obj: Any) -> Any:
    """Tuples -> lists recursively, so configs compare equal after a save/load round trip."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def safe_torch_load(path: str | os.PathLike, *, map_location="cpu", mmap: bool = False) -> Any:
    """``torch.load(path, weights_only=True)``: tensors and plain Python data only.

    A checkpoint someone shares must not run code when loaded: PyTorch's
    restricted unpickler builds tensors, dicts, lists, tuples, strings and
    numbers and refuses any other global (a class, ``os.system``...). Every
    checkpoint of this library is saved in those types.

    Raises:
        ValueError: naming the file, when it is not a readable checkpoint or
            holds anything the restricted unpickler refuses (the message says
            which global).
    """
    if mmap and Path(path).is_file() and not zipfile.is_zipfile(path):
        raise ValueError(
            f"{path}: not a torch checkpoint, or one cut short (torch.save writes a zip "
            "archive and this file is not a complete one)"
        )
    try:
        return torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(
            f"{path}: refused to load: it holds objects other than tensors and plain data "
            f"({first}); checkpoints are loaded with weights_only=True so that a shared file "
            "cannot run code. Re-save it with plain types, or load it yourself if you trust it"
        ) from None
    except Exception as e:  # noqa: BLE001 - re-raised with the path
        raise ValueError(
            f"{path}: not a readable torch checkpoint ({type(e).__name__}: {e})"
        ) from e


def save_checkpoint(path: str | os.PathLike, state: dict) -> None:
    """Write ``state`` (a checkpoint dict, see module doc) to ``path`` atomically."""
    state = dict(state)
    state["format"] = CHECKPOINT_FORMAT
    atomic_torch_save(path, state)


def config_mismatch(found: dict, expected: dict) -> list[str]:
    """Human-readable differences ``key: checkpoint=... expected=...`` between two configs."""
    diffs = []
    for key in sorted(set(found) | set(expected)):
        a, b = found.get(key, "<missing>"), expected.get(key, "<missing>")
        if a != b:
            diffs.append(f"{key}: checkpoint={a!r} expected={b!r}")
    return diffs


def _checkpoint_file(path: str | os.PathLike) -> Path:
    """The checkpoint file of ``path``: the file itself, or a trainer ``out_dir``'s."""
    folder = Path(path)
    path = folder / CHECKPOINT_NAME if folder.is_dir() else folder
    if path.is_file():
        return path
    hint = ""
    held = sorted(p.parent.name for p in folder.glob(f"*/{CHECKPOINT_NAME}"))
    if held:  # e.g. a main-job run's folder, whose trainings are its subfolders
        hint = f"; these subfolders of it hold one: {held[:5]}"
    raise FileNotFoundError(f"no checkpoint at {path}{hint}")


def _check_state(path: Path, state: Any, expected_kind: str | None) -> None:
    """Raise ``ValueError`` unless ``state`` is a trainer checkpoint (of ``expected_kind``)."""
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(
            f"{path}: expected a checkpoint of format {CHECKPOINT_FORMAT!r}, found {found!r}"
        )
    if expected_kind is not None and state.get("kind") != expected_kind:
        raise ValueError(
            f"{path}: expected a {expected_kind!r} checkpoint, found kind {state.get('kind')!r}"
        )


def check_checkpoint(path: str | os.PathLike, expected_kind: str) -> Path:
    """The checkpoint file of ``path`` (a file, or a trainer ``out_dir``), checked to be a
    readable trainer checkpoint of ``expected_kind`` without loading its tensors (mmap).

    Raises ``FileNotFoundError`` or ``ValueError`` naming the file and what it holds (a
    policy given for a world model, a file that is not a checkpoint).
    """
    path = _checkpoint_file(path)
    _check_state(path, safe_torch_load(path, map_location="cpu", mmap=True), expected_kind)
    return path


def _header(path: str | os.PathLike) -> dict:
    """A checkpoint's dict with its tensors left on disk (mmap): for its small entries."""
    state = safe_torch_load(_checkpoint_file(path), map_location="cpu", mmap=True)
    return state if isinstance(state, dict) else {}


def checkpoint_model_config(path: str | os.PathLike) -> dict:
    """The ``model_config`` a checkpoint was saved with, read without loading its tensors."""
    config = _header(path).get("model_config")
    return config if isinstance(config, dict) else {}


def checkpoint_extras(path: str | os.PathLike) -> dict:
    """The ``extras`` a checkpoint was saved with, read without loading its tensors."""
    extras = _header(path).get("extras")
    return extras if isinstance(extras, dict) else {}


def checkpoint_encoder_spec(path: str | os.PathLike) -> dict:
    """``{"name", "weights", "options"}`` of the image encoder a world model or policy
    checkpoint was trained on (stored in its extras), read without loading its tensors."""
    extras = checkpoint_extras(path)
    spec = extras.get("image_encoder", extras.get("encoder"))  # "encoder": before the rename
    if not isinstance(spec, dict) or "name" not in spec:
        raise ValueError(
            f"{_checkpoint_file(path)}: expected the image encoder's spec in its extras, found none"
        )
    return {
        "name": spec["name"],
        "weights": spec.get("weights"),
        "options": spec.get("options", {}),
    }


def load_checkpoint(
    path: str | os.PathLike,
    expected_config: Any = None,
    *,
    expected_kind: str | None = None,
    map_location: str | torch.device = "cpu",
) -> dict:
    """Load a checkpoint written by the trainer and check it is the one expected.

    Args:
        path: the checkpoint file, or a trainer ``out_dir`` holding ``checkpoint.pt``.
        expected_config: a dataclass or dict; when given, the stored ``model_config``
            must equal it, otherwise a ``ValueError`` lists every differing field.
        expected_kind: when given, the stored ``kind`` must equal it.
        map_location: passed to ``torch.load``.

    Returns:
        The checkpoint dict (see the module docstring).
    """
    path = _checkpoint_file(path)
    state = safe_torch_load(path, map_location=map_location)
    _check_state(path, state, expected_kind)
    if expected_config is not None:
        diffs = config_mismatch(state.get("model_config", {}), config_to_dict(expected_config))
        if diffs:
            raise ValueError(
                f"{path}: checkpoint was trained with another config; differing fields: "
                + "; ".join(diffs)
                + ". Build the model from the checkpoint's model_config, or point to the right checkpoint."
            )
    return state
