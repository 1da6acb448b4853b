"""GNM-format navigation data (RECON, SCAND, SACSoN, GoStanford...) -> episodes.

Layout (as produced by the GNM/NoMaD data processing scripts)::

    <root>/<traj_name>/0.jpg 1.jpg ... (T-1).jpg
    <root>/<traj_name>/traj_data.pkl      {"position": (T, 2), "yaw": (T,) or (T, 1)}

and optional split files listing trajectory names, one per line::

    <splits>/train/traj_names.txt  <splits>/test/traj_names.txt  (GNM's data_splits/<dataset>/)

``traj_data.pkl`` is read with a restricted unpickler that only builds numpy
arrays and plain Python containers (a pickle from the internet cannot run code).
Frames are decoded with OpenCV to RGB and resized to ``image_size`` when set
(GNM datasets mix camera resolutions); without it every frame of a
trajectory must share one size.

Example:
    >>> import tempfile
    >>> root = tempfile.mkdtemp()
    >>> _ = write_gnm_trajectory(root, "t0", np.zeros((3, 8, 8, 3), np.uint8), np.zeros((3, 2)), np.zeros(3))
    >>> [ep.episode_id for ep in iter_gnm_episodes(root, config=GNMConfig(dataset="demo"))]
    ['demo/t0']
"""

from __future__ import annotations

import io
import os
import pickle
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pijepa_trl.data.episodes import SPLITS, Episode
from pijepa_trl.data.importer import ImportReport, check_image_size, import_episodes

#: Split folder names of GNM's data_splits and the store split they map to.
GNM_SPLIT_NAMES = {"train": "train", "val": "val", "validation": "val", "test": "test"}


@dataclass
class GNMConfig:
    """How GNM trajectories are converted."""

    dataset: str = "gnm"
    """Source name written into every episode (e.g. ``"recon"``)."""
    image_size: tuple[int, int] | None = None
    """(H, W) to resize frames to (OpenCV area interpolation); None keeps them."""
    metres_per_step: float | None = None
    """GNM's metric waypoint spacing of this dataset, kept in metadata (e.g. 0.25 for RECON)."""
    default_split: str = "train"
    """Split of trajectories not listed in any split file."""
    test_as: str = "test"
    """Store split for GNM's ``test`` lists (``"val"`` when GNM's test split is your validation)."""
    min_length: int = 2
    """Trajectories with fewer frames are skipped."""

    def __post_init__(self) -> None:
        self.image_size = check_image_size(self.image_size)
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
    data = _SafeUnpickler(io.BytesIO(path.read_bytes())).load()
    if not isinstance(data, dict) or "position" not in data or "yaw" not in data:
        found = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"{path}: expected a dict with 'position' and 'yaw', found {found}")
    return data


def _read_frame(path: Path, size: tuple[int, int] | None) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if size is not None and img.shape[:2] != size:
        img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    return img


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
    frames = [folder / f"{i}.jpg" for i in range(n)]
    missing = [f.name for f in frames if not f.exists()]
    if missing:
        raise ValueError(f"{folder}: {n} poses but frames {missing[:5]} are missing")
    if n < config.min_length:
        return None
    images = [_read_frame(f, config.image_size) for f in frames]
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
    return Episode(
        episode_id=f"{config.dataset}/{folder.name}",
        pixels=np.stack(images),
        pose=pose,
        instructions=[],
        split=split,
        source=config.dataset,
        metadata=metadata,
    )


def iter_gnm_episodes(
    root: str | os.PathLike,
    *,
    config: GNMConfig | None = None,
    splits_dir: str | os.PathLike | None = None,
) -> Iterator[Episode]:
    """Stream the trajectories under ``root`` as episodes, one at a time."""
    config = config or GNMConfig()
    split_of = read_split_files(splits_dir, config)
    for name in trajectory_names(root):
        ep = gnm_episode(
            Path(root) / name, split=split_of.get(name, config.default_split), config=config
        )
        if ep is not None:
            yield ep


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
    """Import a GNM dataset folder into the episode store ``out``, streaming."""
    config = config or GNMConfig()
    return import_episodes(
        iter_gnm_episodes(root, config=config, splits_dir=splits_dir),
        out,
        total=len(trajectory_names(root)),
        overwrite=overwrite,
        memory_budget_bytes=memory_budget_bytes,
        progress=progress,
        desc=f"import gnm:{config.dataset}",
        store_meta={
            "format": "gnm",
            "source": str(Path(root).resolve()),
            "dataset": config.dataset,
            "image_size": config.image_size,
            "metres_per_step": config.metres_per_step,
        },
    )


def write_gnm_trajectory(
    root: str | os.PathLike, name: str, frames: np.ndarray, position: np.ndarray, yaw: np.ndarray
) -> Path:
    """Write one trajectory in GNM layout (JPEG frames + ``traj_data.pkl``); for tests and tools."""
    import cv2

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
