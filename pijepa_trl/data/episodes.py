"""The one on-disk episode format every source is converted to.

Layout of a store ``ROOT``::

    ROOT/store.json                      {"format": "pijepa_trl.episodes/1", ...}
    ROOT/episodes/<episode_id>/
        pixels.npy       (T, H, W, 3) uint8
        pose.npy         (T, 3) float64, x, y in metres, yaw in radians
        placeholder.npy  (T,) bool, True for frames that carry no image (all-white tails)
        episode.json     id, source, split, instructions, metadata, fingerprint
    ROOT/index.jsonl                     every episode.json in one file (a cache, see
                                         :mod:`pijepa_trl.data.store_index`)

Each episode's ``fingerprint`` (:func:`content_fingerprint`, a hash of its
frames, poses and placeholder flags) is computed when it is written: consumers
that derive data from a store (the feature cache) record it, so a store
regenerated or re-imported with other content under the same episode ids is
detected (:meth:`EpisodeStore.fingerprint`).

Each episode folder is written under a temporary name and renamed into place
only when complete, so an interrupted writer never leaves an episode that
loads. Arrays are opened memory-mapped: a store may be larger than RAM.
Opening a store reads its index and one listing of ``ROOT/episodes``, not
every ``episode.json``; the index is checked against the listing and repaired
when stale, so it can never hide or invent an episode.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.data.kinds import format_hint
from pijepa_trl.data.store_index import IndexStats, append_entry, open_index
from pijepa_trl.io import atomic_path, atomic_write_json

STORE_FORMAT = "pijepa_trl.episodes/1"
SPLITS = ("train", "val", "test")
#: How many memory-mapped arrays an EpisodeStore keeps open at once.
_OPEN_MEMMAPS = 96
_SAFE_ID = re.compile(r"[^A-Za-z0-9_.=-]+")


def read_json_file(path: str | os.PathLike):
    """The JSON content of ``path``; a damaged file is a ``ValueError`` naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(
            f"{path}: not valid JSON ({e}); the file is damaged (an interrupted copy?) "
            "or not the file expected here"
        ) from None


def safe_episode_id(raw: str) -> str:
    """A file-system-safe form of an episode id (keeps letters, digits, ``_.=-``)."""
    safe = _SAFE_ID.sub("_", raw).strip("._")
    if not safe:
        raise ValueError(f"episode id {raw!r} has no usable characters")
    return safe


def content_fingerprint(pixels: np.ndarray, pose: np.ndarray, placeholder: np.ndarray) -> str:
    """``"b2:<hex>"``: BLAKE2b-128 of an episode's frames, poses (float64) and placeholder flags.

    Example:
        >>> px, pose = np.zeros((2, 2, 2, 3), np.uint8), np.zeros((2, 3))
        >>> a = content_fingerprint(px, pose, np.zeros(2, bool))
        >>> pose[1, 0] = 1e-9
        >>> a == content_fingerprint(px, pose, np.zeros(2, bool)), a[:3]
        (False, 'b2:')
    """
    h = hashlib.blake2b(digest_size=16)
    for arr in (
        np.asarray(pose, dtype=np.float64),
        np.asarray(placeholder, dtype=bool),
        np.asarray(pixels, dtype=np.uint8),
    ):
        arr = np.ascontiguousarray(arr)
        h.update(repr(arr.shape).encode())
        h.update(memoryview(arr.reshape(-1)).cast("B"))
    return "b2:" + h.hexdigest()


