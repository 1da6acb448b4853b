"""Reading checkpoint files and loading them exactly, with errors that name the keys."""

from __future__ import annotations

import os
import pickle
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import fields
from pathlib import Path
from typing import Any

import torch
from torch import nn

#: Wrappers some training scripts put around a state dict.
_NESTING_KEYS = ("state_dict", "model", "teacher", "module")


def read_state_dict(
    path: str | os.PathLike, *, key: str | None = None, mmap: bool = False
) -> dict[str, torch.Tensor]:
    """Tensors of a ``.pt``/``.pth``/``.safetensors`` checkpoint file, on the CPU.

    Args:
        path: the file.
        key: take the state dict under this top-level key (``"encoder"`` for
            V-JEPA 2's ``vitl.pt``). Without it, a dict holding only a known
            wrapper (``state_dict``, ``model``, ``teacher``) is unwrapped.
        mmap: map the file instead of reading it (tensors are read when used), so
            checking a checkpoint's keys and shapes costs no read of its weights.

    Raises:
        FileNotFoundError: no such file. ValueError: not a checkpoint, ``key``
        absent, or not a state dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint file not found")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file  # optional (the hf extra)

            obj = load_file(str(path))
        else:
            obj = _torch_load(path, mmap=mmap)
    except (ImportError, MemoryError):
        raise
    except Exception as e:  # a truncated file, another format, a pickle that is not data
        raise ValueError(
            f"{path}: expected a PyTorch or safetensors checkpoint, found a file that does "
            f"not load ({load_error(e)})"
        ) from e
    if key is not None:
        if not isinstance(obj, Mapping) or key not in obj:
            found = sorted(obj)[:10] if isinstance(obj, Mapping) else type(obj).__name__
            raise ValueError(
                f"{path}: expected a checkpoint with top-level key {key!r}, found keys {found}"
            )
        obj = obj[key]
    elif isinstance(obj, Mapping) and not any(isinstance(v, torch.Tensor) for v in obj.values()):
        for nest in _NESTING_KEYS:
            if nest in obj and isinstance(obj[nest], Mapping):
                obj = obj[nest]
                break
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(
            f"{path}: expected a state dict of tensors (or one under key={key!r}), found {type(obj).__name__}"
        )
    return dict(obj)


def strip_prefixes(
    state: Mapping[str, torch.Tensor], prefixes: Iterable[str]
) -> dict[str, torch.Tensor]:
    """Remove each of ``prefixes`` wherever it starts a key, repeatedly (``module.backbone.x`` -> ``x``).

    Example:
        >>> sorted(strip_prefixes({"module.backbone.a": 1, "b": 2}, ["module.", "backbone."]))
        ['a', 'b']
    """
    prefixes = tuple(prefixes)
    out = {}
    for k, v in state.items():
        changed = True
        while changed:
            changed = False
            for p in prefixes:
                if k.startswith(p):
                    k, changed = k[len(p) :], True
        out[k] = v
    return out


def weights_path(name: str, weights, *, official: str, hf_model: str) -> Path:
    """``weights`` as a path: an official checkpoint file (e.g. ``official``) or a Hugging
    Face ``hf_model`` folder with its ``config.json``; raises naming both when none is given."""
    if weights is None:
        raise ValueError(
            f"encoder {name!r} needs weights: the official checkpoint file (e.g. {official}) "
            f"or a Hugging Face {hf_model} folder; nothing is downloaded"
        )
    path = Path(weights)
    if path.is_dir() and not (path / "config.json").exists():
        raise FileNotFoundError(f"{path}: expected a Hugging Face folder with config.json")
    return path


def load_error(e: BaseException) -> str:
    """``Type: first line`` of an error of ``torch.load`` (whose messages run to a page)."""
    if isinstance(e, pickle.UnpicklingError):  # torch's first line is about weights_only
        return (
            "UnpicklingError: not a PyTorch file, or one holding more than tensors and plain data"
        )
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0][:200] if text else ''}"


def _torch_load(path: Path, *, mmap: bool):
    if mmap:
        try:
            return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError as e:  # files of the legacy (pre-zip) format cannot be mapped
            if "mmap" not in str(e):
                raise
    return torch.load(path, map_location="cpu", weights_only=True)


def load_exact(
    module: nn.Module, state: Mapping[str, torch.Tensor], *, source: str, ignore: Iterable[str] = ()
) -> None:
    """Load ``state`` into ``module`` requiring the same keys and shapes.

    Args:
        module: the target (its ``state_dict`` keys are the official layout).
        state: the tensors to load.
        source: what ``state`` came from, for the message (a path and the architecture).
        ignore: checkpoint keys that are expected and deliberately unused.

    Raises:
        ValueError: see :func:`check_fits`.
    """
    module.load_state_dict(check_fits(module, state, source=source, ignore=ignore), strict=True)


def check_fits(
    module: nn.Module, state: Mapping[str, torch.Tensor], *, source: str, ignore: Iterable[str] = ()
) -> dict[str, torch.Tensor]:
    """``state`` without the ``ignore`` keys, once it has ``module``'s keys and shapes.

    Only shapes are compared, so ``module`` may live on the meta device and ``state``
    be memory-mapped: a checkpoint is checked against an architecture without
    building its weights or reading the file's.

    Raises:
        ValueError: naming the missing keys, the unexpected keys and the keys of
            the wrong shape (up to 8 of each, with the totals).
    """
    ignore = set(ignore)
    state = {k: v for k, v in state.items() if k not in ignore}
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in set(own) & set(state)
        if tuple(state[k].shape) != tuple(own[k].shape)
    )
    problems = []
    for label, items in (
        ("missing keys", missing),
        ("unexpected keys", unexpected),
        ("wrong shapes", wrong),
    ):
        if items:
            shown = ", ".join(items[:8]) + (
                f", ... ({len(items)} in all)" if len(items) > 8 else ""
            )
            problems.append(f"{label}: {shown}")
    if problems:
        raise ValueError(
            f"{source}: the checkpoint does not fit the architecture; "
            + "; ".join(problems)
            + ". Check the encoder name/size options against the checkpoint."
        )
    return state


@contextmanager
def quiet_transformers() -> Iterator[None]:
    """Silence transformers' progress bars while loading a local folder (restored afterwards)."""
    from transformers.utils import logging as hf_logging  # optional (the hf extra)

    was_enabled = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        if was_enabled:
            hf_logging.enable_progress_bar()


