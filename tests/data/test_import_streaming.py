from __future__ import annotations

import gc
import tracemalloc

import numpy as np
import pytest

from pijepa_trl.data.cast import import_cast
from pijepa_trl.data.episodes import EpisodeStore
from tests.data.datahelpers import cast_like_dataset


def test_import_larger_than_budget_streams(tmp_path):
    # 28 episodes of 10 noise frames 96x96 (PNG barely compresses noise): ~7.7 MB of pixels.
    src = cast_like_dataset(
        tmp_path / "src", "big_dataset", {"train": [10] * 24, "val": [10] * 4}, image=96, shards=3
    )
    budget = 2 * 2**20
    # Warm up (lazy imports, caches) so that the traced peak is the import's own memory.
    warm = cast_like_dataset(tmp_path / "warm", "warm", {"train": [2]}, image=96)
    import_cast(warm, tmp_path / "warm_store", progress=False)
    gc.collect()
    tracemalloc.start()
    try:
        report = import_cast(src, tmp_path / "store", memory_budget_bytes=budget, progress=False)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    store = EpisodeStore(tmp_path / "store")
    total = sum(np.asarray(store.pixels(i)).nbytes for i in range(len(store)))
    assert len(store) == 28 and report.written == 28
    assert total > 3 * budget  # the dataset does not fit in the budget...
    assert peak < budget  # ...but the import never held more than the budget
    assert report.peak_episode_bytes < budget


def test_episode_over_budget_is_refused(tmp_path):
    src = cast_like_dataset(tmp_path / "src", "d", {"train": [30]}, image=32)
    with pytest.raises(ValueError, match="over the budget"):
        import_cast(src, tmp_path / "store", memory_budget_bytes=10_000, progress=False)
