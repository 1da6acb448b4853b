"""The feature cache: every frame of an episode store encoded once, memory-mapped.

Layout of a cache ``OUT`` built from a store ``DATA``::

    OUT/cache.json                       format, encoder spec, tokens_shape, dtype,
                                         episode_ids (the store's order), source store,
                                         probe (the encoder's fingerprint, see encoder_probe)
    OUT/episodes/<episode_id>/
        latent.npy       (T, n, d) float16 or float32 tokens of every frame
        placeholder.npy  (T,) bool, copied from the store
        fingerprint.txt  the store episode's content fingerprint when it was encoded

Content fingerprints (:func:`pijepa_trl.data.episodes.content_fingerprint`)
tie every cached episode to the frames it was encoded from: a store
regenerated (another seed) or re-imported with other frames under the same
episode ids is detected. :func:`encode_store` re-encodes the changed episodes
(or refuses, ``on_change="refuse"``); :class:`FeatureCache` opened with
``store=`` refuses a cache whose episodes were encoded from other content.

Placeholder frames (no image) are **not** encoded: their tokens are stored as
zeros and ``placeholder(i)`` says which they are; consumers must not use them
as images (the window samplers already skip them).

Frames are encoded in batches of ``batch_size`` that may span episodes; every
episode folder is written under a temporary name and renamed into place as
soon as it is complete, so an interrupted run leaves no episode that loads; running
:func:`encode_store` again skips the episodes already done (resume). Under
``torchrun`` each rank encodes the episodes ``i`` with ``i % world_size == rank``
into the same ``OUT``: shards are disjoint, so ranks never write the same file.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from pijepa_trl.data.episodes import EpisodeStore, read_json_file, safe_episode_id
from pijepa_trl.io import atomic_write_json
from pijepa_trl.progress import progress_bar

CACHE_FORMAT = "pijepa_trl.features/1"
_DTYPES = {"float16": np.float16, "float32": np.float32}
#: Storage dtypes of a feature cache.
CACHE_DTYPES = tuple(_DTYPES)
#: :func:`encode_store`'s defaults (also ``pijepa encode``'s): frames per call, storage dtype.
#: 256 frames per call (the encoder runs them in chunks of its own ``chunk_size``, 64 by
#: default, so the same chunks as with 64 per call and the same latents, bit for bit): a
#: call's fixed cost (gathering the frames, writing each episode's rows) is paid a quarter
#: as often. Seed 0's 2048 NavWorld episodes encode in 11.3-12.8 s instead of 15.8-16.5.
DEFAULT_BATCH_SIZE = 256
DEFAULT_DTYPE = "float16"


class FeatureCache:
    """Read access to a feature cache, aligned with the episode store it came from.

    ``cache.latent(i)`` is the ``(T, n, d)`` memmap of the store's episode ``i``
    (same index, same id: ``cache.episode_ids[i] == store.info(i)["episode_id"]``).

    Example:
        >>> import tempfile
        >>> from pijepa_trl.data.episodes import Episode, write_episode
        >>> from pijepa_trl.encoders import load_encoder
        >>> data, out = tempfile.mkdtemp(), tempfile.mkdtemp()
        >>> ep = Episode("ep0", np.zeros((3, 64, 64, 3), np.uint8), np.zeros((3, 3)), ["stop"])
        >>> _ = write_episode(data, ep)
        >>> cache = encode_store(data, load_encoder("navworld"), out, progress=False)
        >>> len(cache), cache.latent(0).shape, cache.latent(0).dtype, cache.tokens_shape
        (1, (3, 16, 64), dtype('float16'), (16, 64))
    """

    def __init__(self, root: str | os.PathLike, *, store: EpisodeStore | None = None):
        self.root = Path(root)
        meta_path = self.root / "cache.json"
        if not meta_path.exists():
            raise FileNotFoundError(
                f"{self.root}: not a feature cache (no cache.json); build one with `pijepa encode`"
            )
        meta = read_json_file(meta_path)
        if meta.get("format") != CACHE_FORMAT:
            raise ValueError(
                f"{self.root}: expected cache format {CACHE_FORMAT!r}, found {meta.get('format')!r}"
            )
        self.meta = meta
        self.episode_ids: list[str] = list(meta["episode_ids"])
        self._by_id = {eid: i for i, eid in enumerate(self.episode_ids)}
        if store is not None:
            self.check_aligned(store)

    def __len__(self) -> int:
        return len(self.episode_ids)

    @property
    def tokens_shape(self) -> tuple[int, int]:
        """(n, d) tokens per frame."""
        n, d = self.meta["tokens_shape"]
        return int(n), int(d)

    @property
    def dtype(self) -> np.dtype:
        """Storage dtype (float16 or float32)."""
        return np.dtype(self.meta["dtype"])

    @property
    def encoder(self) -> dict:
        """How the latents were made: ``{"name", "weights", "options"}``."""
        return dict(self.meta["encoder"])

    def _folder(self, index: int) -> Path:
        return self.root / "episodes" / safe_episode_id(self.episode_ids[index])

    def index_of(self, episode_id: str) -> int:
        """Index of the episode with id ``episode_id``."""
        try:
            return self._by_id[episode_id]
        except KeyError:
            raise KeyError(f"{self.root}: no episode with id {episode_id!r}") from None

    def is_encoded(self, index: int) -> bool:
        """Whether episode ``index`` has been written (complete)."""
        return (self._folder(index) / "latent.npy").exists()

    def missing(self) -> list[int]:
        """Indices of the episodes not encoded yet (empty once complete)."""
        return [i for i in range(len(self)) if not self.is_encoded(i)]

    @property
    def complete(self) -> bool:
        """True when every episode is encoded."""
        return not self.missing()

    def latent(self, index: int) -> np.ndarray:
        """(T, n, d) tokens of episode ``index``, memory-mapped read-only.

        Rows of placeholder frames are zeros (see :meth:`placeholder`).
        """
        if not 0 <= index < len(self):
            raise IndexError(f"{self.root}: episode index {index} outside [0, {len(self)})")
        path = self._folder(index) / "latent.npy"
        if not path.exists():
            raise FileNotFoundError(
                f"{self.root}: episode {self.episode_ids[index]!r} is not encoded yet; "
                "run `pijepa encode` again with the same arguments to finish the cache"
            )
        return self._load(index, "latent.npy")

    def placeholder(self, index: int) -> np.ndarray:
        """(T,) bool: True for frames without an image (their latents are zeros)."""
        self.latent(index)  # same checks and message
        return self._load(index, "placeholder.npy")

    def readable(self, index: int, store: EpisodeStore) -> bool:
        """Whether episode ``index``'s files have the size of one row per step of ``store``'s
        episode: a ``.npy`` header (a multiple of 64 bytes) and the data. Sizes only (two
        ``stat`` calls, where opening the arrays cost about 1 s per 2048 episodes on every
        cached run); a damaged header of the right size is still named when read."""
        length = int(store.info(index)["length"])
        rows = length * int(np.prod(self.tokens_shape)) * self.dtype.itemsize
        folder = self._folder(index)
        for name, data in (("latent.npy", rows), ("placeholder.npy", length)):  # bool: 1 byte
            try:
                header = (folder / name).stat().st_size - data
            except OSError:
                return False
            if not (0 < header <= 65536 and header % 64 == 0):
                return False
        return True

    def _load(self, index: int, name: str) -> np.ndarray:
        """One of episode ``index``'s arrays, memory-mapped; a damaged file is named.

        The cache writes each episode under a temporary name and renames it into place,
        so a file is only ever damaged from outside (a disk error, a copy cut short).
        """
        folder = self._folder(index)
        try:
            return np.load(folder / name, mmap_mode="r")
        except (ValueError, OSError, EOFError) as e:  # EOFError: an empty file
            raise ValueError(
                f"{self.root}: {name} of episode {self.episode_ids[index]!r} is damaged "
                f"({type(e).__name__}: {e}); delete {folder} and run `pijepa encode` again with "
                "the same arguments to encode that episode again"
            ) from None

    def latents(self, index: int, start: int, stop: int) -> np.ndarray:
        """Tokens of frames ``start:stop`` of episode ``index`` as an in-memory float32 array."""
        lat = self.latent(index)
        if not 0 <= start < stop <= len(lat):
            raise IndexError(
                f"episode {self.episode_ids[index]!r}: window [{start}, {stop}) outside its {len(lat)} steps"
            )
        return np.asarray(lat[start:stop], dtype=np.float32)

    def fingerprint(self, index: int) -> str | None:
        """Content fingerprint of the store episode ``index`` was encoded from (None: unknown)."""
        path = self._folder(index) / "fingerprint.txt"
        return path.read_text().strip() if path.exists() else None

    def stale(self, store: EpisodeStore) -> list[int]:
        """Indices of encoded episodes whose store content changed since they were encoded.

        Episodes the store records no fingerprint for (stores written before
        fingerprints existed), or encoded without one, are not checked.
        """
        recorded = self.meta.get("fingerprints")
        out = []
        for i in range(len(self)):
            now = store.info(i).get("fingerprint")
            if now is None or not self.is_encoded(i):
                continue
            if recorded is not None and recorded[i] == now:
                continue  # fast path: cache.json agrees
            then = self.fingerprint(i)  # the episode's own record is authoritative
            if then is not None and then != now:
                out.append(i)
        return out

    def misalignment(self, store: EpisodeStore) -> str | None:
        """How the cache differs from ``store`` (None: the same episodes, in order, each one
        encoded from its current content). Episodes not yet encoded do not count."""
        ids = store.episode_ids()
        if ids != self.episode_ids:
            extra = sorted(set(ids) - set(self.episode_ids))[:5]
            gone = sorted(set(self.episode_ids) - set(ids))[:5]
            return (
                f"{len(self.episode_ids)} cached vs {len(ids)} stored episodes (only in store: "
                f"{extra}, only in cache: {gone}, or another order)"
            )
        stale = self.stale(store)
        if stale:
            return (
                f"{len(stale)} episode(s) with the same ids were encoded from other content (e.g. "
                f"{[self.episode_ids[i] for i in stale[:3]]}): another store, or this one "
                "regenerated or re-imported"
            )
        return None

    def check_aligned(self, store: EpisodeStore) -> None:
        """Raise ``ValueError`` unless the cache holds exactly ``store``'s episodes, in order,
        encoded from their current content (same fingerprints)."""
        problem = self.misalignment(store)
        if problem is None:
            return
        fix = (
            "re-encode the store"
            if store.episode_ids() != self.episode_ids
            else "run `pijepa encode` again on it (changed episodes are re-encoded)"
        )
        raise ValueError(
            f"feature cache {self.root} is not aligned with store {store.root}: {problem}; {fix}"
        )


def distributed_rank_world() -> tuple[int, int]:
    """(rank, world_size) from ``torch.distributed`` if initialised, else torchrun's env, else (0, 1)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def encode_store(
    store: EpisodeStore | str | os.PathLike,
    encoder,
    out: str | os.PathLike,
    *,
    batch_size: int = DEFAULT_BATCH_SIZE,
    dtype: str = DEFAULT_DTYPE,
    rank: int | None = None,
    world_size: int | None = None,
    progress: bool = True,
    on_change: str = "reencode",
) -> FeatureCache:
    """Encode every (non-placeholder) frame of ``store`` once into a feature cache at ``out``.

    Resumable: episodes already in ``out`` are skipped, so re-running after an
    interruption finishes the job. Sharded: with ``world_size`` > 1 (read from
    ``torch.distributed`` / torchrun's ``RANK`` and ``WORLD_SIZE`` when not
    given) this process only encodes episodes ``i % world_size == rank``; when
    ``torch.distributed`` is initialised all ranks meet at a barrier at the end.

    Args:
        store: the episode store (or its folder).
        encoder: a :class:`~pijepa_trl.encoders.frozen.FrozenEncoder` (anything with
            ``encode(uint8 (B, H, W, 3)) -> (B, n, d)``, ``tokens_shape()`` and ``spec``).
        out: the cache folder (created if needed).
        batch_size: frames per encoder call.
        dtype: storage dtype, ``"float16"`` (default, half the disk) or ``"float32"``.
        rank, world_size: this process's shard (default: from the environment).
        progress: show progress in frames (a tqdm bar on a terminal, lines in a log).
        on_change: what to do with cached episodes whose store content changed (same
            id, other fingerprint: a regenerated store): ``"reencode"`` them, or
            ``"refuse"`` (``ValueError``).

    Returns:
        The :class:`FeatureCache` at ``out`` (complete once every rank is done).

    Raises:
        ValueError: ``out`` holds a cache made with another encoder, dtype or store
            (or, with ``on_change="refuse"``, from other content of the same episodes).
    """
    if not isinstance(store, EpisodeStore):
        store = EpisodeStore(store)
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, found {dtype!r}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, found {batch_size}")
    if on_change not in ("reencode", "refuse"):
        raise ValueError(f"on_change: expected 'reencode' or 'refuse', found {on_change!r}")
    env_rank, env_world = distributed_rank_world()
    rank = env_rank if rank is None else rank
    world_size = env_world if world_size is None else world_size
    if not 0 <= rank < world_size:
        raise ValueError(f"rank must be in [0, world_size={world_size}), found {rank}")

    _check_resize_policy(store, encoder)
    out = Path(out)
    spec = encoder.spec.to_json() if hasattr(encoder.spec, "to_json") else dict(encoder.spec)
    meta = {
        "format": CACHE_FORMAT,
        "encoder": spec,
        "tokens_shape": list(encoder.tokens_shape()),
        "dtype": dtype,
        "episode_ids": store.episode_ids(),
        "store": str(store.root),
        "placeholder_frames": "zeros, not encoded",
        "probe": encoder_probe(encoder),
    }
    _init_cache(out, meta)
    cache = FeatureCache(out)

    mine = [i for i in range(len(store)) if i % world_size == rank]
    fingerprints = {i: store.fingerprint(i) for i in mine}
    changed = [
        i
        for i in mine
        if cache.is_encoded(i) and cache.fingerprint(i) not in (None, fingerprints[i])
    ]
    if changed and on_change == "refuse":
        raise ValueError(
            f"{out}: {len(changed)} cached episode(s) were encoded from other content than "
            f"store {store.root} holds under the same ids (e.g. "
            f"{[cache.episode_ids[i] for i in changed[:3]]}): the store was regenerated. "
            "Re-encode (on_change='reencode'), or use another cache folder"
        )
    for i in changed:  # a regenerated store: these latents belong to other frames
        shutil.rmtree(cache._folder(i))
    damaged = [i for i in mine if cache.is_encoded(i) and not cache.readable(i, store)]
    for i in damaged:  # damaged from outside (a disk error, a copy cut short): encoded again
        shutil.rmtree(cache._folder(i))
    if damaged and progress:
        print(
            f"[encode] {out}: {len(damaged)} episode(s) have damaged files (e.g. "
            f"{cache.episode_ids[damaged[0]]!r}): encoding them again",
            file=sys.stderr,
            flush=True,
        )
    if changed and progress:
        print(
            f"[encode] {out}: {len(changed)} episode(s) changed in the store since they were "
            "encoded (other content, same ids): re-encoding them",
            file=sys.stderr,
            flush=True,
        )
    todo = [i for i in mine if not cache.is_encoded(i)]
    total = int(sum(store.info(i)["length"] for i in todo))
    bar = progress_bar(
        total=total,
        unit="frame",
        desc=f"encode {spec['name']}" + (f" [rank {rank}/{world_size}]" if world_size > 1 else ""),
        disable=not progress,
        position=rank if world_size > 1 else None,
    )
    _remove_stale_writes(out / "episodes", {cache._folder(i).name for i in mine})
    writers: dict[int, _EpisodeWriter] = {}
    try:
        _encode_batched(
            store, todo, encoder, cache, _DTYPES[dtype], batch_size, bar, writers, fingerprints
        )
    except BaseException:
        for writer in writers.values():  # interrupted: no partial episode is left to load
            writer.abort()
        raise
    finally:
        bar.close()
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.barrier()
    if rank == 0 and not FeatureCache(out).missing():
        # Every rank is done: record the fingerprints in cache.json (one read to check them).
        meta_now = read_json_file(out / "cache.json")
        done = FeatureCache(out)
        recorded = [done.fingerprint(i) or store.fingerprint(i) for i in range(len(store))]
        if meta_now.get("fingerprints") != recorded:
            meta_now["fingerprints"] = recorded
            atomic_write_json(out / "cache.json", meta_now)
    return FeatureCache(out)


