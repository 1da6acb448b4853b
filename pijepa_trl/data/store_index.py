"""The index of an episode store: every episode's JSON part in one file, a cache.

Opening a store of 100k episodes by reading 100k ``episode.json`` files takes
seconds on a local disk and minutes on a network one. ``ROOT/index.jsonl``
holds the same information in one file, one line per episode: a small JSON
head, a tab, then the episode's ``episode.json`` content on one line::

    {"format": "pijepa_trl.episodes.index/1"}
    {"folder":"ep0","inode":1234,"episode_id":"ep0","length":20,"split":"train","n":311}<TAB>{...}
    ...

Opening parses only the heads (what ``len``, ``lengths()``, ``indices(split)``,
``index_of`` and the store order need); each full info is parsed when first
asked for. ``n`` is the length of the info text, so a torn or glued line is
recognised without parsing it (JSON text never holds a raw tab or newline).

The index is only a cache of the episode folders, never the truth:

* :func:`append_entry` adds one line after an episode folder is renamed into
  place (``write_episode`` calls it). Lines are appended with ``O_APPEND`` in
  one ``write``, so concurrent writers (generator workers, importers) do not
  interleave; a later line for the same folder wins (``overwrite=True``).
* :func:`open_index` lists ``ROOT/episodes`` (names and inode numbers, one
  ``scandir``, no file opened per episode) and trusts an index line only if its
  folder is listed with the same inode. Folders the index misses or
  misdescribes (written behind its back, a crash between the rename and the
  append, an overwrite) have their ``episode.json`` read; lines whose folder is
  gone are dropped; lines that do not parse (a torn append) are ignored. When
  anything was stale the index is rewritten, compacted, atomically (best
  effort: a read-only store is still opened, just slowly).

A crash therefore never loses an episode: at worst the next opening reads some
``episode.json`` files again. A writer appending while a reader rewrites may
lose its line from the index; the next opening reads that episode's JSON and
repairs it. Copying a whole store (``cp -r``, ``rsync``) gives every folder a
new inode: the copy's first opening reads every ``episode.json`` once and
rewrites its index. Not detected: an ``episode.json`` edited in place by hand,
or a folder deleted and then replaced by hand under the same name when the
file system hands the freed inode number to the new folder; call
:func:`rebuild_index` after such edits.

Example:
    >>> import tempfile, numpy as np
    >>> from pijepa_trl.data.episodes import Episode, write_episode
    >>> root = tempfile.mkdtemp()
    >>> _ = write_episode(root, Episode("ep0", np.zeros((3, 2, 2, 3), np.uint8), np.zeros((3, 3))))
    >>> names, infos, stats = open_index(root)
    >>> names, infos.lengths.tolist(), infos[0]["split"], stats.indexed, stats.read
    (['ep0'], [3], 'train', 1, 0)
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pijepa_trl.io import atomic_write_text

INDEX_FILE = "index.jsonl"
INDEX_FORMAT = "pijepa_trl.episodes.index/1"
_HEADER = json.dumps({"format": INDEX_FORMAT}) + "\n"
_SPLITS = ("train", "val", "test")  # = episodes.SPLITS (that module imports this one)
_log = logging.getLogger(__name__)


@dataclass
class IndexStats:
    """What :func:`open_index` found: how much of the store the index answered."""

    indexed: int = 0
    """Episodes whose JSON part came from the index."""
    read: int = 0
    """``episode.json`` files read because the index missed or misdescribed their folder."""
    dropped: int = 0
    """Index entries whose folder no longer exists."""
    corrupt: int = 0
    """Index lines that did not parse (e.g. a torn append), or 1 for an index of another format."""
    incomplete: int = 0
    """Listed folders without an ``episode.json`` (skipped, as they always were)."""
    rewritten: bool = False
    """Whether the index file was rewritten (it was stale or missing)."""

    @property
    def stale(self) -> bool:
        """Whether the index file differed from the episode folders."""
        return bool(self.read or self.dropped or self.corrupt)


class EpisodeInfos(Sequence):
    """The JSON part of every episode of a store, each parsed when first asked for.

    ``episode_ids``, ``lengths`` and ``splits`` are known without parsing.
    Items are the dicts a reader of each ``episode.json`` would get.
    """

    def __init__(
        self,
        root: Path,
        names: list[str],
        episode_ids: list[str],
        lengths: list[int],
        splits: list[str],
        items: list[str | dict],
    ):
        self._root = root
        self._names = names
        #: Every episode's id, in store order.
        self.episode_ids = episode_ids
        #: (E,) int64 number of steps of every episode.
        self.lengths = np.asarray(lengths, dtype=np.int64).reshape(len(names))
        #: Every episode's split, in store order.
        self.splits = splits
        self._items = items  # info text from the index (not parsed yet) or parsed dict

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        item = self._items[index]
        if isinstance(item, dict):
            return item
        index = range(len(self))[index]  # negative -> positive, IndexError when out of range
        try:
            info = json.loads(item)
            if not isinstance(info, dict):
                raise ValueError(f"expected a JSON object, found {type(info).__name__}")
        except ValueError as err:
            folder = self._root / "episodes" / self._names[index]
            _log.warning("%s: bad index entry (%s); reading its episode.json", folder, err)
            info = _read_info(folder)
        found = (info.get("episode_id"), info.get("length"), info.get("split"))
        expected = (self.episode_ids[index], int(self.lengths[index]), self.splits[index])
        if found != expected:
            raise ValueError(
                f"{self._root}: index says episode {self._names[index]!r} has (id, length, split) "
                f"{expected}, its info says {found}; run "
                "pijepa_trl.data.store_index.rebuild_index on the store"
            )
        self._items[index] = info
        return info

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def text(self, index: int) -> str:
        """Episode ``index``'s info as one line of JSON (unparsed if never asked for)."""
        item = self._items[index]
        return item if isinstance(item, str) else _info_text(item)


