"""What a data folder holds, told from its listing, so that a folder given with the wrong
``--format`` (or none) is refused with the format that reads it.

Kept free of the readers' modules: :class:`~pijepa_trl.data.episodes.EpisodeStore` uses it
to say what a folder without ``store.json`` is instead.
"""

from __future__ import annotations

import os
from pathlib import Path

#: What each kind of source folder holds, in words.
_KINDS = {
    "cast": "a CAST / TFDS dataset (dataset_info.json)",
    "gnm": "GNM trajectories (<traj>/traj_data.pkl)",
}


def source_kind(src: str | os.PathLike) -> str | None:
    """What ``src`` holds: ``"store"``, ``"cast"`` (a TFDS dataset, its version folder's
    parent or a folder of datasets), ``"gnm"``, or None (none of them, or no folder)."""
    src = Path(src)
    if not src.is_dir():
        return None
    if (src / "store.json").is_file():
        return "store"
    if _has(src, "dataset_info.json") or _has(src, "*/dataset_info.json"):
        return "cast"
    if any((p / "traj_data.pkl").is_file() for p in src.iterdir()):
        return "gnm"
    # two levels down last: in a GNM folder it would list every trajectory's frames
    return "cast" if _has(src, "*/*/dataset_info.json") else None


def _has(folder: Path, pattern: str) -> bool:
    return next(folder.glob(pattern), None) is not None


def format_hint(src: str | os.PathLike, asked: str) -> str:
    """``"; it holds ...: give --format X"`` when ``src`` holds a source of another format
    than ``asked`` (``store``, ``cast``, ``gnm``), else ``""``: the end of a refusal."""
    kind = source_kind(src)
    if kind is None and source_kind(Path(src) / "data") == "store":  # a main-job run's folder
        return f"; it holds a run whose episode store is {Path(src) / 'data'}"
    if kind is None or kind == asked:
        return ""
    if kind == "store":
        return "; it is an episode store (store.json): read it as it is (--data with no --format)"
    return (
        f"; it holds {_KINDS[kind]}: import the folder with `pijepa data import --format {kind}`, "
        f"or give the main job --format {kind}"
    )