def _check_resize_policy(store: EpisodeStore, encoder) -> None:
    """Refuse to encode frames with another resize policy than the store was imported with.

    Only matters when stored frames have another aspect ratio than the encoder's
    input (then crop and squash differ): import, encoding and evaluation must
    bring frames to size the same way (:mod:`pijepa_trl.data.resize`).
    """
    config = getattr(encoder, "config", None)
    policy = getattr(config, "resize_policy", None)
    log = store.root / "import.json"
    if policy is None or not log.is_file():
        return
    imported = {r.get("resize") for r in read_json_file(log).get("imports", [])} - {None}
    if not imported or imported == {policy}:
        return
    th, tw = config.image_size
    shapes = {tuple(i["image_shape"][:2]) for i in store.infos if "image_shape" in i}
    if all(h * tw == w * th for h, w in shapes):
        return  # same aspect ratio: both policies give the same frames
    raise ValueError(
        f"{store.root} was imported with resize={sorted(imported)} but the encoder resizes its "
        f"{sorted(shapes)[:3]} frames to {th}x{tw} with resize_policy={policy!r}: frames must be "
        "brought to size the same way everywhere. Load the encoder with "
        f"resize_policy={sorted(imported)[0]!r}, or import with --image-size"
    )


def _check_cache_key(out: Path, key: str, found, wanted) -> None:
    """``ValueError`` unless the cache in ``out`` has ``wanted`` as its ``key``."""
    if found == wanted:
        return
    shown = (
        f"{len(found or [])} episodes vs {len(wanted)}"
        if key == "episode_ids"
        else f"found {found!r}, expected {wanted!r}"
    )
    raise ValueError(
        f"{out}: holds a feature cache whose {key} differs from this run ({shown}); "
        "use another --out folder, or delete this one to re-encode"
    )