def index_path(root: str | os.PathLike) -> Path:
    """The index file of the store at ``root``."""
    return Path(root) / INDEX_FILE


def _info_text(info: dict) -> str:
    return json.dumps(info, separators=(",", ":"))


def _entry_line(name: str, inode: int, episode_id, length, split, info_text: str) -> str:
    head = {
        "folder": name,
        "inode": int(inode),
        "episode_id": episode_id,
        "length": int(length),
        "split": split,
        "n": len(info_text),
    }
    return json.dumps(head, separators=(",", ":")) + "\t" + info_text + "\n"


def append_entry(root: str | os.PathLike, folder: str | os.PathLike, info: dict) -> None:
    """Record episode ``folder`` (already in place under ``root/episodes``) in the index.

    ``info`` is the folder's parsed ``episode.json``. Creates the index (with
    its format line) if needed. Failure to write is logged, not raised: the
    episode is on disk and the next opening indexes it.
    """
    folder = Path(folder)
    path = index_path(root)
    try:
        inode = os.stat(folder).st_ino
        text = _info_text(info)
        line = _entry_line(
            folder.name, inode, info["episode_id"], info["length"], info["split"], text
        ).encode()
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
            line = _HEADER.encode() + line
        except FileExistsError:
            fd = os.open(path, os.O_WRONLY | os.O_APPEND)
        try:
            os.write(fd, line)  # one write: concurrent O_APPEND writers do not interleave
        finally:
            os.close(fd)
    except OSError as err:
        _log.warning("%s: could not update the episode index (%s); it will be rebuilt", path, err)


def _list_folders(root: Path) -> dict[str, int]:
    """Episode folder name -> inode number, from one directory listing."""
    ep_dir = root / "episodes"
    if not ep_dir.is_dir():
        return {}
    with os.scandir(ep_dir) as it:
        # Temporary folders of an interrupted writer start with ".tmp".
        return {e.name: e.inode() for e in it if not e.name.startswith(".") and e.is_dir()}


def _parse_index(text: str) -> tuple[dict[str, tuple[int, dict, str]], int, int, bool]:
    """Parse the heads of an index file's lines (not the infos).

    Returns:
        ``(entries, entry lines, corrupt lines, format ok)``; ``entries`` maps a
        folder name to its last line's ``(inode, head, info text)``.
    """
    heads, bodies = [], []
    for line in text.split("\n"):
        if line.strip():
            head, tab, body = line.partition("\t")
            heads.append(head)
            bodies.append(body if tab else None)
    try:  # fast path: every head in one parse
        records = json.loads("[" + ",".join(heads) + "]")
        if len(records) != len(heads):
            raise ValueError("a head parsed as several values")
    except ValueError:
        records = []
        for head in heads:
            try:
                records.append(json.loads(head))
            except ValueError:
                records.append(None)
    entries: dict[str, tuple[int, dict, str]] = {}
    n_entries = corrupt = 0
    for rec, body in zip(records, bodies):
        if body is None and isinstance(rec, dict) and len(rec) == 1 and "format" in rec:
            if rec["format"] != INDEX_FORMAT:
                return {}, 0, 1, False
            continue
        try:
            name, inode, length = rec["folder"], rec["inode"], rec["length"]
            ok = (
                isinstance(name, str)
                and type(inode) is int
                and type(length) is int
                and isinstance(rec["episode_id"], str)
                and rec["split"] in _SPLITS
                and body is not None
                and len(body) == rec["n"]  # a torn line, or two glued by a torn append
            )
        except (TypeError, KeyError):
            ok = False
        if not ok:
            corrupt += 1
            continue
        entries[name] = (inode, rec, body)
        n_entries += 1
    return entries, n_entries, corrupt, True


