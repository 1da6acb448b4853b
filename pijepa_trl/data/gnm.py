"""GNM-format navigation data (RECON, SCAND, SACSoN, GoStanford...) -> episodes.

Layout (as produced by the GNM/NoMaD data processing scripts)::

    <root>/<traj_name>/0.jpg 1.jpg ... (T-1).jpg
    <root>/<traj_name>/traj_data.pkl      {"position": (T, 2), "yaw": (T,) or (T, 1)}

and optional split files listing trajectory names, one per line::

    <splits>/train/traj_names.txt  <splits>/test/traj_names.txt  (GNM's data_splits/<dataset>/)

What the import does with a plain GNM folder (:class:`GNMConfig` fields):

* **splits**: with split files, each listed trajectory goes to its split (GNM's
  ``test`` lists to ``test_as``: set ``test_as="val"`` to validate on them);
  without split files, a deterministic, seeded, trajectory-level hold-out
  (``holdout_fraction``, 10% by default, at least one trajectory) goes to
  ``val`` and the rest to ``train`` (:func:`pijepa_trl.data.splits.holdout_split`),
  announced in one line;
* **language**: GNM data has none. Each window start is labelled from the poses
  with a CAST-style atomic instruction (forward, turn / adjust left / right,
  stop; :mod:`pijepa_trl.data.labels`, thresholds in ``labels``), unless
  ``label_instructions=False``;
* **frames**: decoded with OpenCV to RGB and, when ``image_size`` is set,
  brought to that size with the ``resize`` policy (``"crop"``: centre crop to
  the aspect ratio, then resize; ``"squash"``; :mod:`pijepa_trl.data.resize`).
  Without ``image_size`` every frame of a trajectory must share one size;
* **checks**: a trajectory whose number of images differs from its number of
  poses is an error naming both counts (``trim_to_shorter=True`` keeps the
  common prefix instead); so is one with an unreadable file or NaN poses
  (``skip_damaged=True`` leaves such trajectories out, listed in
  ``import.json``); an import that finds no trajectory is an error.

``traj_data.pkl`` is read with a restricted unpickler that only builds numpy
arrays and plain Python containers (a pickle from the internet cannot run code).

Example:
    >>> import tempfile
    >>> root = tempfile.mkdtemp()
    >>> _ = write_gnm_trajectory(root, "t0", np.zeros((3, 8, 8, 3), np.uint8), np.zeros((3, 2)), np.zeros(3))
    >>> [ep.episode_id for ep in iter_gnm_episodes(root, config=GNMConfig(dataset="demo"))]
    ['demo/t0']
"""

from __future__ import annotations

import dataclasses
import io
import os
import pickle
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pijepa_trl.data.episodes import SPLITS, Episode
from pijepa_trl.data.importer import (
    OVERWRITE_REMEDY,
    DamagedSourceEpisodes,
    ImportReport,
    check_earlier_imports,
    check_image_size,
    import_episodes,
)
from pijepa_trl.data.labels import LabelConfig, label_episode
from pijepa_trl.data.resize import DEFAULT_RESIZE, check_resize_policy, resize_frames
from pijepa_trl.data.splits import holdout_split

#: Split folder names of GNM's data_splits and the store split they map to.
GNM_SPLIT_NAMES = {"train": "train", "val": "val", "validation": "val", "test": "test"}