def check_cache_folder(
    out: str | os.PathLike, store: EpisodeStore, *, encoder: str, dtype: str
) -> None:
    """What :func:`encode_store` refuses in an existing cache, checked before an encoder is
    loaded (a command's argument check): another store's episodes, encoder name or dtype.
    The encoder's full spec and probe are compared when encoding starts."""
    meta_path = Path(out) / "cache.json"
    if not meta_path.exists():
        return
    found = read_json_file(meta_path)
    _check_cache_key(Path(out), "episode_ids", found.get("episode_ids"), store.episode_ids())
    _check_cache_key(Path(out), "encoder name", (found.get("encoder") or {}).get("name"), encoder)
    _check_cache_key(Path(out), "dtype", found.get("dtype"), dtype)


def _init_cache(out: Path, meta: dict) -> None:
    meta_path = out / "cache.json"
    if meta_path.exists():
        found = read_json_file(meta_path)
        for key in ("format", "encoder", "tokens_shape", "dtype", "episode_ids"):
            _check_cache_key(out, key, found.get(key), meta[key])
        if "probe" in found and not _same_probe(found["probe"], meta["probe"]):
            raise ValueError(
                f"{out}: holds a feature cache made by an encoder with the same name and options "
                "but other outputs (its weights or code changed: the probe frames encode differently); "
                "use another --out folder, or delete this one to re-encode"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(meta_path, meta)  # identical content from every rank: any winner is fine


def encoder_probe(encoder, values: int = 32) -> list[float]:
    """A fingerprint of an encoder: ``values`` of its tokens for two fixed random frames.

    Stored in ``cache.json``; resuming with an encoder whose probe differs (same
    name and options but other weights or code) is refused, so a cache never
    mixes latents of two encoders.
    """
    gen = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8, generator=gen)
    tokens = encoder.encode(frames).detach().float().cpu().reshape(-1)  # (2 * n * d,)
    picks = torch.linspace(0, len(tokens) - 1, values).long()
    return [round(float(v), 5) for v in tokens[picks]]


