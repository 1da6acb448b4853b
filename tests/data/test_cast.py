from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pijepa_trl.data.cast import CastConfig, import_cast, iter_cast_episodes, placeholder_frames
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.mixture import MixtureSampler
from pijepa_trl.data.windows import WindowSampler, eval_windows, window_placeholders


@pytest.fixture(scope="module")
def cast_store(tmp_path_factory):
    from tests.data.datahelpers import CAST_MINI

    if not CAST_MINI.is_dir():
        pytest.skip(
            f"CAST fixture folder not found at {CAST_MINI} (expected beside the repository)"
        )
    out = tmp_path_factory.mktemp("cast_store")
    report = import_cast(CAST_MINI, out, progress=False)
    return EpisodeStore(out), report, json.loads((CAST_MINI / "expected.json").read_text())


def test_import_matches_expected(cast_store):
    store, report, expected = cast_store
    assert report.written == 10 and report.skipped == 0
    for dataset, splits in expected.items():
        for split, episodes in splits.items():
            for exp in episodes:
                i = store.index_of(f"{dataset}/{exp['episode_id']}")
                info = store.info(i)
                assert info["split"] == split and info["source"] == dataset
                assert info["length"] == exp["num_steps"]
                assert info["instructions"] == exp["instructions"]
                meta = info["metadata"]
                assert meta["normalization_factor"] == exp["normalization_factor"]
                assert meta["file_path"] == exp["file_path"]
                assert meta["rlds_episode_id"] == exp["episode_id"]
                pose = np.asarray(store.pose(i))
                assert (
                    pose[0].tolist() == exp["first_state"]
                    and pose[-1].tolist() == exp["last_state"]
                )
                assert pose.sum() == pytest.approx(exp["state_sum"], rel=1e-12)
                px = np.asarray(store.pixels(i))
                assert px.shape[1:] == tuple(exp["image_shape"])
                assert px.astype(np.int64).sum((0, 1, 2)).tolist() == exp["channel_sums_rgb"]
                ph = np.asarray(store.placeholder(i))
                assert int(ph.sum()) == exp["num_all_white_frames"]
                if ph.any():  # counterfactual tails: the placeholders are the last frames
                    assert ph[-exp["num_all_white_frames"] :].all()


def test_resume_skips_and_overwrite(cast_store, tmp_path, monkeypatch):
    from pijepa_trl.data.rlds import RLDSDataset
    from tests.data.datahelpers import CAST_MINI

    cf = ["cast_counterfactual_dataset"]
    first = import_cast(CAST_MINI, tmp_path, datasets=cf, progress=False)
    decoded = []
    original = RLDSDataset.decode

    def counting(self, *args, **kwargs):
        decoded.append(1)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(RLDSDataset, "decode", counting)
    again = import_cast(CAST_MINI, tmp_path, progress=False)
    assert (first.written, again.written, again.skipped) == (3, 7, 3)
    assert len(decoded) == 7  # stored episodes are skipped before decoding
    redo = import_cast(CAST_MINI, tmp_path, datasets=cf, overwrite=True, progress=False)
    assert redo.written == 3 and len(EpisodeStore(tmp_path)) == 10
    log = json.loads((tmp_path / "import.json").read_text())
    assert [e["written"] for e in log["imports"]] == [3, 7, 3]
    with pytest.raises(FileNotFoundError, match="not found"):
        import_cast(CAST_MINI, tmp_path, datasets=["atomic_forward_dataset"], progress=False)


