"""Check every episode of a store against what was written, and delete the damaged ones.

Episodes are written atomically and carry a fingerprint of their frames, poses and
placeholder flags (:func:`~pijepa_trl.data.episodes.content_fingerprint`), so a store
can only break from outside: a copy cut short, a disk error, a file edited by hand.
The commands that read a store name such an episode when they reach it; this reads
all of them first (``pijepa data verify``), and with ``delete=True`` removes their
folders, so that running the import or the generation again writes them back (both
resume: they write the episodes that are missing).

Example:
    >>> import tempfile
    >>> from pijepa_trl.data.episodes import Episode, write_episode
    >>> root = tempfile.mkdtemp()
    >>> _ = write_episode(root, Episode("e0", np.zeros((3, 4, 4, 3), np.uint8), np.zeros((3, 3))))
    >>> verify_store(EpisodeStore(root), progress=False).damaged
    []
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field

import numpy as np

from pijepa_trl.data.episodes import DamagedEpisodeError, EpisodeStore, content_fingerprint
from pijepa_trl.progress import progress_bar


@dataclass
class VerifyReport:
    """What :func:`verify_store` found."""

    episodes: int = 0
    """Episodes checked."""
    damaged: list[dict] = field(default_factory=list)
    """``{"episode_id", "folder", "problem"}`` of each damaged episode, in store order."""
    unfingerprinted: int = 0
    """Episodes written before fingerprints existed: read, but their content not compared."""
    deleted: bool = False
    """Whether the damaged episodes' folders were removed."""


def episode_problem(store: EpisodeStore, index: int) -> str | None:
    """Why episode ``index`` of ``store`` is damaged, or None: its arrays load with the
    shapes its index records, its poses are finite and its content has the fingerprint
    it was written with."""
    length = int(store.info(index)["length"])
    try:
        pixels, pose, placeholder = store.pixels(index), store.pose(index), store.placeholder(index)
        if pixels.ndim != 4 or len(pixels) != length or pixels.dtype != np.uint8:
            return f"pixels.npy holds {pixels.dtype} {pixels.shape}, expected ({length}, H, W, 3) uint8"
        if placeholder.shape != (length,):
            return f"placeholder.npy has shape {placeholder.shape}, expected ({length},)"
        saved = store.info(index).get("fingerprint")
        if saved is not None and content_fingerprint(pixels, pose, placeholder) != saved:
            return "its frames, poses or placeholder flags differ from what was written"
    except DamagedEpisodeError as e:  # the store's own checks: unreadable, NaN or reshaped
        return e.problem
    return None


def verify_store(
    store: EpisodeStore, *, delete: bool = False, progress: bool = True
) -> VerifyReport:
    """Check every episode of ``store`` (:func:`episode_problem`); with ``delete``, remove
    the folders of the damaged ones once all are checked (the index repairs itself when
    the store is next opened)."""
    report = VerifyReport(episodes=len(store))
    for i in progress_bar(range(len(store)), desc="verify", unit="ep", disable=not progress):
        problem = episode_problem(store, i)
        if problem is not None:
            folder = store.episode_folder(i)
            report.damaged.append(
                {
                    "episode_id": store.info(i)["episode_id"],
                    "folder": str(folder),
                    "problem": problem,
                }
            )
        elif store.info(i).get("fingerprint") is None:
            report.unfingerprinted += 1
    if delete and report.damaged:
        store.close()  # its memmaps of the folders about to go
        for entry in report.damaged:
            shutil.rmtree(entry["folder"])
        report.deleted = True
    return report


__all__ = ["VerifyReport", "episode_problem", "verify_store"]