def _same_probe(a: list[float], b: list[float]) -> bool:
    # Tolerant to device/precision noise (TF32, fused kernels), not to other weights.
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = max(float(np.sqrt(np.mean(a * a))), 1e-6)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= 0.05 * scale))


def _remove_stale_writes(episodes: Path, names: set[str]) -> None:
    """Remove the temporary folders a killed run left for the episodes ``names`` (this
    rank's: only it ever writes them), in one listing of ``episodes``.

    A writer's folder is ``.tmp-{name}-{suffix}`` (``tempfile.mkdtemp``: the suffix has no
    '-'), so the name is what precedes the last '-': episode ``a`` never claims episode
    ``a-b``'s folder, as a glob ``.tmp-a-*`` would. One listing per run, not one glob
    per episode: 2048 globs over a folder of 2048 episodes took 3.1 s, the listing 1 ms.
    """
    if not episodes.is_dir():
        return
    for entry in os.scandir(episodes):
        if entry.name.startswith(".tmp-") and entry.name[5:].rpartition("-")[0] in names:
            shutil.rmtree(entry.path, ignore_errors=True)


class _EpisodeWriter:
    """Writes one episode's latents under a temporary name; :meth:`commit` renames it into place."""

    def __init__(
        self, folder: Path, placeholder: np.ndarray, tokens_shape, np_dtype, fingerprint: str
    ):
        folder.parent.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.tmp_root = Path(tempfile.mkdtemp(prefix=f".tmp-{folder.name}-", dir=folder.parent))
        self.tmp = self.tmp_root / folder.name
        self.tmp.mkdir()
        np.save(self.tmp / "placeholder.npy", placeholder)
        (self.tmp / "fingerprint.txt").write_text(fingerprint + "\n")
        self.latent = np.lib.format.open_memmap(
            self.tmp / "latent.npy",
            mode="w+",
            dtype=np_dtype,
            shape=(len(placeholder), *tokens_shape),
        )
        self.latent[placeholder] = 0
        self.remaining = int((~placeholder).sum())

    def write(self, rows: np.ndarray, tokens: np.ndarray) -> None:
        self.latent[rows] = tokens
        self.remaining -= len(rows)

    def commit(self) -> None:
        self.latent.flush()
        del self.latent
        os.replace(self.tmp, self.folder)
        shutil.rmtree(self.tmp_root, ignore_errors=True)

    def abort(self) -> None:
        shutil.rmtree(self.tmp_root, ignore_errors=True)


