"""What an import reads, checked before any work: ``pijepa data import`` and the main job
refuse a source folder that holds no dataset of the format asked (exit 2, nothing written)
instead of failing once the run's folder exists."""

from __future__ import annotations

import os
from collections.abc import Sequence

from pijepa_trl.data.cast import find_cast_datasets
from pijepa_trl.data.gnm import require_gnm_trajectories


def check_import_source(
    fmt: str, src: str | os.PathLike, *, datasets: Sequence[str] | None = None
) -> None:
    """Raise (``FileNotFoundError``/``ValueError`` naming what was expected) unless ``src``
    holds a CAST dataset (TFDS ``dataset_info.json``; ``datasets``: the names asked) or GNM
    trajectories (``<traj>/traj_data.pkl``), as ``fmt`` says. Reads folder listings only."""
    if fmt == "cast":
        find_cast_datasets(src, datasets)
    elif fmt == "gnm":
        require_gnm_trajectories(src)
    else:
        raise ValueError(f"format: expected 'cast' or 'gnm', found {fmt!r}")
