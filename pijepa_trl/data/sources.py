"""What an import reads, checked before any work: ``pijepa data import`` and the main job
refuse a source folder that holds no dataset of the format asked (exit 2, nothing written)
instead of failing once the run's folder exists, and ``pijepa data import`` refuses to
resume an import of the same source with settings that change its episodes."""

from __future__ import annotations

import os
from collections.abc import Sequence

from pijepa_trl.data.cast import (
    CAST_CONTENT_KEYS,
    CastConfig,
    cast_import_record,
    check_cast_splits,
    find_cast_datasets,
)
from pijepa_trl.data.gnm import (
    GNM_CONTENT_KEYS,
    GNMConfig,
    gnm_import_record,
    require_gnm_trajectories,
)
from pijepa_trl.data.importer import check_earlier_imports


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
    if fmt == "cast":
        find_cast_datasets(src, datasets)
        check_cast_splits(src, datasets, splits)
    elif fmt == "gnm":
        require_gnm_trajectories(src)
    else:
        raise ValueError(f"format: expected 'cast' or 'gnm', found {fmt!r}")


def check_resumed_import(
    fmt: str,
    src: str | os.PathLike,
    out: str | os.PathLike,
    config: CastConfig | GNMConfig,
    *,
    datasets: Sequence[str] | None = None,
    remedy: str | None = None,
) -> None:
    """``ValueError`` when ``out`` holds an import of ``src`` with other settings that
    change its episodes (:func:`~pijepa_trl.data.importer.check_earlier_imports`;
    ``remedy`` ends its message)."""
    if fmt == "cast":
        record, keys = cast_import_record(src, datasets, config), CAST_CONTENT_KEYS
    else:
        record, keys = gnm_import_record(src, config, config.splits), GNM_CONTENT_KEYS
    check_earlier_imports(out, record, keys, **({} if remedy is None else {"remedy": remedy}))


__all__ = ["check_import_source", "check_resumed_import"]