def arch_config(name: str, overrides: dict, *, archs: Mapping[str, dict], config_cls, family: str):
    """``config_cls`` for architecture ``name`` of ``archs``, with backbone ``overrides``.

    Raises a ``ValueError`` naming the unknown model or the unknown options.
    """
    if name not in archs:
        raise ValueError(f"unknown {family} model {name!r}; expected one of {sorted(archs)}")
    allowed = {f.name for f in fields(config_cls)}
    unknown = sorted(set(overrides) - allowed)
    if unknown:
        raise ValueError(
            f"encoder {name!r}: unknown options {unknown}; backbone options are {sorted(allowed)}"
        )
    return config_cls(**{**archs[name], **overrides})


def check_hf_fields(folder, found: Mapping[str, Any], expected, name: str) -> None:
    """Raise a ``ValueError`` naming every field of ``found`` (a Hugging Face folder's
    config, in our config's field names) that differs from config ``expected`` of ``name``."""
    bad = {k: (v, getattr(expected, k)) for k, v in found.items() if v != getattr(expected, k)}
    if bad:
        shown = ", ".join(f"{k}: folder {a} vs {name} {b}" for k, (a, b) in bad.items())
        raise ValueError(
            f"{folder}: the Hugging Face model does not match {name!r} ({shown}); pick the matching name"
        )


def join_fused(out: dict, parts: Mapping[str, Mapping[Any, torch.Tensor]]) -> dict:
    """Write each fused parameter of ``parts`` (key -> {position: piece}) into ``out``: its
    pieces concatenated along dim 0 in position order (q, k, v into one qkv). Returns ``out``."""
    for key, pieces in parts.items():
        out[key] = torch.cat([pieces[j] for j in sorted(pieces)], dim=0)
    return out
