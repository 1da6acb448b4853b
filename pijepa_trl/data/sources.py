"""What an import reads, checked before any work: ``pijepa data import`` and the main job
refuse a source folder that holds no dataset of the format asked (exit 2, nothing written)
instead of failing once the run's folder exists, and ``pijepa data import`` refuses to
resume an import of the same source with settings that change its episodes."""

from __future__ import annotations

import os
from collections.abc import Sequence

from pijepa_trl.data.cast import (
    CastConfig,
    check_cast_resume,
    check_cast_splits,
    find_cast_datasets,
)
from pijepa_trl.data.gnm import GNMConfig, check_gnm_resume, require_gnm_trajectories
from pijepa_trl.data.importer import OVERWRITE_REMEDY
from pijepa_trl.data.kinds import format_hint


def check_import_source(
    fmt: str,
    src: str | os.PathLike,
    *,
    datasets: Sequence[str] | None = None,
    splits: Sequence[str] | None = None,
) -> None:
    """Raise (``FileNotFoundError``/``ValueError`` naming what was expected) unless ``src``
    holds a CAST dataset (TFDS ``dataset_info.json``; ``datasets``: the names asked, with
    the RLDS ``splits`` asked) or GNM trajectories (``<traj>/traj_data.pkl``), as ``fmt``
    says. Reads folder listings and ``dataset_info.json`` only."""
    if fmt not in ("cast", "gnm"):
        raise ValueError(f"format: expected 'cast' or 'gnm', found {fmt!r}")
    try:
        if fmt == "cast":
            find_cast_datasets(src, datasets)
            check_cast_splits(src, datasets, splits)
        else:
            require_gnm_trajectories(src)
    except (FileNotFoundError, ValueError) as e:
        hint = format_hint(src, fmt)
        if not hint:
            raise
        raise type(e)(f"{e}{hint}") from None


def check_resumed_import(
    fmt: str,
    src: str | os.PathLike,
    out: str | os.PathLike,
    config: CastConfig | GNMConfig,
    *,
    datasets: Sequence[str] | None = None,
    remedy: str = OVERWRITE_REMEDY,
) -> None:
    """``ValueError`` when ``out`` holds an import of ``src`` with other settings that
    change its episodes, before the import itself checks it (``remedy`` ends the message)."""
    if fmt == "cast":
        check_cast_resume(src, out, datasets=datasets, config=config, remedy=remedy)
    else:
        check_gnm_resume(src, out, config=config, splits_dir=config.splits, remedy=remedy)


__all__ = ["check_import_source", "check_resumed_import"]
