"""Every path of a run folder, named once.

    out/config.json               the run's resolved, nested config
    out/run.log                   tracebacks of failed runs (see ``pijepa_trl.cli``)
    out/data/                     episode store (NavWorld generated, or CAST/GNM imported)
    out/features/<encoder>/       feature cache (one per encoder)
    out/world_model/              checkpoint.pt, normalizer.json, config.json, logs/
    out/policy/                   checkpoint.pt, normalizer.json, config.json, logs/
    out/evaluation/               one result per evaluation unit, with its fingerprint
    out/results.md, results.csv, trajectories.png, world_model_error.png,
    out/closed_loop_misses.png, closed_loop_paths.png, instruction_following.csv,
    out/closed_loop.csv, summary.json

``pijepa evaluate`` uses the same object with the store, checkpoints and
feature caches pointing elsewhere (see :meth:`RunLayout.for_checkpoints`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pijepa_trl.training.checkpoint import CHECKPOINT_NAME


def _checkpoint_file(path: Path) -> Path:
    return path / CHECKPOINT_NAME if path.is_dir() else path


@dataclass(frozen=True)
class RunLayout:
    """The paths of one run folder (``root``); the inputs may live elsewhere.

    Example:
        >>> layout = RunLayout.for_run("runs/x")
        >>> layout.world_model_checkpoint.as_posix(), layout.features("navworld").as_posix()
        ('runs/x/world_model/checkpoint.pt', 'runs/x/features/navworld')
    """

    root: Path
    """The run folder (reports, evaluation cache, config)."""
    store: Path
    """The episode store."""
    world_model_dir: Path
    """World-model training folder."""
    policy_dir: Path
    """Policy training folder."""
    world_model_checkpoint: Path
    """World-model checkpoint file."""
    policy_checkpoint: Path
    """Policy checkpoint file."""
    feature_dirs: tuple[tuple[str, Path], ...] = ()
    """Feature caches given explicitly, by encoder name (others are under ``root/features``)."""

    @classmethod
    def for_run(cls, root: str | Path, *, store: str | Path | None = None) -> RunLayout:
        """The main job's layout: everything under ``root`` (the store may be given)."""
        root = Path(root)
        return cls(
            root=root,
            store=Path(store) if store is not None else root / "data",
            world_model_dir=root / "world_model",
            policy_dir=root / "policy",
            world_model_checkpoint=root / "world_model" / CHECKPOINT_NAME,
            policy_checkpoint=root / "policy" / CHECKPOINT_NAME,
        )

    @classmethod
    def for_checkpoints(
        cls,
        root: str | Path,
        *,
        store: str | Path,
        world_model: str | Path,
        policy: str | Path,
        features: dict[str, str | Path] | None = None,
    ) -> RunLayout:
        """``pijepa evaluate``'s layout: given store, checkpoints and caches; outputs under root."""
        wm, pi = _checkpoint_file(Path(world_model)), _checkpoint_file(Path(policy))
        return cls(
            root=Path(root),
            store=Path(store),
            world_model_dir=wm.parent,
            policy_dir=pi.parent,
            world_model_checkpoint=wm,
            policy_checkpoint=pi,
            feature_dirs=tuple(sorted((k, Path(v)) for k, v in (features or {}).items())),
        )

    def features(self, encoder: str) -> Path:
        """The feature cache of ``encoder`` (a registry name) for this run's store."""
        return dict(self.feature_dirs).get(encoder, self.root / "features" / encoder)

    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def log(self) -> Path:
        return self.root / "run.log"

    @property
    def evaluation(self) -> Path:
        return self.root / "evaluation"

    @property
    def results_md(self) -> Path:
        return self.root / "results.md"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"


__all__ = ["RunLayout"]
