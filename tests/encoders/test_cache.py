"""Feature cache: round trip, placeholders, resume, sharding, CLI and torchrun."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pijepa_trl.cli import main as pijepa_main
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.encoders import FeatureCache, encode_store, load_encoder
from tests.encoders.conftest import make_store
from tests.torchrun import run_torchrun

ENC_OPTS = {"grid": (2, 2), "dim": 8, "image_size": (32, 32), "channels": (8,)}


class CountingEncoder:
    """Wraps an encoder, counts frames, and can fail after ``fail_after`` calls (an interrupted run)."""

    def __init__(self, enc, fail_after=None):
        self.enc, self.fail_after, self.calls, self.frames = enc, fail_after, 0, 0
        self.spec, self.tokens_shape = enc.spec, enc.tokens_shape

    def encode(self, px):
        if tuple(px.shape[-3:-1]) == (64, 64):  # the cache's fixed probe frames, not store frames
            return self.enc.encode(px)
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise KeyboardInterrupt("simulated interruption")
        self.calls += 1
        self.frames += len(px)
        return self.enc.encode(px)


@pytest.fixture(scope="module")
def enc():
    return load_encoder("navworld", **ENC_OPTS)


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_round_trip(tiny_store, tmp_path, enc, dtype):
    store = EpisodeStore(tiny_store)
    cache = encode_store(store, enc, tmp_path / "cache", batch_size=3, dtype=dtype, progress=False)
    assert len(cache) == len(store) and cache.complete
    assert cache.episode_ids == [i["episode_id"] for i in store.infos]
    assert cache.tokens_shape == (4, 8) and cache.dtype == np.dtype(dtype)
    assert cache.encoder["name"] == "navworld" and cache.encoder["options"]["dim"] == 8
    for i in range(len(store)):
        lat = cache.latent(i)
        assert isinstance(lat, np.memmap) and lat.shape == (store.info(i)["length"], 4, 8)
        ph = cache.placeholder(i)
        np.testing.assert_array_equal(ph, store.placeholder(i))
        expected = enc.encode(torch.from_numpy(np.array(store.pixels(i)))).numpy()
        tol = 2e-3 if dtype == "float16" else 1e-5
        np.testing.assert_allclose(lat[~ph], expected[~ph], atol=tol * 10, rtol=tol)
        assert np.all(lat[ph] == 0)
    assert cache.placeholder(1).sum() == 2
    FeatureCache(tmp_path / "cache", store=store)  # aligned
    assert cache.latents(0, 2, 5).shape == (3, 4, 8) and cache.latents(0, 2, 5).dtype == np.float32


def test_the_default_batch_runs_the_chunks_of_64_frame_calls(tmp_path, enc):
    """256 frames per call by default, run by the encoder in chunks of its chunk_size (64):
    the latents of 64-frame calls, bit for bit, in a quarter of the calls."""
    store = make_store(tmp_path / "data", episodes=8, length=40, hw=(32, 32))  # 318 real frames
    by_64, default = CountingEncoder(enc), CountingEncoder(enc)
    small = encode_store(store, by_64, tmp_path / "c64", batch_size=64, progress=False)
    large = encode_store(store, default, tmp_path / "c256", progress=False)
    assert (by_64.calls, default.calls) == (5, 2) and by_64.frames == default.frames == 318
    for i in range(8):
        assert np.array_equal(np.asarray(small.latent(i)), np.asarray(large.latent(i)))


def test_interrupted_run_resumes(tiny_store, tmp_path, enc):
    out = tmp_path / "cache"
    # Batches of 3 frames spanning episodes (7 frames each; episode 1 has 5 real ones):
    # 7 calls encode 21 frames = episodes 0, 1, 2 complete and 2 frames of episode 3.
    broken = CountingEncoder(enc, fail_after=7)
    with pytest.raises(KeyboardInterrupt):
        encode_store(tiny_store, broken, out, batch_size=3, progress=False)
    partial = FeatureCache(out)
    assert partial.missing() == [3, 4] and not partial.complete
    with pytest.raises(FileNotFoundError, match="not encoded yet"):
        partial.latent(3)
    assert not list((out / "episodes").glob(".tmp-*"))  # the partial episode was removed
    # A killed process (no cleanup) leaves a temporary folder: it never loads and is cleared on
    # resume, for a finished episode too; another rank's folder (an episode this store does
    # not hold, whose id extends one it does) is left alone.
    for stale in (".tmp-ep003-abc", ".tmp-ep000-k1x_9"):
        (out / "episodes" / stale / stale.split("-")[1]).mkdir(parents=True)
    (out / "episodes" / ".tmp-ep003-b-xyz").mkdir()
    resumed = CountingEncoder(enc)
    cache = encode_store(tiny_store, resumed, out, batch_size=3, progress=False)
    assert cache.complete
    assert resumed.frames == 2 * 7  # only the two missing episodes
    assert [p.name for p in (out / "episodes").glob(".tmp-*")] == [".tmp-ep003-b-xyz"]
    again = CountingEncoder(enc)
    encode_store(tiny_store, again, out, batch_size=3, progress=False)
    assert again.frames == 0


@pytest.mark.parametrize("keep", [100, 0])  # cut short, or empty (np.load: EOFError)
def test_a_damaged_episode_is_named_and_encoded_again(tiny_store, tmp_path, enc, keep):
    """A latent file cut short (from outside: the cache's own writes are atomic) is named
    when read, and the next ``encode_store`` encodes that episode again, alone."""
    out = tmp_path / "cache"
    cache = encode_store(tiny_store, enc, out, batch_size=3, progress=False)
    good = np.array(cache.latent(2))
    path = cache._folder(2) / "latent.npy"
    path.write_bytes(path.read_bytes()[:keep])
    store = EpisodeStore(tiny_store)
    assert not cache.readable(2, store) and cache.readable(1, store)
    with pytest.raises(ValueError, match=r"latent.npy of episode .* is damaged .*pijepa encode"):
        cache.latent(2)
    again = CountingEncoder(enc)
    cache = encode_store(tiny_store, again, out, batch_size=3, progress=False)
    assert again.frames == 7  # that episode's frames only
    np.testing.assert_array_equal(cache.latent(2), good)


def test_placeholders_are_not_encoded(tiny_store, tmp_path, enc):
    counting = CountingEncoder(enc)
    encode_store(tiny_store, counting, tmp_path / "c", batch_size=100, progress=False)
    assert counting.frames == 5 * 7 - 2


def test_mismatched_cache_is_refused(tiny_store, tmp_path, enc):
    out = tmp_path / "cache"
    encode_store(tiny_store, enc, out, progress=False)
    with pytest.raises(ValueError, match="encoder differs"):
        encode_store(
            tiny_store, load_encoder("navworld", **{**ENC_OPTS, "seed": 3}), out, progress=False
        )
    with pytest.raises(ValueError, match="dtype differs"):
        encode_store(tiny_store, enc, out, dtype="float32", progress=False)
    # Same name and options, other weights (e.g. the code changed): the probe catches it.
    other = load_encoder("navworld", **{**ENC_OPTS, "seed": 3})
    other.spec = enc.spec
    with pytest.raises(ValueError, match="other outputs"):
        encode_store(tiny_store, other, out, progress=False)


def test_misaligned_store_is_detected(tiny_store, tmp_path, enc):
    from tests.encoders.conftest import make_store

    cache = encode_store(tiny_store, enc, tmp_path / "cache", progress=False)
    other = EpisodeStore(make_store(tmp_path / "other", episodes=3))
    with pytest.raises(ValueError, match="not aligned"):
        cache.check_aligned(other)


def test_shards_are_disjoint_and_complete(tiny_store, tmp_path, enc):
    out = tmp_path / "cache"
    seen = []
    for rank in range(2):
        counting = CountingEncoder(enc)
        cache = encode_store(tiny_store, counting, out, rank=rank, world_size=2, progress=False)
        seen.append(counting.frames)
        if rank == 0:
            assert cache.missing() == [1, 3]
    assert cache.complete and seen == [21, 12]  # episodes 0, 2, 4 vs 1 (5 real frames), 3


def test_cli(tiny_store, tmp_path, capsys):
    out = tmp_path / "cache"
    args = [
        "encode",
        "--data",
        str(tiny_store),
        "--out",
        str(out),
        "--encoder",
        "navworld",
        "--no-progress",
    ]
    args += ["--options", '{"grid": [2, 2], "dim": 8}', "--dtype", "float32"]
    assert pijepa_main(args) == 0
    assert "5/5 episodes, 4 x 8 tokens" in capsys.readouterr().out
    cache = FeatureCache(out)
    assert cache.complete and cache.dtype == np.float32
    assert (out / "config.json").is_file()
    # the same settings resume (the batch size is free); other ones are refused up front
    assert pijepa_main([*args, "--batch-size", "3"]) == 0
    capsys.readouterr()
    other = ["encode", "--data", str(tiny_store), "--out", str(out), "--no-progress"]
    other += ["--encoder", "navworld"]
    assert pijepa_main(other) == 2
    err = capsys.readouterr().err
    assert "encode.dtype: saved='float32' asked='float16'" in err and "encode.options" in err
    # a cache with no config.json (written by the library) still refuses another encoder:
    # its dtype before any work (exit 2), its options once the encoder is loaded (exit 1)
    (out / "config.json").unlink()
    assert pijepa_main(other) == 2
    assert "dtype differs from this run" in capsys.readouterr().err
    assert pijepa_main([*other, "--dtype", "float32"]) == 1
    assert "encoder differs from this run" in capsys.readouterr().err


def test_torchrun_two_cpu_ranks(tiny_store, tmp_path):
    out = tmp_path / "cache"
    args = ["-m", "pijepa_trl.cli", "encode", "--data", str(tiny_store), "--out", str(out)]
    args += ["--encoder", "navworld"]
    args += ["--no-progress", "--options", '{"grid": [2, 2], "dim": 8}', "--device", "cpu"]
    res = run_torchrun(args, timeout=120)
    assert "5/5 episodes" in res.stdout
    cache = FeatureCache(out, store=EpisodeStore(tiny_store))
    assert cache.complete
    enc = load_encoder("navworld", grid=(2, 2), dim=8)
    store = EpisodeStore(tiny_store)
    for i in range(len(cache)):
        ph = store.placeholder(i)
        expected = enc.encode(torch.from_numpy(np.array(store.pixels(i)))).numpy()
        np.testing.assert_allclose(cache.latent(i)[~ph], expected[~ph], atol=2e-2, rtol=2e-3)


def test_batches_never_mix_image_sizes(tiny_store, tmp_path, enc):
    from pijepa_trl.data.episodes import Episode, write_episode

    rng = np.random.default_rng(1)
    px = rng.integers(0, 256, size=(4, 48, 48, 3), dtype=np.uint8)
    write_episode(
        tiny_store, Episode("ep002b", px, np.zeros((4, 3)), ["stop"])
    )  # sorts between ep002 and ep003
    store = EpisodeStore(tiny_store)
    cache = encode_store(
        store, enc, tmp_path / "cache", batch_size=16, dtype="float32", progress=False
    )
    i = store.index_of("ep002b")
    np.testing.assert_allclose(
        cache.latent(i), enc.encode(torch.from_numpy(px)).numpy(), atol=1e-5, rtol=1e-5
    )
    assert cache.complete and len(cache) == 6


def test_regenerated_store_is_detected_by_content_fingerprints(tmp_path, enc):
    """Same episode ids, other content (a store regenerated with another seed)."""
    from tests.data.datahelpers import build_store

    store = build_store(tmp_path / "data", [5, 6], seed=0)
    encode_store(store, enc, tmp_path / "cache", progress=False)
    assert FeatureCache(tmp_path / "cache").meta["fingerprints"] == store.fingerprints()
    import shutil

    shutil.rmtree(tmp_path / "data")
    regenerated = build_store(tmp_path / "data", [5, 6], seed=1)  # same ids and lengths
    assert regenerated.episode_ids() == store.episode_ids()
    with pytest.raises(ValueError, match="encoded from other content"):
        FeatureCache(tmp_path / "cache", store=regenerated)
    with pytest.raises(ValueError, match="other content"):
        encode_store(regenerated, enc, tmp_path / "cache", progress=False, on_change="refuse")
    counting = CountingEncoder(enc)
    cache = encode_store(regenerated, counting, tmp_path / "cache", progress=False)
    assert counting.frames == 11  # both episodes re-encoded
    FeatureCache(tmp_path / "cache", store=regenerated)  # now aligned
    expected = enc.encode(torch.from_numpy(np.array(regenerated.pixels(1)))).numpy()
    np.testing.assert_allclose(cache.latent(1), expected, atol=2e-2, rtol=2e-3)
    again = CountingEncoder(enc)
    encode_store(regenerated, again, tmp_path / "cache", progress=False)
    assert again.frames == 0  # nothing changed: nothing re-encoded


def test_encoder_must_resize_like_the_import(tmp_path):
    from pijepa_trl.data.gnm import GNMConfig, import_gnm
    from tests.data.datahelpers import write_plain_gnm

    write_plain_gnm(tmp_path / "gnm", trajectories=2, length=3, size=(48, 64))
    import_gnm(tmp_path / "gnm", tmp_path / "s", config=GNMConfig(resize="squash"), progress=False)
    store = EpisodeStore(tmp_path / "s")  # 48x64 frames, the encoder wants 32x32
    crop = load_encoder("navworld", **ENC_OPTS)
    with pytest.raises(ValueError, match="resize_policy='squash'"):
        encode_store(store, crop, tmp_path / "c1", progress=False)
    squash = load_encoder("navworld", **ENC_OPTS, resize_policy="squash")
    assert encode_store(store, squash, tmp_path / "c2", progress=False).complete