def _read_info(folder: Path) -> dict:
    """The parsed ``episode.json`` of ``folder``."""
    return json.loads((folder / "episode.json").read_text())


def _write_index(root: Path, names: list[str], inodes: list[int], infos: EpisodeInfos) -> bool:
    lines = [
        _entry_line(name, inode, eid, length, split, infos.text(k))
        for k, (name, inode, eid, length, split) in enumerate(
            zip(names, inodes, infos.episode_ids, infos.lengths.tolist(), infos.splits)
        )
    ]
    try:
        atomic_write_text(index_path(root), _HEADER + "".join(lines))
    except OSError as err:
        _log.warning("%s: could not rewrite the episode index (%s)", index_path(root), err)
        return False
    return True


def open_index(
    root: str | os.PathLike, *, rebuild: bool = False
) -> tuple[list[str], EpisodeInfos, IndexStats]:
    """The episode folders of the store at ``root`` (sorted) and their JSON parts.

    Reads the index and one listing of ``root/episodes``; reads ``episode.json``
    only for folders the index does not describe (all of them when ``rebuild``
    or when there is no index), and rewrites the index if it was stale.

    Returns:
        ``(folder names, infos, stats)``; ``infos[k]`` equals the parsed
        ``episode.json`` of folder ``names[k]``.
    """
    root = Path(root)
    listing = _list_folders(root)
    path = index_path(root)
    stats = IndexStats()
    entries: dict[str, tuple[int, dict, str]] = {}
    n_entries, format_ok, exists = 0, True, False
    if not rebuild:
        try:
            text = path.read_text()
            exists = True
        except FileNotFoundError:
            text = ""
        except (OSError, UnicodeDecodeError):
            text, exists, stats.corrupt = "", True, 1
        entries, n_entries, corrupt, format_ok = _parse_index(text)
        stats.corrupt += corrupt
    names, inodes, ids, lengths, splits, items = [], [], [], [], [], []
    for name in sorted(listing):
        inode = listing[name]
        entry = entries.get(name)
        if entry is not None and entry[0] == inode:
            head, item = entry[1], entry[2]
            stats.indexed += 1
        else:
            folder = root / "episodes" / name
            try:
                head = item = _read_info(folder)
            except FileNotFoundError:
                stats.incomplete += 1
                continue
            if not isinstance(head, dict) or not all(
                k in head for k in ("episode_id", "length", "split")
            ):
                raise ValueError(
                    f"{folder / 'episode.json'}: expected an object with episode_id, length "
                    f"and split, found {str(head)[:200]}"
                )
            stats.read += 1
        names.append(name)
        inodes.append(inode)
        ids.append(head["episode_id"])
        lengths.append(head["length"])
        splits.append(head["split"])
        items.append(item)
    infos = EpisodeInfos(root, names, ids, lengths, splits, items)
    stats.dropped = sum(1 for name in entries if name not in listing)
    needs_write = (
        rebuild
        or stats.stale
        or not format_ok
        or n_entries != len(entries)  # superseded lines of overwritten episodes
        or (not exists and names)
    )
    if needs_write:
        if stats.stale and exists:
            _log.info(
                "%s: index stale (%d episode.json read, %d dropped, %d corrupt lines); rewriting",
                path,
                stats.read,
                stats.dropped,
                stats.corrupt,
            )
        stats.rewritten = _write_index(root, names, inodes, infos)
    return names, infos, stats


def rebuild_index(root: str | os.PathLike) -> IndexStats:
    """Rewrite the index of the store at ``root`` from every ``episode.json``.

    Needed only after editing an ``episode.json`` in place; every other change
    is detected when the store is opened.
    """
    return open_index(root, rebuild=True)[2]
