"""Streaming import of episodes into an :class:`~pijepa_trl.data.episodes.EpisodeStore`.

Readers (CAST, GNM, NavWorld...) yield :class:`~pijepa_trl.data.episodes.Episode`
objects one at a time; :func:`import_episodes` writes each one atomically and
drops it before the next is read, so an import never holds more than one
episode in memory, whatever the size of the dataset. An interrupted import is
resumed by running it again: episodes already in the store are skipped.

Example:
    >>> import tempfile
    >>> from pijepa_trl.data.episodes import Episode
    >>> eps = (Episode(f"e{k}", np.zeros((3, 2, 2, 3), np.uint8), np.zeros((3, 3))) for k in range(4))
    >>> report = import_episodes(eps, tempfile.mkdtemp(), progress=False)
    >>> report.written, report.steps
    (4, 12)
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pijepa_trl.data.episodes import (
    Episode,
    _init_store,
    content_fingerprint,
    read_json_file,
    safe_episode_id,
    write_episode,
)
from pijepa_trl.data.resize import check_image_size  # noqa: F401  (re-exported for importers)
from pijepa_trl.io import atomic_write_json
from pijepa_trl.progress import progress_bar


@dataclass(frozen=True)
class SkippedEpisode:
    """Yielded by a reader instead of an episode it did not decode because it is already stored."""

    episode_id: str


@dataclass
class ImportReport:
    """What an import did."""

    written: int = 0
    """Episodes written."""
    skipped: int = 0
    """Episodes already present (resumed import), left untouched."""
    steps: int = 0
    """Steps written."""
    bytes_written: int = 0
    """Array bytes written."""
    peak_episode_bytes: int = 0
    """Largest in-memory episode (pixels + poses + flags) seen."""
    per_split: dict = field(default_factory=dict)
    """Episodes written per split."""


@dataclass
class DamagedSourceEpisodes:
    """The episodes an import found breaking the format, and what it does with them.

    Without ``skip`` the first one stops the import (:meth:`handle`), naming the way
    past; with it each is left out, listed with why in ``import.json`` (``damaged``)
    and named in a warning (:meth:`warn`): real recordings hold a few.
    """

    fmt: str
    """The source format (``cast``, ``gnm``): the main job's flag is ``--<fmt>.skip-damaged``."""
    unit: str
    """What the source calls one episode (``trajectory``, ``episode``)."""
    units: str
    """Its plural."""
    skip: bool = False
    entries: list[dict] = field(default_factory=list)

    def handle(self, name: str, error: Exception) -> None:
        """Record ``name`` as left out (``skip``), or raise the ``ValueError`` that stops;
        ``error``'s message names where the damage is (a file, a record)."""
        if not self.skip:
            raise ValueError(
                f"{error} (set skip_damaged, --skip-damaged or the main job's "
                f"--{self.fmt}.skip-damaged, to leave out the {self.units} that break the "
                "format, listed in import.json)"
            ) from None
        self.entries.append({self.unit: name, "error": str(error)})

    def warn(self) -> None:
        """Name the ones left out on stderr (a warning: shown with or without progress)."""
        if self.entries:
            first = "; ".join(d["error"] for d in self.entries[:3])  # each names its place
            print(
                f"[import {self.fmt}] left out {len(self.entries)} damaged "
                f"{self.unit if len(self.entries) == 1 else self.units} "
                f"(skip_damaged): {first}",
                file=sys.stderr,
                flush=True,
            )


def _check_same_content(folder: Path, episode: Episode) -> None:
    """A resumed import may skip a stored episode only if it is the same episode.

    Same content (fingerprint of frames, poses, placeholders) and the same split,
    instructions and metadata: an import with other options (another hold-out,
    other labels) into the same store is an error, not a silent mix.
    """
    info_path = folder / "episode.json"
    if not info_path.is_file():
        return
    stored = read_json_file(info_path)
    differ = []
    if stored.get("fingerprint") is not None:
        new = content_fingerprint(episode.pixels, episode.pose, episode.placeholder)
        if new != stored["fingerprint"]:
            differ.append("frames or poses")
    fresh = json.loads(json.dumps(episode.info()))  # as it would be stored
    for key in ("split", "instructions", "metadata"):
        if key in stored and stored[key] != fresh[key]:
            differ.append(key)
    if differ:
        raise ValueError(
            f"{folder}: episode {episode.episode_id!r} is already in the store with other "
            f"{', '.join(differ)} (another dataset, or other import options); import into "
            "another --out, or pass --overwrite to replace it"
        )


def episode_nbytes(episode: Episode) -> int:
    """Bytes of an episode's arrays (what it costs in memory while being imported)."""
    return int(
        episode.pixels.nbytes
        + np.asarray(episode.pose).nbytes
        + np.asarray(episode.placeholder).nbytes
    )