@dataclass
class GNMConfig:
    """How GNM trajectories are converted."""

    dataset: str = "gnm"
    """Source name written into every episode (e.g. ``"recon"``)."""
    image_size: tuple[int, int] | int | None = None
    """(H, W) (or one int, square) to bring frames to with ``resize``; None keeps them."""
    resize: str = DEFAULT_RESIZE
    """Resize policy: ``"crop"`` (centre crop to the aspect ratio, then resize) or ``"squash"``."""
    metres_per_step: float | None = None
    """GNM's metric waypoint spacing of this dataset, kept in metadata (e.g. 0.25 for RECON)."""
    default_split: str = "train"
    """Split of trajectories not listed in any split file."""
    splits: str | None = None
    """Folder of GNM split files (``<split>/traj_names.txt``, GNM's ``data_splits/<dataset>``);
    None: a seeded hold-out of ``holdout_fraction`` of the trajectories as ``val``."""
    test_as: str = "test"
    """Store split for GNM's ``test`` lists (``"val"`` when GNM's test split is your validation)."""
    min_length: int = 2
    """Trajectories with fewer frames are skipped."""
    holdout_fraction: float = 0.1
    """Without split files: fraction of the trajectories held out as ``val`` (at least one)."""
    holdout_seed: int = 0
    """Without split files: seed of the hold-out."""
    label_instructions: bool = True
    """Label atomic instructions from the poses (GNM has no language); False leaves none."""
    labels: LabelConfig = field(default_factory=LabelConfig)
    """Thresholds of the pose-based labels (:class:`~pijepa_trl.data.labels.LabelConfig`)."""
    ignore_missing_listed: bool = False
    """Allow split files to list trajectories the folder does not hold (otherwise an error:
    an incomplete download or the wrong folder)."""
    trim_to_shorter: bool = False
    """A trajectory with more images than poses (or the reverse) keeps the common prefix
    instead of being an error."""
    skip_damaged: bool = False
    """A trajectory that breaks the format (an unreadable or refused ``traj_data.pkl`` or
    frame, NaN/inf poses, images that disagree with the poses) is left out and listed,
    with why, in ``import.json`` (``damaged``) instead of stopping the import: real
    recordings hold a few."""

    def __post_init__(self) -> None:
        self.image_size = check_image_size(self.image_size)
        check_resize_policy(self.resize)
        if isinstance(self.labels, dict):
            self.labels = LabelConfig(**self.labels)
        if not 0 < float(self.holdout_fraction) < 1:
            raise ValueError(
                f"holdout_fraction: expected in (0, 1), found {self.holdout_fraction!r}"
            )
        for name in ("default_split", "test_as"):
            if getattr(self, name) not in SPLITS:
                raise ValueError(f"{name}: expected one of {SPLITS}, found {getattr(self, name)!r}")
        if self.metres_per_step is not None and not self.metres_per_step > 0:
            raise ValueError(f"metres_per_step: expected > 0, found {self.metres_per_step!r}")
        if int(self.min_length) < 1:
            raise ValueError(f"min_length: expected >= 1, found {self.min_length!r}")


class _SafeUnpickler(pickle.Unpickler):
    """Builds numpy arrays and builtin containers only."""

    _ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("builtins", "dict"),
        ("builtins", "list"),
        ("builtins", "tuple"),
        ("collections", "OrderedDict"),
    }

    def find_class(self, module: str, name: str):
        if (module, name) in self._ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(
            f"traj_data.pkl: refusing to load {module}.{name} (only numpy arrays allowed)"
        )


def load_traj_data(path: str | os.PathLike) -> dict:
    """``traj_data.pkl`` as a dict of numpy arrays (restricted unpickling)."""
    path = Path(path)
    try:
        data = _SafeUnpickler(io.BytesIO(path.read_bytes())).load()
    except pickle.UnpicklingError as e:
        if "refusing" in str(e):
            raise
        raise ValueError(f"{path}: not a readable traj_data.pkl ({e})") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError) as e:
        raise ValueError(
            f"{path}: not a readable traj_data.pkl ({type(e).__name__}: {e}); "
            "the file is truncated or damaged"
        ) from None
    if not isinstance(data, dict) or "position" not in data or "yaw" not in data:
        found = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"{path}: expected a dict with 'position' and 'yaw', found {found}")
    return data


def _read_frame(path: Path, size: tuple[int, int] | None, policy: str) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return resize_frames(img, size, policy)


_FRAME_NAME = re.compile(r"^(\d+)\.jpg$", re.IGNORECASE)


def frame_indices(folder: str | os.PathLike) -> list[int]:
    """Indices ``i`` of the ``<i>.jpg`` frames in a trajectory folder, sorted."""
    return sorted(
        int(m.group(1)) for p in Path(folder).iterdir() if (m := _FRAME_NAME.match(p.name))
    )


