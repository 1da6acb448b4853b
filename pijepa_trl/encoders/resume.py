"""A stopped ``pijepa train-encoder`` resumes where it stood, to the same weights.

The encoder's training keeps its progress in ``OUT.resume`` beside the weights file
``OUT`` it is to write: the backbone, the temperature, the optimiser and schedule, the
batch generator's and torch's RNG states, the losses so far and the settings it runs
with. It is written atomically every ``ckpt_every`` steps and at the step a signal
stops the training; the same command then continues from it and ends with the weights
an uninterrupted run writes (tested bit for bit). The file is removed once ``OUT`` is
written. A progress file of other settings is never resumed nor written over.

Why not the world model's :class:`~pijepa_trl.training.Trainer`: its AdamW groups, warm-up
and clipping differ from the recipe the shipped weights were trained with, and moving
the encoder onto it would change those weights and every result planned on them.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from pijepa_trl.configuration import ReuseRefused, config_diff
from pijepa_trl.io import atomic_torch_save
from pijepa_trl.training.checkpoint import safe_torch_load

#: Appended to the weights file's name for its training's progress file.
RESUME_SUFFIX = ".resume"

_FORMAT = "pijepa_trl.encoder_training/1"


def resume_path(out: str | Path) -> Path:
    """``OUT.resume``: where the training of the weights file ``out`` keeps its progress."""
    out = Path(out)
    return out.with_name(out.name + RESUME_SUFFIX)


def settings_of(training, arch, store_root) -> dict:
    """The settings a weights file or a progress file records (JSON types)."""
    return {
        "training": json.loads(json.dumps(asdict(training))),
        "arch": json.loads(json.dumps(asdict(arch))),
        "store": str(store_root),
    }


def settings_differ(saved: dict, training, arch, store_root) -> list[str]:
    """``"path: saved=... asked=..."`` for every setting that changes the weights
    (the RUNTIME ones, threads and ``ckpt_every``, are left out)."""
    differ = config_diff(saved, {"training": training, "arch": arch})
    if saved.get("store") != str(store_root):
        differ.append(f"data: saved={saved.get('store')!r} asked={str(store_root)!r}")
    return differ


def save_progress(out: str | Path, state: dict, settings: dict) -> Path:
    """Write ``state`` (tensors and plain data) and ``settings`` to ``OUT.resume`` atomically."""
    path = resume_path(out)
    atomic_torch_save(path, {"format": _FORMAT, "settings": settings, **state})
    return path


def load_progress(out: str | Path, training, arch, store_root) -> dict | None:
    """The progress of a stopped training of ``out`` with these settings, or None if none.

    Raises:
        ReuseRefused: the progress file belongs to a training of other settings.
        ValueError: it is damaged or not a progress file (it is left as it is).
    """
    path = resume_path(out)
    if not path.exists():
        return None
    try:
        state = safe_torch_load(path)
    except ValueError as e:
        raise ValueError(f"{e}; move it away to train {out} from the start") from e
    if not isinstance(state, dict) or state.get("format") != _FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(
            f"{path}: expected the progress of a stopped pijepa train-encoder (format "
            f"{_FORMAT!r}), found {found!r}; move it away to train {out} from the start"
        )
    differ = settings_differ(state["settings"], training, arch, store_root)
    if differ:
        raise ReuseRefused(
            f"out: {path} holds a stopped training of {out} with other settings "
            f"({'; '.join(differ)}); run it with its own settings to finish it, or delete "
            "it to train from the start"
        )
    return state


__all__ = [
    "RESUME_SUFFIX",
    "load_progress",
    "resume_path",
    "save_progress",
    "settings_differ",
    "settings_of",
]
