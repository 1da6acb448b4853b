"""Episodes on disk, dataset readers (CAST RLDS, GNM) and window sampling."""

from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode

__all__ = ["Episode", "EpisodeStore", "write_episode"]