def read_split_files(splits_dir: str | os.PathLike | None, config: GNMConfig) -> dict[str, str]:
    """``{traj_name: store_split}`` from ``<splits_dir>/<split>/traj_names.txt`` files."""
    if splits_dir is None:
        return {}
    splits_dir = Path(splits_dir)
    mapping: dict[str, str] = {}
    found = False
    for folder, split in GNM_SPLIT_NAMES.items():
        path = splits_dir / folder / "traj_names.txt"
        if not path.exists():
            continue
        found = True
        store_split = config.test_as if folder == "test" else split
        for line in path.read_text().splitlines():
            name = line.strip()
            if name:
                if name in mapping and mapping[name] != store_split:
                    raise ValueError(
                        f"{path}: trajectory {name!r} is also listed in split {mapping[name]!r}"
                    )
                mapping[name] = store_split
    if not found:
        raise FileNotFoundError(
            f"{splits_dir}: no <split>/traj_names.txt file (split names {sorted(GNM_SPLIT_NAMES)})"
        )
    return mapping


def trajectory_names(root: str | os.PathLike) -> list[str]:
    """Trajectory folders under ``root`` (those holding ``traj_data.pkl``), sorted."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder")
    return sorted(p.name for p in root.iterdir() if (p / "traj_data.pkl").exists())


def gnm_episode(folder: str | os.PathLike, *, split: str, config: GNMConfig) -> Episode | None:
    """One trajectory folder as an Episode (None when shorter than ``min_length``)."""
    folder = Path(folder)
    data = load_traj_data(folder / "traj_data.pkl")
    position = np.asarray(data["position"], dtype=np.float64)
    yaw = np.asarray(data["yaw"], dtype=np.float64).reshape(-1)
    if position.ndim != 2 or position.shape[1] < 2:
        raise ValueError(f"{folder}: position must be (T, 2), found {position.shape}")
    if len(yaw) != len(position):
        raise ValueError(f"{folder}: {len(position)} positions but {len(yaw)} yaws")
    n = len(position)
    trimmed = None
    found = frame_indices(folder)
    n_images = len(found)
    contiguous = found == list(range(n_images))
    if n_images != n or not contiguous:
        common = next((i for i, k in enumerate(found) if i != k), n_images)  # 0..common-1 present
        keep = min(common, n)
        if not config.trim_to_shorter or keep < 1:
            gap = "" if contiguous else f" (frame {common}.jpg is missing)"
            raise ValueError(
                f"{folder}: {n_images} images but {n} poses{gap}; every pose needs its "
                f"<i>.jpg frame. Fix the folder, or set trim_to_shorter (--trim-to-shorter, "
                f"the main job's --gnm.trim-to-shorter) "
                f"to keep the first {keep} steps"
            )
        trimmed = {"images": n_images, "poses": n, "kept": keep}
        n, position, yaw = keep, position[:keep], yaw[:keep]
    frames = [folder / f"{i}.jpg" for i in range(n)]
    if n < config.min_length:
        return None
    images = [_read_frame(f, config.image_size, config.resize) for f in frames]
    shapes = {im.shape for im in images}
    if len(shapes) > 1:
        raise ValueError(
            f"{folder}: frames of different sizes {sorted(shapes)}; set image_size to resize them"
        )
    pose = np.concatenate([position[:, :2], yaw[:, None]], axis=1)  # (T, 3)
    metadata = {"dataset": config.dataset, "traj_name": folder.name}
    if config.metres_per_step is not None:
        metadata["metres_per_step"] = float(config.metres_per_step)
        metadata["normalization_factor"] = float(config.metres_per_step)
    if trimmed is not None:
        metadata["trimmed"] = trimmed  # kept only the common prefix (trim_to_shorter)
    episode = Episode(
        episode_id=f"{config.dataset}/{folder.name}",
        pixels=np.stack(images),
        pose=pose,
        instructions=[],
        split=split,
        source=config.dataset,
        metadata=metadata,
    )
    return label_episode(episode, config.labels) if config.label_instructions else episode


def gnm_splits(
    root: str | os.PathLike,
    *,
    config: GNMConfig | None = None,
    splits_dir: str | os.PathLike | None = None,
) -> tuple[dict[str, str], str | None]:
    """``({traj_name: split}, note)`` for every trajectory under ``root``.

    With ``splits_dir`` (or ``config.splits``): its split files (unlisted
    trajectories go to ``default_split``; ``note`` warns when none is ``val``). Without: the seeded hold-out of ``holdout_fraction`` of
    the trajectories as ``val``; ``note`` is the one-line announcement of it.
    """
    config = config or GNMConfig()
    names = trajectory_names(root)
    splits_dir = config.splits if splits_dir is None else splits_dir
    if splits_dir is not None:
        listed = read_split_files(splits_dir, config)
        absent = sorted(set(listed) - set(names))
        if absent and not config.ignore_missing_listed:
            raise ValueError(
                f"{splits_dir}: the split files list {len(absent)} trajectory(ies) that {root} "
                f"does not hold (e.g. {absent[:3]}); finish the download or point to the right "
                "folder, or set ignore_missing_listed to import the others"
            )
        split_of = {n: listed.get(n, config.default_split) for n in names}
        note = None
        if "val" not in split_of.values():
            note = (
                f"{splits_dir}: the split files give no 'val' trajectory (GNM lists train/test); "
                f"its test lists go to {config.test_as!r}: set test_as='val' (--test-as val) "
                "to validate on them"
            )
        return split_of, note
    split_of = holdout_split(names, fraction=config.holdout_fraction, seed=config.holdout_seed)
    held = sum(1 for v in split_of.values() if v == "val")
    note = (
        f"{root}: no split files; held out {held} of {len(names)} trajectories as 'val' "
        f"(holdout_fraction={config.holdout_fraction}, holdout_seed={config.holdout_seed}; "
        "pass --splits DIR to use GNM's data_splits)"
    )
    if held == 0:
        note = f"{root}: no split files and {len(names)} trajectory: nothing held out as 'val'"
    return split_of, note


def iter_gnm_episodes(
    root: str | os.PathLike,
    *,
    config: GNMConfig | None = None,
    splits_dir: str | os.PathLike | None = None,
) -> Iterator[Episode]:
    """Stream the trajectories under ``root`` as episodes, one at a time (splits: :func:`gnm_splits`)."""
    config = config or GNMConfig()
    split_of, _ = gnm_splits(root, config=config, splits_dir=splits_dir)
    for name, split in split_of.items():
        ep = gnm_episode(Path(root) / name, split=split, config=config)
        if ep is not None:
            yield ep


def require_gnm_trajectories(root: str | os.PathLike) -> list[str]:
    """The trajectory names under ``root``; ``ValueError`` when there is none (naming the
    subfolders that hold some, when ``root`` is one level too high)."""
    if not Path(root).is_dir():
        raise FileNotFoundError(f"{root}: expected a GNM dataset folder, found no such folder")
    names = trajectory_names(root)
    if not names:
        nested = sorted(p.name for p in Path(root).iterdir() if p.is_dir() and trajectory_names(p))
        hint = f"; these subfolders hold trajectories: {nested[:5]}, import one" if nested else ""
        raise ValueError(
            f"{root}: no GNM trajectory found (expected <root>/<traj_name>/traj_data.pkl "
            f"beside 0.jpg, 1.jpg, ...){hint}"
        )
    return names


#: What an import records that changes what its episodes hold (a resumed import of the
#: same source must ask the same: :func:`check_gnm_resume`).
_CONTENT_KEYS = ("dataset", "image_size", "resize", "metres_per_step", "labels")


def gnm_import_record(
    root: str | os.PathLike, config: GNMConfig, splits_dir: str | os.PathLike | None
) -> dict:
    """What ``import.json`` records of a GNM import (its counts are added when it ends)."""
    return {
        "format": "gnm",
        "source": str(Path(root).resolve()),
        "dataset": config.dataset,
        "image_size": config.image_size,
        "resize": config.resize,
        "metres_per_step": config.metres_per_step,
        "splits": str(splits_dir) if splits_dir is not None else "holdout",
        "holdout": None
        if splits_dir is not None
        else {"fraction": config.holdout_fraction, "seed": config.holdout_seed},
        "labels": dataclasses.asdict(config.labels) if config.label_instructions else None,
    }


def check_gnm_resume(
    root: str | os.PathLike,
    out: str | os.PathLike,
    *,
    config: GNMConfig,
    splits_dir: str | os.PathLike | None,
    remedy: str = OVERWRITE_REMEDY,
) -> None:
    """``ValueError`` when ``out`` holds an import of ``root`` whose dataset name, image
    size, resize, scale or labels differ from ``config``'s:
    :func:`~pijepa_trl.data.importer.check_earlier_imports`."""
    record = gnm_import_record(root, config, splits_dir)
    check_earlier_imports(out, record, _CONTENT_KEYS, remedy=remedy)


#: What reading a trajectory raises when its files break the format.
_DAMAGE = (ValueError, OSError, pickle.UnpicklingError)


def import_gnm(
    root: str | os.PathLike,
    out: str | os.PathLike,
    *,
    config: GNMConfig | None = None,
    splits_dir: str | os.PathLike | None = None,
    overwrite: bool = False,
    memory_budget_bytes: int | None = None,
    progress: bool = True,
) -> ImportReport:
    """Import a GNM dataset folder into the episode store ``out``, streaming.

    Raises:
        ValueError: no trajectory under ``root``, or a trajectory that breaks the
            format (the message names the folder and what was expected).
    """
    config = config or GNMConfig()
    splits_dir = config.splits if splits_dir is None else splits_dir
    names = require_gnm_trajectories(root)
    if not overwrite:
        check_gnm_resume(root, out, config=config, splits_dir=splits_dir)
    split_of, note = gnm_splits(root, config=config, splits_dir=splits_dir)
    if note and progress:
        print(f"[import gnm] {note}", file=sys.stderr, flush=True)

    too_short: list[str] = []
    damaged = DamagedSourceEpisodes("gnm", "trajectory", "trajectories", skip=config.skip_damaged)

    def episodes():
        for name, split in split_of.items():
            folder = Path(root) / name
            try:
                ep = gnm_episode(folder, split=split, config=config)
            except _DAMAGE as e:
                damaged.handle(name, e if str(folder) in str(e) else ValueError(f"{folder}: {e}"))
                continue
            if ep is None:
                too_short.append(name)
                continue
            yield ep

    store_meta = {
        **gnm_import_record(root, config, splits_dir),
        # both filled while importing, recorded in import.json
        "too_short": too_short,
        "damaged": damaged.entries,
    }
    try:
        report = import_episodes(
            episodes(),
            out,
            total=len(names),
            overwrite=overwrite,
            memory_budget_bytes=memory_budget_bytes,
            progress=progress,
            desc=f"import gnm:{config.dataset}",
            store_meta=store_meta,
        )
    finally:  # said even when nothing was left to import
        damaged.warn()
    if too_short and progress:  # nothing is dropped silently: say which, and why
        print(
            f"[import gnm] left out {len(too_short)} trajectory(ies) shorter than "
            f"min_length={config.min_length} steps: {too_short[:5]}",
            file=sys.stderr,
            flush=True,
        )
    return report


def write_gnm_trajectory(
    root: str | os.PathLike, name: str, frames: np.ndarray, position: np.ndarray, yaw: np.ndarray
) -> Path:
    """Write one trajectory in GNM layout (JPEG frames + ``traj_data.pkl``); for tests and tools."""
    folder = Path(root) / name
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(np.asarray(frames)):
        ok = cv2.imwrite(str(folder / f"{i}.jpg"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        if not ok:
            raise ValueError(f"{folder}: could not write frame {i}")
    with open(folder / "traj_data.pkl", "wb") as f:
        pickle.dump(
            {"position": np.asarray(position, np.float64), "yaw": np.asarray(yaw, np.float64)}, f
        )
    return folder
