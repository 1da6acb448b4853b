import filecmp
import json

import numpy as np
import pytest

from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.navworld import (
    GeneratorConfig,
    follows_instruction,
    generate_dataset,
    generator_config_of,
)

KEYS = ("behaviour", "group", "counterfactual", "world_seed", "metres_per_step", "landmark")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("nw") / "a"
    summary = generate_dataset(root, episodes=14, seed=3, resolution=32, progress=False, workers=1)
    return root, summary


def _files(root):
    # index.jsonl is the store's cache of every episode.json (inode numbers, append order):
    # not part of the dataset's bytes; the stores' infos are compared instead.
    return sorted(
        p.relative_to(root) for p in root.rglob("*") if p.is_file() and p.name != "index.jsonl"
    )


def test_round_trip(small):
    root, summary = small
    store = EpisodeStore(root)
    assert len(store) == summary["written"] == 14
    assert summary["splits"] == {"train": 13, "val": 1}
    for i in range(len(store)):
        ep, info = store[i], store.info(i)
        assert ep.pixels.shape[1:] == (32, 32, 3) and ep.pixels.dtype == np.uint8
        assert 17 <= len(ep) <= 25 and ep.source == "navworld"
        assert all(k in ep.metadata for k in KEYS)
        assert ep.instructions and all(isinstance(t, str) for t in ep.instructions)
        s = ep.metadata["instruction_start"]
        assert follows_instruction(info, ep.pose[s], ep.pose[s + 1 :])
    # every episode has the length the main job checks its windows against before generating
    assert {store.info(i)["length"] for i in range(len(store))} == {
        GeneratorConfig().episode_frames
    }
    train_worlds = {store.info(i)["metadata"]["world_seed"] for i in store.indices("train")}
    val_worlds = {store.info(i)["metadata"]["world_seed"] for i in store.indices("val")}
    assert val_worlds and not train_worlds & val_worlds


def test_counterfactual_groups(small):
    store = EpisodeStore(small[0])
    groups = {}
    for i in range(len(store)):
        groups.setdefault(store.info(i)["metadata"]["group"], []).append(i)
    multi = [g for g in groups.values() if len(g) > 1]
    assert multi
    for g in multi:
        metas = [store.info(i)["metadata"] for i in g]
        assert [m["counterfactual"] for m in metas].count(False) == 1
        assert len({m["behaviour"] for m in metas}) == len(g)
        s = metas[0]["instruction_start"]
        p0 = np.asarray(store.pose(g[0]))
        for i in g[1:]:
            p = np.asarray(store.pose(i))
            assert np.array_equal(p[: s + 1], p0[: s + 1])  # same prefix and start
            assert np.hypot(*(p[:, :2] - p0[:, :2]).T).max() > 0.3  # different paths
            assert np.array_equal(store.pixels(i)[: s + 1], store.pixels(g[0])[: s + 1])


def test_same_seed_same_bytes_and_resume(small, tmp_path):
    root, _ = small
    again = tmp_path / "b"
    generate_dataset(again, episodes=14, seed=3, resolution=32, progress=False, workers=2)
    files = _files(root)
    assert files == _files(again)
    _, mismatch, errors = filecmp.cmpfiles(root, again, [str(f) for f in files], shallow=False)
    assert not mismatch and not errors
    assert list(EpisodeStore(root).infos) == list(EpisodeStore(again).infos)
    # resume: a second run skips everything; a removed episode is rewritten identically
    victim = next(p for p in (again / "episodes").iterdir())
    import shutil

    shutil.rmtree(victim)
    summary = generate_dataset(again, episodes=14, seed=3, resolution=32, progress=False, workers=1)
    assert summary["written"] == 1 and summary["skipped"] == 13
    # a complete store is recognised without planning its worlds again
    summary = generate_dataset(again, episodes=14, seed=3, resolution=32, progress=False)
    assert summary["written"] == 0 and summary["skipped"] == 14 and summary["worlds"] > 0
    assert json.loads((again / "navworld.json").read_text())["complete"] is True
    _, mismatch, _ = filecmp.cmpfiles(root, again, [str(f) for f in files], shallow=False)
    assert not mismatch


def test_different_seed_differs(small, tmp_path):
    generate_dataset(
        tmp_path, episodes=3, seed=4, resolution=32, progress=False, workers=1, val_fraction=0
    )
    a = EpisodeStore(small[0])
    b = EpisodeStore(tmp_path)
    assert not np.array_equal(np.asarray(a.pose(0)), np.asarray(b.pose(0)))


def test_generator_config_of_reads_what_made_the_store(small, tmp_path):
    made = generator_config_of(small[0]).to_dict()
    expected = GeneratorConfig(episodes=14, seed=3, resolution=32).to_dict()
    assert json.dumps(made, sort_keys=True) == json.dumps(expected, sort_keys=True)
    wide = tmp_path / "wide"
    generate_dataset(wide, episodes=2, seed=1, resolution=32, fov_deg=120.0, progress=False)
    assert generator_config_of(wide).fov_deg == 120.0
    assert generator_config_of(tmp_path) is None  # no NavWorld store there


def test_other_config_in_same_folder_is_refused(small):
    with pytest.raises(ValueError, match="another configuration"):
        generate_dataset(small[0], episodes=15, seed=3, resolution=32, progress=False)


def test_store_from_before_supersampling_resumes_as_one_ray_per_pixel(small, tmp_path):
    """A store written before the option (no ``supersample`` in its config) was rendered with
    one ray per pixel: it resumes with the default, and is refused with another value."""
    import shutil

    root = tmp_path / "old"
    shutil.copytree(small[0], root)
    meta = root / "navworld.json"
    saved = json.loads(meta.read_text())
    del saved["config"]["supersample"]
    meta.write_text(json.dumps(saved))
    again = generate_dataset(root, episodes=14, seed=3, resolution=32, progress=False, workers=1)
    assert again["written"] == 0 and again["skipped"] == 14
    with pytest.raises(ValueError, match="another configuration"):
        generate_dataset(root, episodes=14, seed=3, resolution=32, supersample=2, progress=False)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"episodes": 0}, "episodes"),
        ({"episodes": 5, "resolution": 65}, "resolution"),
        ({"episodes": 5, "val_fraction": 1.5}, "val_fraction"),
        ({"episodes": 5, "seed": -2}, "seed"),
        ({"episodes": 5, "fov_deg": 5.0}, "fov_deg"),
        ({"episodes": 5, "supersample": 0}, "supersample"),
    ],
)
def test_bad_arguments(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        generate_dataset(tmp_path / "x", progress=False, **kwargs)
    assert not (tmp_path / "x").exists()


def test_metadata_json_is_plain(small):
    info = json.loads(next((small[0] / "episodes").iterdir()).joinpath("episode.json").read_text())
    assert info["metadata"]["generator"].startswith("pijepa_trl.navworld")