def test_a_resumed_import_with_other_frames_is_refused_before_any_work(
    cast_store, tmp_path, capsys
):
    """A resumed import skips stored episodes without decoding them: with another image
    size it once reported them as imported and kept the earlier frames. Now the library
    and ``pijepa data import`` refuse it (the CLI: exit 2, the store as it was), and an
    --overwrite rewrites them, after which that size is the one to resume with."""
    from pijepa_trl.cli import main
    from tests.data.datahelpers import CAST_MINI

    cf = ["cast_counterfactual_dataset"]
    import_cast(CAST_MINI, tmp_path, datasets=cf, progress=False)
    with pytest.raises(ValueError, match=r"image_size: saved=None asked=\[32, 32\]"):
        import_cast(CAST_MINI, tmp_path, config=CastConfig(image_size=(32, 32)), progress=False)
    args = ["data", "import", str(CAST_MINI), "--format", "cast", "--out", str(tmp_path)]
    args += ["--datasets", *cf, "--no-progress"]
    before = sorted((p.name, p.stat().st_mtime_ns) for p in tmp_path.rglob("*"))
    assert main([*args, "--image-size", "32", "32"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "with other settings (image_size: saved=None" in err[0], err
    assert sorted((p.name, p.stat().st_mtime_ns) for p in tmp_path.rglob("*")) == before
    assert main([*args, "--image-size", "32", "32", "--overwrite"]) == 0
    assert np.asarray(EpisodeStore(tmp_path).pixels(0)).shape[1:] == (32, 32, 3)
    assert main([*args, "--image-size", "32", "32"]) == 0  # resumes: the latest import's size
    assert main(args) == 2 and "saved=[32, 32] asked=None" in capsys.readouterr().err
    # an RLDS split no dataset has: refused from dataset_info.json, before any work
    assert main([*args, "--out", str(tmp_path / "new"), "--rlds-splits", "nope"]) == 2
    assert "splits ['nope'] are in no dataset" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()


def test_resize_keeps_placeholders(cast_store):
    from tests.data.datahelpers import CAST_MINI

    eps = list(
        iter_cast_episodes(
            CAST_MINI,
            datasets=["cast_counterfactual_dataset"],
            config=CastConfig(image_size=(32, 48)),
        )
    )
    assert all(e.pixels.shape[1:] == (32, 48, 3) for e in eps)
    assert [int(e.placeholder.sum()) for e in eps] == [6, 6, 6]
    assert all(placeholder_frames(e.pixels[e.placeholder]).all() for e in eps)
    with pytest.raises(ValueError, match="image_size"):
        CastConfig(image_size=(0, 3))


@pytest.mark.parametrize("image_frames", ["all", "context"])
def test_windows_on_counterfactual_never_see_placeholders(cast_store, image_frames):
    store, _, _ = cast_store
    sampler = WindowSampler(
        store,
        split="train",
        context=2,
        horizon=8,
        image_frames=image_frames,
        sources=["cast_counterfactual_dataset"],
    )
    w = sampler.sample(256, generator=torch.Generator().manual_seed(0))
    need = 10 if image_frames == "all" else 2
    assert not window_placeholders(store, w, need).any()
    if image_frames == "context":  # horizon frames may be placeholders: poses only
        assert window_placeholders(store, sampler.valid_windows(), 10).any()
    ev = eval_windows(store, split="val", context=2, horizon=8, count=20, seed=0)
    assert set(ev[:, 0].tolist()) == set(store.indices("val"))


def test_mixture_over_sources(cast_store):
    store, _, _ = cast_store
    mix = MixtureSampler.from_sources(
        store,
        {"cast_filtered_dataset": 1.0, "cast_counterfactual_dataset": 3.0},
        split="train",
        context=1,
        horizon=4,
        generator=torch.Generator().manual_seed(0),
    )
    out = mix.sample(4000)
    frac = (out[:, 0] == 1).double().mean().item()
    assert abs(frac - 0.75) < 0.03
    for comp, ep, _ in out[:50].tolist():
        want = ["cast_filtered_dataset", "cast_counterfactual_dataset"][comp]
        assert store.info(ep)["source"] == want
    a = mix.sample(16, generator=torch.Generator().manual_seed(5))
    b = mix.sample(16, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="not in the store"):
        MixtureSampler.from_sources(store, {"nope": 1.0}, split="train", context=1, horizon=1)
    with pytest.raises(ValueError, match="positive weight"):
        MixtureSampler([(mix.samplers[0], 0.0)])


def test_empty_episode_is_skipped_with_a_warning(tmp_path):
    from tests.data.datahelpers import cast_like_dataset

    src = cast_like_dataset(tmp_path / "src", "d", {"train": [3, 0, 2]}, image=8)
    with pytest.warns(UserWarning, match="without steps"):
        eps = list(iter_cast_episodes(src))
    assert [len(e) for e in eps] == [3, 2]
    assert eps[0].instructions == ["go forward", "episode 0"]
    assert eps[0].metadata["normalization_factor"] == 0.25
