"""EpisodeStoreReplay: torchrl's dataset replay API samples the trainers' windows."""

import numpy as np
import pytest
import torch

from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode
from pijepa_trl.data.replay import EpisodeStoreReplay
from pijepa_trl.data.windows import valid_windows
from pijepa_trl.encoders import load_encoder
from pijepa_trl.encoders.cache import encode_store

CONTEXT, HORIZON = 2, 3


@pytest.fixture(scope="module")
def store_and_cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay")
    rng = np.random.default_rng(0)
    for e, (length, holes) in enumerate([(14, [6]), (9, []), (4, []), (12, [0, 1, 10])]):
        ph = np.zeros(length, bool)
        ph[holes] = True
        pose = np.cumsum(rng.normal(size=(length, 3)), axis=0)
        pixels = rng.integers(0, 255, (length, 16, 16, 3), dtype=np.uint8)
        split = "val" if e == 1 else "train"
        write_episode(
            root / "data", Episode(f"e{e}", pixels, pose, ["go"], split=split, placeholder=ph)
        )
    store = EpisodeStore(root / "data")
    cache = encode_store(
        store, load_encoder("navworld", grid=(2, 2), dim=4), root / "cache", progress=False
    )
    return store, cache, root


def test_sampled_windows_are_exactly_the_trainers_windows(store_and_cache):
    store, cache, _ = store_and_cache
    rb = EpisodeStoreReplay(
        store,
        features=cache,
        split="train",
        context=CONTEXT,
        horizon=HORIZON,
        batch_size=16,
        generator=torch.Generator().manual_seed(0),
    )
    allowed = {
        tuple(w)
        for w in valid_windows(store, split="train", context=CONTEXT, horizon=HORIZON).tolist()
    }
    seen = set()
    for _ in range(40):
        w = rb.sample_windows()  # (16, T)
        assert w.batch_size == torch.Size([16, CONTEXT + HORIZON])
        episode, frame = w["episode"], w["frame"]
        assert (episode == episode[:, :1]).all()  # one episode per window
        assert (frame.diff(dim=1) == 1).all()  # consecutive frames
        for row in range(16):
            e, start = int(episode[row, 0]), int(frame[row, 0])
            assert (e, start) in allowed  # no placeholder, no episode end crossed
            seen.add((e, start))
            lat = cache.latents(e, start, start + CONTEXT + HORIZON)
            torch.testing.assert_close(w["latent"][row], torch.from_numpy(lat))
            pose = np.asarray(store.pose(e)[start : start + CONTEXT + HORIZON], np.float32)
            torch.testing.assert_close(w["pose"][row], torch.from_numpy(pose))
    assert seen == allowed  # every window can be drawn


def test_memmap_storage_is_reused_and_rebuilt_when_the_store_changes(store_and_cache):
    store, cache, root = store_and_cache
    kwargs = dict(features=cache, split="train", context=CONTEXT, horizon=HORIZON, batch_size=4)
    first = EpisodeStoreReplay(store, root=root / "rb", **kwargs)
    assert (first.data_path / "replay.json").is_file()
    again = EpisodeStoreReplay(store, root=root / "rb", **kwargs)
    assert again._is_downloaded() and len(again) == len(first)
    longer = EpisodeStoreReplay(store, root=root / "rb", **{**kwargs, "horizon": HORIZON + 3})
    assert len(longer) == 8 < len(first)  # another length: rebuilt, one 8-frame segment is left


def test_an_interrupted_rebuild_keeps_the_built_storage_and_its_manifest(
    store_and_cache, tmp_path, monkeypatch
):
    # the arrays were memmapped over the built ones, then the manifest written: an
    # interrupted rebuild left another build's arrays under a manifest that still matched
    store, cache, _ = store_and_cache
    kwargs = dict(features=cache, split="train", context=CONTEXT, horizon=HORIZON, batch_size=4)
    built = EpisodeStoreReplay(store, root=tmp_path / "rb", **kwargs)
    before = {p.name: p.read_bytes() for p in built.data_path.rglob("*") if p.is_file()}

    from tensordict import TensorDict

    memmap_ = TensorDict.memmap_

    def interrupted(self, prefix, *args, **kw):  # the arrays written, not the manifest
        memmap_(self, prefix, *args, **kw)
        raise KeyboardInterrupt

    monkeypatch.setattr(TensorDict, "memmap_", interrupted)
    with pytest.raises(KeyboardInterrupt):
        EpisodeStoreReplay(store, root=tmp_path / "rb", **{**kwargs, "horizon": HORIZON + 3})
    monkeypatch.undo()
    after = {p.name: p.read_bytes() for p in built.data_path.rglob("*") if p.is_file()}
    assert after == before and sorted(p.name for p in (tmp_path / "rb").iterdir()) == ["train"]
    again = EpisodeStoreReplay(store, root=tmp_path / "rb", **kwargs)
    assert again._is_downloaded() and len(again) == len(built)
    (again.data_path / "replay.json").write_text("{")  # damaged from outside: built again
    assert len(EpisodeStoreReplay(store, root=tmp_path / "rb", **kwargs)) == len(built)


def test_no_window_is_an_error(store_and_cache):
    store, _, _ = store_and_cache
    with pytest.raises(ValueError, match="no segment of 40 real frames"):
        EpisodeStoreReplay(store, split="train", context=20, horizon=20)