def _encode_batched(
    store, todo, encoder, cache, np_dtype, batch_size, bar, writers, fingerprints
) -> None:
    """Encode the real frames of episodes ``todo`` in batches that may span episodes.

    Each episode is committed (renamed into place) as soon as its last frame is written.
    """
    pending: list[tuple[int, np.ndarray]] = []  # (episode, frame rows) waiting for the encoder
    pending_frames, pending_hw = 0, None

    def flush() -> None:
        nonlocal pending_frames
        if not pending:
            return
        frames = np.concatenate([store.pixels(i)[rows] for i, rows in pending])  # (b, H, W, 3)
        tokens = encoder.encode(torch.from_numpy(frames))  # (b, n, d)
        tokens = tokens.detach().float().cpu().numpy().astype(np_dtype)
        start = 0
        for i, rows in pending:
            writers[i].write(rows, tokens[start : start + len(rows)])
            start += len(rows)
            if writers[i].remaining == 0:
                writers.pop(i).commit()
        bar.update(len(frames))
        pending.clear()
        pending_frames = 0

    for i in todo:
        placeholder = np.asarray(store.placeholder(i), dtype=bool)
        writers[i] = _EpisodeWriter(
            cache._folder(i), placeholder, cache.tokens_shape, np_dtype, fingerprints[i]
        )
        bar.update(int(placeholder.sum()))
        if writers[i].remaining == 0:
            writers.pop(i).commit()
            continue
        hw = tuple(store.pixels(i).shape[1:3])
        if pending_hw is not None and hw != pending_hw:
            flush()  # frames of another size cannot share a batch
        pending_hw = hw
        real = np.nonzero(~placeholder)[0]
        while len(real):
            take = real[: batch_size - pending_frames]
            real = real[len(take) :]
            pending.append((i, take))
            pending_frames += len(take)
            if pending_frames == batch_size:
                flush()
    flush()
    if writers:  # cannot happen: every real frame was queued once
        raise RuntimeError(f"episodes {sorted(writers)} were not completely encoded")