@dataclass
class Episode:
    """One episode: frames, poses, instructions and metadata.

    Attributes:
        episode_id: unique within a store.
        pixels: (T, H, W, 3) uint8 RGB frames.
        pose: (T, 3) float64 poses (x, y metres; yaw radians).
        instructions: the episode's instructions (alternatives; one is drawn per sample).
        split: ``"train"``, ``"val"`` or ``"test"``.
        source: where it came from (``"navworld"``, ``"cast_filtered_dataset"``, ``"gnm"``...).
        placeholder: (T,) bool, True for frames without a real image.
        metadata: JSON-serialisable extras (``normalization_factor``, ``metres_per_step``...).
    """

    episode_id: str
    pixels: np.ndarray
    pose: np.ndarray
    instructions: list[str] = field(default_factory=list)
    split: str = "train"
    source: str = ""
    placeholder: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.pose = np.asarray(self.pose)
        if self.placeholder is None:
            self.placeholder = np.zeros(len(self.pose), dtype=bool)
        self.validate()

    def __len__(self) -> int:
        return int(self.pose.shape[0])

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field that breaks the format."""
        name = f"episode {self.episode_id!r}"
        px, pose = self.pixels, self.pose
        if px.ndim != 4 or px.shape[-1] != 3:
            raise ValueError(f"{name}: pixels must be (T, H, W, 3), found shape {tuple(px.shape)}")
        if px.dtype != np.uint8:
            raise ValueError(f"{name}: pixels must be uint8, found {px.dtype}")
        if pose.ndim != 2 or pose.shape[1] != 3:
            raise ValueError(
                f"{name}: pose must be (T, 3) as (x, y, yaw), found {tuple(pose.shape)}"
            )
        if len(px) != len(pose):
            raise ValueError(f"{name}: {len(px)} frames but {len(pose)} poses")
        if len(pose) == 0:
            raise ValueError(f"{name}: has no steps")
        if not np.isfinite(pose).all():
            raise ValueError(
                f"{name}: pose holds NaN/inf at steps {np.nonzero(~np.isfinite(pose).all(1))[0][:5]}"
            )
        if self.placeholder.shape != (len(pose),):
            raise ValueError(
                f"{name}: placeholder must be ({len(pose)},), found {tuple(self.placeholder.shape)}"
            )
        if self.split not in SPLITS:
            raise ValueError(f"{name}: split must be one of {SPLITS}, found {self.split!r}")
        if not all(isinstance(s, str) for s in self.instructions):
            raise ValueError(f"{name}: instructions must be strings, found {self.instructions!r}")

    def info(self) -> dict:
        """The JSON part of the episode (everything but the arrays)."""
        return {
            "episode_id": self.episode_id,
            "length": len(self),
            "image_shape": list(self.pixels.shape[1:]),
            "instructions": list(self.instructions),
            "split": self.split,
            "source": self.source,
            "num_placeholder": int(np.count_nonzero(self.placeholder)),
            "metadata": self.metadata,
        }

    def to_tensordict(self):
        """A TensorDict with batch size [T]: ``pixels``, ``pose``, ``placeholder``.

        Instructions and metadata are not per step; read them from the episode.
        """
        return TensorDict(
            {
                keys.PIXELS: torch.from_numpy(np.ascontiguousarray(self.pixels)),
                keys.POSE: torch.from_numpy(np.ascontiguousarray(self.pose)),
                "placeholder": torch.from_numpy(np.ascontiguousarray(self.placeholder)),
            },
            batch_size=[len(self)],
        )


class DamagedEpisodeError(ValueError):
    """An episode's file changed from outside the store (they are written atomically):
    unreadable, cut short, or holding what the format forbids. ``problem`` says what, in
    a few words."""

    problem: str = ""


def _init_store(root: Path, **store_meta) -> None:
    meta_path = root / "store.json"
    if meta_path.exists():
        found = read_json_file(meta_path).get("format")
        if found != STORE_FORMAT:
            raise ValueError(
                f"{root}: expected an episode store of format {STORE_FORMAT!r}, found {found!r}"
            )
        return
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_json(meta_path, {"format": STORE_FORMAT, **store_meta})


def write_episode(root: str | os.PathLike, episode: Episode, *, overwrite: bool = False) -> Path:
    """Write ``episode`` into the store at ``root`` (created if needed), atomically.

    Returns the episode's folder. Raises ``FileExistsError`` if an episode with
    the same id exists, unless ``overwrite``. The store's index gets one line
    appended once the folder is in place.
    """
    root = Path(root)
    _init_store(root)
    episode.validate()
    folder = root / "episodes" / safe_episode_id(episode.episode_id)
    if folder.exists() and not overwrite:
        raise FileExistsError(f"{folder}: episode {episode.episode_id!r} already exists")
    info = episode.info()
    info["fingerprint"] = content_fingerprint(episode.pixels, episode.pose, episode.placeholder)
    info_text = json.dumps(info, indent=1)
    with atomic_path(folder) as tmp:
        tmp.mkdir()
        np.save(tmp / "pixels.npy", np.ascontiguousarray(episode.pixels))
        np.save(tmp / "pose.npy", np.asarray(episode.pose, dtype=np.float64))
        np.save(tmp / "placeholder.npy", np.asarray(episode.placeholder, dtype=bool))
        (tmp / "episode.json").write_text(info_text + "\n")
    # The index holds exactly what a reader of episode.json would parse.
    append_entry(root, folder, json.loads(info_text))
    return folder


class EpisodeStore:
    """Read access to an episode store: by index, by id, by split, by window.

    Arrays are memory-mapped; nothing is loaded until indexed. Opening reads
    the store's index (``ROOT/index.jsonl``) and lists ``ROOT/episodes``; only
    the ``episode.json`` of folders the index misses are read, and a stale or
    missing index is rewritten (see :mod:`pijepa_trl.data.store_index`).
    ``index_stats`` says what the opening found.

    Example:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()
        >>> ep = Episode("ep0", np.zeros((5, 8, 8, 3), np.uint8), np.zeros((5, 3)), ["go forward"])
        >>> _ = write_episode(root, ep)
        >>> store = EpisodeStore(root)
        >>> len(store), store.info(0)["instructions"], store.frames(0, 1, 3).shape
        (1, ['go forward'], (2, 8, 8, 3))
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        meta_path = self.root / "store.json"
        if not meta_path.exists():
            hint = format_hint(self.root, "store")
            raise FileNotFoundError(f"{self.root}: not an episode store (no store.json){hint}")
        found = read_json_file(meta_path).get("format")
        if found != STORE_FORMAT:
            raise ValueError(
                f"{self.root}: expected store format {STORE_FORMAT!r}, found {found!r}"
            )
        # Complete episodes only, sorted by folder name; see store_index.open_index.
        self._names, self._infos, stats = open_index(self.root)
        #: What opening found in the index (:class:`~pijepa_trl.data.store_index.IndexStats`).
        self.index_stats: IndexStats = stats
        self._by_id = {eid: i for i, eid in enumerate(self._infos.episode_ids)}
        # A few recently used memmaps stay open (each holds a file descriptor).
        self._open: OrderedDict[tuple[int, str], np.ndarray] = OrderedDict()
        self._all_poses: np.ndarray | None = None
        self._computed: dict[int, str] = {}  # fingerprints of episodes written without one
        self._lengths = self._infos.lengths
        self._offsets = np.concatenate(([0], np.cumsum(self._lengths))).astype(np.int64)

    def __len__(self) -> int:
        return len(self._names)

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self)):
            yield self[i]

    def info(self, index: int) -> dict:
        """The JSON part of episode ``index`` (id, length, instructions, split, metadata)."""
        return self._infos[index]

    @property
    def infos(self) -> Sequence[dict]:
        """The JSON part of every episode, in store order (each parsed when first read)."""
        return self._infos

    def episode_ids(self) -> list[str]:
        """Every episode's id, in store order (without parsing every info)."""
        return list(self._infos.episode_ids)

    def index_of(self, episode_id: str) -> int:
        """Store index of the episode with id ``episode_id``."""
        try:
            return self._by_id[episode_id]
        except KeyError:
            raise KeyError(f"{self.root}: no episode with id {episode_id!r}") from None

    def indices(self, split: str | None = None) -> list[int]:
        """Indices of the episodes of ``split`` (all when None)."""
        if split is not None and split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS} or None, found {split!r}")
        splits = self._infos.splits
        return [i for i, s in enumerate(splits) if split is None or s == split]

    def lengths(self) -> np.ndarray:
        """(E,) number of steps of every episode."""
        return self._lengths.copy()

    def offsets(self) -> np.ndarray:
        """(E+1,) start of every episode in the concatenation of all steps (``offsets[-1]`` = total)."""
        return self._offsets.copy()

    def all_poses(self) -> np.ndarray:
        """(N, 3) float64 poses of every step of every episode, concatenated in store order.

        Read once and kept in memory (24 bytes a step, thousands of times less than
        the frames), so that window poses are gathered without opening files.
        Slice episode ``i`` with ``offsets()[i]:offsets()[i+1]``.
        """
        if self._all_poses is None:
            parts = [np.asarray(self.pose(i), dtype=np.float64) for i in range(len(self))]
            self._all_poses = np.concatenate(parts) if parts else np.zeros((0, 3))
        return self._all_poses

    def episode_folder(self, index: int) -> Path:
        """The folder of episode ``index`` (``ROOT/episodes/<safe id>``)."""
        return self.root / "episodes" / self._names[index]

    def close(self) -> None:
        """Drop the memory maps this store holds open (before its files are removed)."""
        self._open.clear()
        self._all_poses = None

    def _damaged(self, index: int, name: str, problem: str) -> DamagedEpisodeError:
        folder = self.episode_folder(index)
        error = DamagedEpisodeError(
            f"{self.root}: {name}.npy of episode {self._infos[index]['episode_id']!r} "
            f"{problem}; delete {folder} and run the import or the generation again: "
            "it writes the episodes that are missing"
        )
        error.problem = f"{name}.npy {problem}"  # without the store and the repair
        return error

    def _array(self, index: int, name: str) -> np.ndarray:
        key = (index, name)
        arr = self._open.get(key)
        if arr is None:
            folder = self.episode_folder(index)
            try:
                arr = np.load(folder / f"{name}.npy", mmap_mode="r")
            except (ValueError, OSError, EOFError) as e:  # written atomically: damaged outside
                raise self._damaged(
                    index, name, f"is damaged or missing ({type(e).__name__}: {e})"
                ) from None
            if name == "pose":
                self._check_pose(index, arr)
            self._open[key] = arr
            if len(self._open) > _OPEN_MEMMAPS:
                self._open.popitem(last=False)
        else:
            self._open.move_to_end(key)
        return arr

    def _check_pose(self, index: int, pose: np.ndarray) -> None:
        """Episodes are validated when written, so a pose array that breaks the format
        was changed from outside: say which episode and step before it reaches a loss."""
        length = int(self._lengths[index])
        if pose.shape != (length, 3):
            raise self._damaged(
                index, "pose", f"has shape {pose.shape}, expected ({length}, 3) as (x, y, yaw)"
            )
        bad = ~np.isfinite(pose).all(axis=1)
        if bad.any():
            steps = np.flatnonzero(bad)
            raise self._damaged(
                index,
                "pose",
                f"holds NaN/inf at {steps.size} step(s), the first {steps[:5].tolist()}",
            )

    def fingerprint(self, index: int) -> str:
        """The content fingerprint of episode ``index`` (:func:`content_fingerprint`).

        Read from its ``episode.json``; an episode written before fingerprints
        existed gets it computed from its arrays once (and kept in memory).
        """
        info = self._infos[index]
        found = info.get("fingerprint")
        if found is None:
            found = self._computed.get(index)
            if found is None:
                found = content_fingerprint(
                    self.pixels(index), self.pose(index), self.placeholder(index)
                )
                self._computed[index] = found
        return found

    def fingerprints(self) -> list[str]:
        """Every episode's content fingerprint, in store order."""
        return [self.fingerprint(i) for i in range(len(self))]

    def pixels(self, index: int) -> np.ndarray:
        """(T, H, W, 3) uint8, memory-mapped."""
        return self._array(index, "pixels")

    def pose(self, index: int) -> np.ndarray:
        """(T, 3) float64, memory-mapped."""
        return self._array(index, "pose")

    def placeholder(self, index: int) -> np.ndarray:
        """(T,) bool, memory-mapped."""
        return self._array(index, "placeholder")

    def frames(self, index: int, start: int, stop: int) -> np.ndarray:
        """Frames ``start:stop`` of episode ``index`` as an in-memory (stop-start, H, W, 3) array."""
        length = int(self._lengths[index])
        if not 0 <= start < stop <= length:
            raise IndexError(
                f"episode {self._infos.episode_ids[index]!r}: window [{start}, {stop}) "
                f"outside its {length} steps"
            )
        return np.array(self.pixels(index)[start:stop])

    def __getitem__(self, index: int) -> Episode:
        info = self._infos[index]
        return Episode(
            episode_id=info["episode_id"],
            pixels=self.pixels(index),
            pose=self.pose(index),
            instructions=list(info["instructions"]),
            split=info["split"],
            source=info.get("source", ""),
            placeholder=self.placeholder(index),
            metadata=dict(info.get("metadata", {})),
        )
