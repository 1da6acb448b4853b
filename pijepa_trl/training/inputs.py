"""The inputs of a training command: ``--data``, ``--features``, ``--out``, ``--threads``.

``pijepa train-wm`` and ``pijepa train-policy`` generate these flags from
:class:`TrainingInputs` with :func:`pijepa_trl.configuration.add_arguments`;
the training settings themselves come from the training config.
"""

from __future__ import annotations

from dataclasses import dataclass

from pijepa_trl.configuration import check_writable
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.encoders.cache import FeatureCache


@dataclass(kw_only=True)
class TrainingInputs:
    """What a training reads and where it writes."""

    data: str
    """Episode store folder."""
    features: str
    """Feature cache of that store (``pijepa encode``)."""
    out: str
    """Output folder (checkpoint.pt, config.json, logs)."""
    threads: int | None = None
    """Torch CPU threads (None: torch's); 1 is much faster on a busy 2-core machine."""

    def __post_init__(self) -> None:
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads: expected none or >= 1, found {self.threads}")

    def open(self) -> tuple[EpisodeStore, FeatureCache]:
        """(store, feature cache), checked, and ``out`` writable (``ValueError`` / ``FileNotFoundError``)."""
        store = EpisodeStore(self.data)
        features = FeatureCache(self.features, store=store)
        check_writable(self.out)
        return store, features


__all__ = ["TrainingInputs"]