#: How a refused resume is mended with ``pijepa data import``.
OVERWRITE_REMEDY = "use another output folder, or --overwrite to rewrite them"


def check_earlier_imports(
    out: str | os.PathLike,
    record: dict,
    keys: Iterable[str],
    *,
    what: str = "out",
    remedy: str = OVERWRITE_REMEDY,
) -> None:
    """Raise ``ValueError`` when ``out``'s ``import.json`` records an import of the same
    format and source with other values of ``keys`` (the settings that change what an
    episode holds: its image size, say). A resumed import skips the episodes it finds
    stored without decoding them, so it would otherwise keep the earlier settings' frames
    under the new settings' name, without a word."""
    log = Path(out) / "import.json"
    if not log.is_file():
        return
    asked = json.loads(json.dumps({k: record.get(k) for k in keys}))  # tuples as lists
    same_source = [
        entry
        for entry in json.loads(log.read_text()).get("imports", [])
        if (entry.get("format"), entry.get("source")) == (record["format"], record["source"])
    ]
    if not same_source:
        return
    latest = same_source[-1]  # an --overwrite rewrote the episodes of the ones before it
    differ = [
        f"{k}: saved={latest.get(k)!r} asked={v!r}" for k, v in asked.items() if latest.get(k) != v
    ]
    if differ:
        raise ValueError(
            f"{what}: {out} holds episodes imported from {record['source']} with other "
            f"settings ({'; '.join(differ)}); {remedy}"
        )


def import_episodes(
    episodes: Iterable[Episode | SkippedEpisode],
    out: str | os.PathLike,
    *,
    total: int | None = None,
    overwrite: bool = False,
    memory_budget_bytes: int | None = None,
    progress: bool = True,
    desc: str = "import",
    on_episode: Callable[[Episode], None] | None = None,
    store_meta: dict | None = None,
) -> ImportReport:
    """Write every episode of ``episodes`` into the store at ``out``, one at a time.

    Args:
        episodes: an iterable (ideally a generator) of episodes; a reader may yield a
            :class:`SkippedEpisode` for one it knows is stored (resume without decoding).
        out: the store folder (created if needed).
        total: number of episodes, for the progress bar.
        overwrite: rewrite episodes that exist; otherwise they are skipped (resume), after
            checking they hold the same content (same fingerprint): an episode id
            already used by other data is an error, never a silent skip.
        memory_budget_bytes: refuse (``ValueError``) any single episode whose arrays
            exceed this: the import streams, so this bounds its memory use.
        progress: show progress (a tqdm bar on a terminal, periodic lines in a log).
        desc: progress bar label.
        on_episode: called with each episode after it is written.
        store_meta: extra JSON appended, with the counts, to the ``imports`` list of
            ``<out>/import.json`` when the import completes.

    Returns:
        An :class:`ImportReport`.

    Raises:
        ValueError: an episode over ``memory_budget_bytes``, or no episode at all
            (an import that finds nothing is an error, never an empty success).
    """
    out = Path(out)
    _init_store(out)
    report = ImportReport()
    bar = progress_bar(total=total, desc=desc, unit="ep", disable=not progress)
    try:
        for episode in episodes:
            if isinstance(episode, SkippedEpisode):
                report.skipped += 1
                bar.update(1)
                continue
            nbytes = episode_nbytes(episode)
            report.peak_episode_bytes = max(report.peak_episode_bytes, nbytes)
            if memory_budget_bytes is not None and nbytes > memory_budget_bytes:
                raise ValueError(
                    f"episode {episode.episode_id!r} needs {nbytes} bytes in memory, over the "
                    f"budget of {memory_budget_bytes}; raise the budget or resize images on import"
                )
            folder = out / "episodes" / safe_episode_id(episode.episode_id)
            if folder.exists() and not overwrite:
                _check_same_content(folder, episode)
                report.skipped += 1
            else:
                write_episode(out, episode, overwrite=overwrite)
                report.written += 1
                report.steps += len(episode)
                report.bytes_written += nbytes
                report.per_split[episode.split] = report.per_split.get(episode.split, 0) + 1
                if on_episode is not None:
                    on_episode(episode)
            bar.update(1)
            bar.set_postfix(steps=report.steps, skipped=report.skipped)
            del episode
    finally:
        bar.close()
    if report.written + report.skipped == 0:
        raise ValueError(
            f"{desc}: found no episode to import into {out}; check the source folder "
            "(and the dataset / split names given)"
        )
    record = {
        "written": report.written,
        "skipped": report.skipped,
        "steps": report.steps,
        "per_split": report.per_split,
        **(store_meta or {}),
    }
    # One entry per import run into this store (several datasets may share one store).
    log_path = out / "import.json"
    log = json.loads(log_path.read_text()) if log_path.exists() else {"imports": []}
    log["imports"].append(record)
    atomic_write_json(log_path, log)
    return report
