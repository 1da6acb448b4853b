"""Episodes on disk, dataset readers (CAST RLDS, GNM) and window sampling."""

from pijepa_trl.data.cast import CastConfig, cast_episode, import_cast, iter_cast_episodes
from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode
from pijepa_trl.data.gnm import GNMConfig, import_gnm, iter_gnm_episodes
from pijepa_trl.data.importer import ImportReport, import_episodes
from pijepa_trl.data.mixture import MixtureSampler
from pijepa_trl.data.rlds import RLDSDataset, read_episodes
from pijepa_trl.data.tfrecord import TFRecordError
from pijepa_trl.data.windows import (
    WindowConfig,
    WindowSampler,
    eval_windows,
    fit_action_normalizer,
    sample_instructions,
    valid_windows,
    window_actions,
    window_frames,
    window_placeholders,
    window_poses,
)

__all__ = [
    "CastConfig",
    "Episode",
    "EpisodeStore",
    "GNMConfig",
    "ImportReport",
    "MixtureSampler",
    "RLDSDataset",
    "TFRecordError",
    "WindowConfig",
    "WindowSampler",
    "cast_episode",
    "eval_windows",
    "fit_action_normalizer",
    "import_cast",
    "import_episodes",
    "import_gnm",
    "iter_cast_episodes",
    "iter_gnm_episodes",
    "read_episodes",
    "sample_instructions",
    "valid_windows",
    "window_actions",
    "window_frames",
    "window_placeholders",
    "window_poses",
    "write_episode",
]
