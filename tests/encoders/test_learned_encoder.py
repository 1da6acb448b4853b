"""The embedded learned encoder: architecture, self-supervised training, the shipped weights."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

from pijepa_trl.configuration import config_diff
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.encoders import load_encoder
from pijepa_trl.encoders.learned_encoder import (
    SHIPPED_WEIGHTS,
    LearnedConvBackbone,
    LearnedEncoderConfig,
    load_backbone,
    save_backbone,
)
from pijepa_trl.encoders.pose_metric import (
    SelectionProbeConfig,
    selection_recovery,
    trajectory_pair_spearman,
)
from pijepa_trl.encoders.self_supervised import (
    EncoderTrainingConfig,
    pair_distances,
    shift_sideways,
    soft_temporal_loss,
    train_encoder,
)

navworld = pytest.importorskip("pijepa_trl.navworld")


@pytest.fixture(scope="module")
def navworld_store(tmp_path_factory):
    out = tmp_path_factory.mktemp("navworld")
    navworld.generate_dataset(out, episodes=24, seed=3, workers=1, progress=False)
    return out


def test_config_is_validated():
    with pytest.raises(ValueError, match="divisible"):
        LearnedEncoderConfig(image_size=(60, 64))
    with pytest.raises(ValueError, match="steps"):
        EncoderTrainingConfig(steps=0)


def test_loss_prefers_distances_that_grow_with_time():
    """Tokens placed along a line in time score better than the same tokens shuffled."""
    t = torch.arange(10.0)
    episode = torch.zeros(10, dtype=torch.long)
    exclude = torch.zeros(10, 10, dtype=torch.bool)
    ordered = torch.stack((t, torch.zeros(10)), -1)[:, None, :]  # (10, 1, 2)
    shuffled = ordered[torch.randperm(10, generator=torch.Generator().manual_seed(0))]
    log_tau = torch.tensor(math.log(0.1))
    loss = lambda z: soft_temporal_loss(pair_distances(z), episode, t, exclude, log_tau, 2.0)  # noqa: E731
    assert loss(ordered) < loss(shuffled)


def test_shift_sideways_moves_columns():
    x = torch.arange(5.0).expand(2, 1, 1, 5)
    y = shift_sideways(x, 2, torch.Generator().manual_seed(0))
    assert y.shape == x.shape
    assert set(y[0, 0, 0].tolist()) <= set(range(5))
    for row in y[:, 0, 0]:  # each image moved by one shift in [-2, 2], edges repeated
        shift = int(row[2] - 2)
        assert abs(shift) <= 2
        assert torch.equal(row, (torch.arange(5.0) + shift).clamp(0, 4))
    assert torch.equal(shift_sideways(x, 0, None), x)


def test_train_save_load_and_deterministic(navworld_store, tmp_path):
    cfg = EncoderTrainingConfig(steps=3, episodes_per_batch=4, exploration=1, max_shift=2)
    arch = LearnedEncoderConfig(channels=(8, 8, 8, 8), dim=8)
    a = train_encoder(
        navworld_store, tmp_path / "a.pt", config=cfg, encoder_config=arch, progress=False
    )
    train_encoder(
        navworld_store, tmp_path / "b.pt", config=cfg, encoder_config=arch, progress=False
    )
    assert np.isfinite(a["loss"]) and a["frames"] > 0
    wa, _ = load_backbone(tmp_path / "a.pt")
    wb, meta = load_backbone(tmp_path / "b.pt")
    for (k, va), vb in zip(wa.state_dict().items(), wb.state_dict().values()):
        assert torch.equal(va, vb), k
    assert meta["training"]["steps"] == 3
    enc = load_encoder("navworld_learned", weights=tmp_path / "a.pt")
    z = enc.encode(torch.zeros(2, 64, 64, 3, dtype=torch.uint8))
    assert z.shape == (2, 16, 8) and list(enc.parameters()) == []
    assert len(enc.spec.options["weights_sha256"]) == 64  # caches notice other weights


def test_token_mixing_lets_every_token_see_the_whole_frame(navworld_store, tmp_path):
    """With ``mixing`` a change in one corner of the frame reaches every token (without it,
    the far corner's token stays put: its receptive field is about half the frame)."""
    torch.manual_seed(0)
    frames = torch.rand(1, 3, 64, 64)
    moved = frames.clone()
    moved[..., :8, :8] = 1.0  # the top-left corner
    for mixing, far_moves in ((0, False), (1, True)):
        net = LearnedConvBackbone(config=LearnedEncoderConfig(dim=8, mixing=mixing)).eval()
        with torch.no_grad():
            change = (net(moved) - net(frames)).abs().amax(-1)[0]  # (16,) per token
        assert bool(change[-1] > 1e-6) is far_moves, (mixing, change)
    with pytest.raises(ValueError, match="multiple of 4"):
        LearnedEncoderConfig(dim=6, mixing=1)
    cfg = EncoderTrainingConfig(steps=2, episodes_per_batch=4)
    arch = LearnedEncoderConfig(channels=(8, 8, 8, 8), dim=8, mixing=1)
    train_encoder(
        navworld_store, tmp_path / "m.pt", config=cfg, encoder_config=arch, progress=False
    )
    net, _ = load_backbone(tmp_path / "m.pt")
    assert net.config.mixing == 1 and len(net.mixers) == 1
    assert load_backbone(SHIPPED_WEIGHTS)[0].config.mixing == 0  # saved before the option


def test_a_store_of_several_image_sizes_trains(tmp_path):
    """Datasets of other resolutions share a store (their frames are resized when encoded);
    training used to fail concatenating them."""
    from pijepa_trl.data.episodes import Episode, write_episode
    from pijepa_trl.encoders.self_supervised import _TrainFrames

    rng = np.random.default_rng(0)
    for i, side in enumerate((64, 96, 128)):
        frames = rng.integers(0, 256, (6, side, side, 3), dtype=np.uint8)
        write_episode(tmp_path / "store", Episode(f"ep{i}", frames, np.zeros((6, 3)), ["stop"]))
    data = _TrainFrames(EpisodeStore(tmp_path / "store"), image_size=(64, 64))
    assert tuple(data.frames.shape) == (18, 64, 64, 3)
    original = np.asarray(EpisodeStore(tmp_path / "store").pixels(0))
    assert np.array_equal(data.frames[:6].numpy(), original)  # the right size: untouched
    cfg = EncoderTrainingConfig(steps=2, episodes_per_batch=3)
    arch = LearnedEncoderConfig(channels=(8, 8, 8, 8), dim=8)
    out = train_encoder(tmp_path / "store", tmp_path / "e.pt", config=cfg, encoder_config=arch)
    assert np.isfinite(out["loss"]) and out["frames"] == 18


def test_weights_file_that_is_not_plain_data_is_refused(tmp_path):
    path = tmp_path / "bad.pt"
    torch.save({"format": "x", "obj": object}, path)
    with pytest.raises(ValueError, match="expected a learned-encoder checkpoint.*does not load"):
        load_backbone(path)
    torch.save({"format": "pijepa_trl.checkpoint/1"}, path)  # another command's checkpoint
    with pytest.raises(ValueError, match="found 'pijepa_trl.checkpoint/1'"):
        load_backbone(path)
    save_backbone(tmp_path / "ok.pt", LearnedConvBackbone(), {"note": "test"})
    assert load_backbone(tmp_path / "ok.pt")[1] == {"note": "test"}


def test_shipped_weights_serve_planning_better_than_random_features(navworld_store):
    """On worlds it never saw (another generator seed), the learned cost ranks poses better."""
    learned = load_encoder("navworld_learned")
    random = load_encoder("navworld")
    ours = trajectory_pair_spearman(learned, navworld_store, group="world")["spearman"]
    theirs = trajectory_pair_spearman(random, navworld_store, group="world")["spearman"]
    assert ours > theirs + 0.1
    probe = SelectionProbeConfig(windows=60, split="train")
    assert (
        selection_recovery(learned, navworld_store, probe)["recovery"]
        > selection_recovery(random, navworld_store, probe)["recovery"]
    )


def test_shipped_weights_record_how_to_reproduce_them():
    _, meta = load_backbone(SHIPPED_WEIGHTS)
    assert "pijepa train-encoder --data data/nav" in meta["command"]
    assert meta["training"]["seed"] == 0
    # the recorded recipe is the command's default, so the command needs no other flags
    # (resources such as threads aside)
    assert config_diff(meta, {"training": EncoderTrainingConfig()}) == []


@pytest.mark.slow
@pytest.mark.skipif(
    not os.environ.get("PIJEPA_REPRODUCE_ENCODER"),
    reason="retrains the shipped encoder (minutes); set PIJEPA_REPRODUCE_ENCODER=1",
)
def test_reproduced_encoder_reaches_the_shipped_quality(tmp_path):
    """The recorded command, run again, gives an encoder as good as the shipped one."""
    data = tmp_path / "nav"
    navworld.generate_dataset(data, episodes=512, seed=0, progress=False)
    train_encoder(data, tmp_path / "again.pt", config=EncoderTrainingConfig(), progress=False)
    probe = SelectionProbeConfig(windows=300)
    quality = {}
    for name, weights in (("shipped", None), ("again", tmp_path / "again.pt")):
        enc = load_encoder("navworld_learned", weights=weights)
        quality[name] = (
            trajectory_pair_spearman(enc, data, split="val", group="world")["spearman"],
            selection_recovery(enc, data, probe)["recovery"],
        )
    for ours, shipped in zip(quality["again"], quality["shipped"]):
        assert ours > shipped - 0.05, quality


def test_spec_round_trips_and_other_weights_are_refused(tmp_path):
    enc = load_encoder("navworld_learned")
    again = load_encoder(enc.spec.name, enc.spec.weights, **enc.spec.options)
    assert again.spec.to_json() == enc.spec.to_json()
    save_backbone(tmp_path / "other.pt", LearnedConvBackbone(), {})
    options = {k: v for k, v in enc.spec.options.items() if k != "dtype"}
    with pytest.raises(ValueError, match="sha256"):
        load_encoder("navworld_learned", tmp_path / "other.pt", **options)
