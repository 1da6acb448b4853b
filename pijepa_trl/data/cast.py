"""CAST (counterfactual augmented navigation data) -> episodes.

CAST is released as RLDS datasets written by TFDS: ``cast_filtered_dataset``,
``cast_counterfactual_dataset`` and atomic-behaviour datasets (``atomic_*``),
each ``<name>/<version>/`` with TFRecord shards. Per step they hold
``observation/image`` (PNG), ``observation/state`` ``(x, y, yaw)``, and
``language_instruction``: 10 slots padded with ``''``; per episode
``episode_metadata/{episode_id, file_path, normalization_factor}``.

Conversion (:func:`cast_episode`):

* pixels <- ``steps/observation/image`` (optionally resized, :mod:`pijepa_trl.data.resize`);
* pose <- ``steps/observation/state`` (metres, radians);
* instructions <- the non-empty slots of ``language_instruction``, unique, in
  order of first appearance over the steps (one is drawn per training sample,
  :func:`pijepa_trl.data.windows.sample_instructions`);
* placeholder <- frames whose every pixel is >= ``white_threshold`` (the
  all-white tails of counterfactual episodes): never used where an image is
  needed (:class:`~pijepa_trl.data.windows.WindowSampler`);
* metadata <- ``normalization_factor`` (GNM's metric waypoint spacing, also
  stored as ``metres_per_step``), ``file_path``, the RLDS episode id, dataset
  name and split.

Example:
    >>> report = import_cast("CAST/", "store/", datasets=["cast_filtered_dataset"])  # doctest: +SKIP
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pijepa_trl.data.episodes import SPLITS, Episode, safe_episode_id
from pijepa_trl.data.importer import (
    OVERWRITE_REMEDY,
    DamagedSourceEpisodes,
    ImportReport,
    SkippedEpisode,
    check_earlier_imports,
    check_image_size,
    import_episodes,
)
from pijepa_trl.data.resize import DEFAULT_RESIZE, check_resize_policy, resize_frames
from pijepa_trl.data.rlds import RLDSDataset, resolve_dataset_dir

#: The two main CAST datasets; atomic ones are found by their ``atomic_`` prefix.
CAST_MAIN_DATASETS = ("cast_filtered_dataset", "cast_counterfactual_dataset")
#: How RLDS split names map onto store splits.
DEFAULT_SPLIT_MAP = {"train": "train", "val": "val", "validation": "val", "test": "test"}


@dataclass
class CastConfig:
    """How CAST episodes are converted."""

    image_size: tuple[int, int] | int | None = None
    """(H, W) (or one int, square) to bring frames to with ``resize``; None keeps the stored size."""
    resize: str = DEFAULT_RESIZE
    """Resize policy: ``"crop"`` (centre crop to the aspect ratio, then resize) or ``"squash"``."""
    white_threshold: int = 250
    """A frame whose every pixel is >= this is a placeholder (all-white)."""
    image_key: str = "observation/image"
    """Step feature holding the frames."""
    state_key: str = "observation/state"
    """Step feature holding (x, y, yaw)."""
    instruction_key: str = "language_instruction"
    """Step feature holding the padded instruction slots."""
    skip_damaged: bool = False
    """An episode whose record reads but breaks the format (NaN/inf states, frames that are
    not RGB, missing features) is left out and listed, with why, in ``import.json``
    (``damaged``) instead of stopping the import. A shard whose records fail their
    checksums still stops it: its framing cannot be trusted past the damage."""

    def __post_init__(self) -> None:
        self.image_size = check_image_size(self.image_size)
        check_resize_policy(self.resize)
        if not 0 <= int(self.white_threshold) <= 255:
            raise ValueError(f"white_threshold: expected 0..255, found {self.white_threshold!r}")


def _get(td, path: str):
    return td.get(tuple(path.split("/")))


def placeholder_frames(pixels: np.ndarray, threshold: int = 250) -> np.ndarray:
    """(T,) bool: frames whose every pixel is >= ``threshold`` (all white).

    Example:
        >>> px = np.full((3, 2, 2, 3), 255, np.uint8); px[1, 0, 0, 0] = 10
        >>> placeholder_frames(px).tolist()
        [True, False, True]
    """
    flat = pixels.reshape(len(pixels), -1)  # (T, H*W*C)
    return flat.min(axis=1) >= threshold if flat.shape[1] else np.zeros(len(pixels), bool)


def instructions_from_slots(rows: Sequence[Sequence[str]]) -> list[str]:
    """Unique non-empty instructions over steps, in order of first appearance.

    Example:
        >>> instructions_from_slots([["go", "", ""], ["go", "turn left", ""]])
        ['go', 'turn left']
    """
    seen: dict[str, None] = {}
    for row in rows:
        for s in [row] if isinstance(row, str) else row:
            s = s.decode("utf-8", "replace") if isinstance(s, bytes) else s
            s = s.strip()
            if s:
                seen.setdefault(s, None)
    return list(seen)


def cast_episode(
    td, *, dataset: str, split: str, config: CastConfig | None = None, index: int | None = None
) -> Episode:
    """Convert one CAST RLDS episode TensorDict (from :func:`~pijepa_trl.data.rlds.read_episodes`)."""
    config = config or CastConfig()
    steps = td.get("steps")
    meta = td.get("episode_metadata", None)
    raw_id = None
    if meta is not None and meta.get("episode_id", None) is not None:
        raw_id = meta["episode_id"]
    if not raw_id:
        if index is None:
            raise ValueError(
                f"{dataset}: episode without episode_metadata/episode_id and no index given"
            )
        raw_id = f"{split}_{index:07d}"
    pixels = _get(steps, config.image_key)
    state = _get(steps, config.state_key)
    if pixels is None or state is None:
        raise ValueError(
            f"{dataset} episode {raw_id!r}: expected step features {config.image_key!r} and "
            f"{config.state_key!r}, found {sorted(steps.keys(True, True))}"
        )
    pixels = pixels.numpy()
    if pixels.ndim != 4 or pixels.shape[-1] != 3:
        raise ValueError(
            f"{dataset} episode {raw_id!r}: expected RGB frames (T, H, W, 3), found {pixels.shape}"
        )
    placeholder = placeholder_frames(pixels, config.white_threshold)
    pixels = resize_frames(pixels, config.image_size, config.resize)
    instr = []
    if steps.get(config.instruction_key, None) is not None:
        instr = instructions_from_slots(steps[config.instruction_key])
    metadata = {"dataset": dataset, "rlds_split": split, "rlds_episode_id": raw_id}
    if meta is not None:
        for key in list(meta.keys()):
            value = meta[key]
            if hasattr(value, "tolist"):
                value = value.tolist()
            if key != "episode_id":
                metadata[key] = value
    if "normalization_factor" in metadata:
        metadata["metres_per_step"] = metadata["normalization_factor"]
    store_split = DEFAULT_SPLIT_MAP.get(split)
    if store_split not in SPLITS:
        raise ValueError(
            f"{dataset}: split {split!r} has no store split; expected one of {sorted(DEFAULT_SPLIT_MAP)}"
        )
    return Episode(
        episode_id=f"{dataset}/{raw_id}",
        pixels=np.ascontiguousarray(pixels),
        pose=state.numpy().astype(np.float64),
        instructions=instr,
        split=store_split,
        source=dataset,
        placeholder=placeholder,
        metadata=metadata,
    )


def find_cast_datasets(root: str | os.PathLike, names: Sequence[str] | None = None) -> list[Path]:
    """TFDS dataset folders under ``root`` (``root`` itself, or ``root/<name>[/<version>]``).

    In a folder of datasets (a CAST mixture) a subfolder that holds TFRecord
    shards or a ``features.json`` but no ``dataset_info.json`` (an interrupted
    download, a misplaced copy) is an error naming it, never silently left out.
    Folders with neither (TFDS's ``downloads/``, hidden folders) are not datasets
    and are ignored. With ``names``, only those are looked for.

    Args:
        root: one dataset folder, or a folder of datasets.
        names: keep only these dataset names (e.g. ``["cast_filtered_dataset"]``).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder")
    try:
        return _select([resolve_dataset_dir(root)], root, names)
    except FileNotFoundError:
        pass
    subs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if names is not None:  # only the named ones must be datasets
        subs = [p for p in subs if p.name in set(names)] or subs
    candidates, broken = [], []
    for sub in subs:
        try:
            candidates.append(resolve_dataset_dir(sub))
        except FileNotFoundError:
            if _looks_like_dataset(sub):
                broken.append(sub)  # shards or features.json, but no dataset_info.json
            # else: not a dataset at all (TFDS's downloads/, notes...): not ours to read
    if not candidates and not broken:
        raise FileNotFoundError(
            f"{root}: no TFDS dataset (dataset_info.json) in it or its subfolders"
        )
    if broken and (names is None or any(p.name in set(names) for p in broken)):
        raise FileNotFoundError(
            f"{root}: {len(broken)} dataset folder(s) without dataset_info.json "
            f"(in it or a version subfolder): {[str(p) for p in broken[:5]]}; a mixture "
            "needs every dataset complete: finish the download, remove the folder, or pick "
            "datasets with --datasets"
        )
    return _select(candidates, root, names)


def _looks_like_dataset(folder: Path) -> bool:
    """Whether ``folder`` (or a version subfolder) holds TFRecord shards or a features.json."""
    for d in (folder, *(p for p in folder.iterdir() if p.is_dir())):
        if (d / "features.json").exists() or any(d.glob("*.tfrecord*")):
            return True
    return False


def _select(candidates: list[Path], root: Path, names: Sequence[str] | None) -> list[Path]:
    if names is None:
        return candidates
    by_name = {RLDSDataset(p).name: p for p in candidates}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise FileNotFoundError(f"{root}: datasets {missing} not found; found {sorted(by_name)}")
    return [by_name[n] for n in names]


def iter_cast_episodes(
    root: str | os.PathLike,
    *,
    datasets: Sequence[str] | None = None,
    splits: Sequence[str] | None = None,
    config: CastConfig | None = None,
    verify: bool = True,
    exists: Callable[[str], bool] | None = None,
    damaged: DamagedSourceEpisodes | None = None,
) -> Iterator[Episode | SkippedEpisode]:
    """Stream CAST episodes of every dataset and split under ``root``, one at a time.

    ``exists(episode_id)`` (optional) tells which episodes are already stored:
    those are not decoded, a :class:`~pijepa_trl.data.importer.SkippedEpisode` is
    yielded instead (fast resume). An episode that breaks the format is a ``ValueError``,
    or goes to ``damaged`` (:class:`~pijepa_trl.data.importer.DamagedSourceEpisodes`) when given.
    """
    for folder in find_cast_datasets(root, datasets):
        ds = RLDSDataset(folder)
        for split in ds.splits:
            if splits is not None and split not in splits:
                continue
            for k, (path, offset, flat) in enumerate(ds.examples(split, verify=verify)):
                if exists is not None:
                    ids = flat.get("episode_metadata/episode_id")
                    raw = (
                        bytes(ids.value[0]).decode("utf-8", "replace") if ids and len(ids) else None
                    )
                    episode_id = f"{ds.name}/{raw if raw else f'{split}_{k:07d}'}"
                    if exists(episode_id):
                        yield SkippedEpisode(episode_id)
                        continue
                td = ds.decode(flat, path=path, offset=offset)
                del flat
                if td.get("steps").batch_size[0] == 0:
                    warnings.warn(
                        f"{path}: record at byte offset {offset}: episode without steps, skipped",
                        stacklevel=2,
                    )
                    continue
                try:
                    episode = cast_episode(td, dataset=ds.name, split=split, config=config, index=k)
                except ValueError as e:
                    if damaged is None:
                        raise
                    damaged.handle(f"{path}@{offset}", ValueError(f"{path}@{offset}: {e}"))
                    continue
                finally:
                    del td
                yield episode
                del episode  # release before the next episode is read


def count_cast_episodes(
    root: str | os.PathLike,
    *,
    datasets: Sequence[str] | None = None,
    splits: Sequence[str] | None = None,
) -> int:
    """Episodes :func:`iter_cast_episodes` will yield, from ``dataset_info.json`` (for progress bars)."""
    total = 0
    for folder in find_cast_datasets(root, datasets):
        ds = RLDSDataset(folder)
        total += sum(ds.num_episodes(s) for s in ds.splits if splits is None or s in splits)
    return total


#: What an import records that changes what its episodes hold (a resumed import of the
#: same source must ask the same: :func:`check_cast_resume`).
_CONTENT_KEYS = ("image_size", "resize", "white_threshold")


def cast_import_record(
    root: str | os.PathLike, datasets: Sequence[str] | None, config: CastConfig
) -> dict:
    """What ``import.json`` records of a CAST import (its counts are added when it ends)."""
    return {
        "format": "cast",
        "source": str(Path(root).resolve()),
        "datasets": [RLDSDataset(p).name for p in find_cast_datasets(root, datasets)],
        "image_size": config.image_size,
        "resize": config.resize,
        "white_threshold": config.white_threshold,
    }


def check_cast_resume(
    root: str | os.PathLike,
    out: str | os.PathLike,
    *,
    datasets: Sequence[str] | None,
    config: CastConfig,
    remedy: str = OVERWRITE_REMEDY,
) -> None:
    """``ValueError`` when ``out`` holds an import of ``root`` whose image size, resize or
    white threshold differ from ``config``'s (stored episodes are skipped undecoded, so a
    resume would keep their frames): :func:`~pijepa_trl.data.importer.check_earlier_imports`."""
    record = cast_import_record(root, datasets, config)
    check_earlier_imports(out, record, _CONTENT_KEYS, remedy=remedy)


def check_cast_splits(
    root: str | os.PathLike, datasets: Sequence[str] | None, splits: Sequence[str] | None
) -> None:
    """``ValueError`` unless every split asked is in one of the datasets (their
    ``dataset_info.json``; no episode is read)."""
    if splits is None:
        return
    found = {s for p in find_cast_datasets(root, datasets) for s in RLDSDataset(p).splits}
    unknown = sorted(set(splits) - found)
    if unknown:
        raise ValueError(
            f"{root}: splits {unknown} are in no dataset; the datasets have {sorted(found)}"
        )


def import_cast(
    root: str | os.PathLike,
    out: str | os.PathLike,
    *,
    datasets: Sequence[str] | None = None,
    splits: Sequence[str] | None = None,
    config: CastConfig | None = None,
    overwrite: bool = False,
    memory_budget_bytes: int | None = None,
    progress: bool = True,
) -> ImportReport:
    """Import CAST datasets under ``root`` into the episode store ``out``, streaming.

    Raises:
        ValueError: a requested split that no dataset has, no episode found, or an
            episode that breaks the format; ``TFRecordError``: a damaged or short shard.
    """
    config = config or CastConfig()
    out = Path(out)
    check_cast_splits(root, datasets, splits)
    if not overwrite:
        check_cast_resume(root, out, datasets=datasets, config=config)

    def exists(episode_id: str) -> bool:
        return (out / "episodes" / safe_episode_id(episode_id) / "episode.json").exists()

    damaged = DamagedSourceEpisodes("cast", "episode", "episodes", skip=config.skip_damaged)
    try:
        return import_episodes(
            iter_cast_episodes(
                root,
                datasets=datasets,
                splits=splits,
                config=config,
                exists=None if overwrite else exists,
                damaged=damaged,
            ),
            out,
            total=count_cast_episodes(root, datasets=datasets, splits=splits),
            overwrite=overwrite,
            memory_budget_bytes=memory_budget_bytes,
            progress=progress,
            desc="import cast",
            store_meta={
                **cast_import_record(root, datasets, config),
                "damaged": damaged.entries,  # filled while importing
            },
        )
    finally:  # said even when nothing was left to import
        damaged.warn()
