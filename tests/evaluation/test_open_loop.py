import math

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from pijepa_trl import keys
from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode
from pijepa_trl.data.windows import eval_windows, fit_action_normalizer, window_actions
from pijepa_trl.evaluation.config import Budget
from pijepa_trl.evaluation.figures import plot_trajectories
from pijepa_trl.evaluation.open_loop import build_open_loop_batch, chunk_seed, run_open_loop
from pijepa_trl.evaluation.tables import csv_rows, markdown_table, write_csv
from pijepa_trl.metrics import ERROR_KEYS
from pijepa_trl.normalization import BoundsNormalizer

CONTEXT, HORIZON = 2, 4


class PoseLatents:
    """A stand-in feature cache whose latent of a frame is its pose, (T, 1, 3)."""

    def __init__(self, store):
        self.store = store

    def latents(self, index, start, stop):
        return np.asarray(self.store.pose(index)[start:stop], dtype=np.float32)[:, None, :]


def arc_poses(length, turn, speed=0.25, yaw0=0.0):
    pose = np.zeros((length, 3))
    pose[0, 2] = yaw0
    for t in range(1, length):
        yaw = pose[t - 1, 2]
        pose[t] = pose[t - 1] + [speed * math.cos(yaw), speed * math.sin(yaw), turn]
    return pose


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    for k in range(6):
        split = "val" if k >= 4 else "train"
        pose = arc_poses(12, turn=0.1 * (k - 3), yaw0=0.3 * k)
        px = np.zeros((12, 4, 4, 3), np.uint8)
        write_episode(root, Episode(f"e{k}", px, pose, [f"instruction {k}"], split=split))
    return EpisodeStore(root)


class Oracle(TensorDictModuleBase):
    """Plans the ground-truth actions of the window it is told about."""

    in_keys = ["window"]
    out_keys = [keys.PLAN]

    def __init__(self, store, normalizer):
        super().__init__()
        self.store, self.normalizer = store, normalizer

    def forward(self, td):
        win = td["window"].clone()
        win[:, 1] += CONTEXT - 1  # actions from the start frame on
        acts = window_actions(self.store, win, HORIZON + 1, "local").float()
        td.set(keys.PLAN, self.normalizer.normalize(acts).values)
        return td


class Still(TensorDictModuleBase):
    """Plans the normalised 'do not move' action (a constant baseline)."""

    in_keys = [keys.LATENT]
    out_keys = [keys.PLAN]

    def __init__(self, normalizer):
        super().__init__()
        self.normalizer = normalizer

    def forward(self, td):
        rest = torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(*td.batch_size, HORIZON, 4)
        td.set(keys.PLAN, self.normalizer.normalize(rest).values)
        return td


def test_open_loop_scores_oracle_at_zero_and_still_at_the_path_length(store, tmp_path):
    # Bounds wide enough that no ground-truth action is clipped: the oracle must be exact.
    norm = BoundsNormalizer(low=torch.full((4,), -1.5), high=torch.full((4,), 1.5))
    windows = eval_windows(store, split="val", context=CONTEXT, horizon=HORIZON, count=10, seed=0)
    batch = build_open_loop_batch(
        store, PoseLatents(store), windows, context=CONTEXT, horizon=HORIZON, wm_normalizer=norm
    )
    obs = batch.observations
    assert obs[keys.LATENT_CONTEXT].shape == (len(windows), CONTEXT, 1, 3)
    assert obs[keys.ACTION_CONTEXT].shape == (len(windows), CONTEXT, 4)
    assert batch.gt_poses.shape == (len(windows), HORIZON, 3)
    # Ground truth starts one step (0.25 m) ahead of the start pose, in its frame.
    assert torch.allclose(batch.gt_poses[:, 0, 0], torch.full((len(windows),), 0.25), atol=1e-2)
    obs.set("window", batch.windows)
    result = run_open_loop(
        {"Oracle": Oracle(store, norm), "Still": Still(norm)},
        batch,
        wm_normalizer=norm,
        generator=torch.Generator(),
        seeds=(0, 1),
        batch_size=4,
        progress=False,
    )
    for k in ERROR_KEYS:
        assert result.errors["Oracle"][k].shape == (len(windows), 2)
        assert result.errors["Oracle"][k].abs().max() < 1e-4, k
    still_final = result.errors["Still"]["ate_xy_final"]
    expected = torch.linalg.vector_norm(batch.gt_poses[:, -1, :2], dim=-1)
    torch.testing.assert_close(still_final[:, 0], expected, atol=1e-5, rtol=0)

    summary = result.summary(generator=torch.Generator().manual_seed(0), n_resamples=200)
    table = markdown_table(summary)
    assert "**0.00**" in table and "Still" in table
    write_csv(tmp_path / "results.csv", csv_rows(summary))
    header = (tmp_path / "results.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "method" and set(ERROR_KEYS) <= set(header)
    plot_trajectories(
        tmp_path / "traj.png",
        batch.gt_poses[:4],
        {"Octo": result.poses["Still"][0, :4], "PiJEPA": result.poses["Oracle"][0, :4]},
        titles=batch.instructions[:4],
    )
    assert (tmp_path / "traj.png").stat().st_size > 1000


def test_run_open_loop_needs_methods(store):
    norm = fit_action_normalizer(store, frame="local")
    windows = eval_windows(store, split="val", context=CONTEXT, horizon=HORIZON, count=2, seed=0)
    batch = build_open_loop_batch(
        store, PoseLatents(store), windows, context=CONTEXT, horizon=HORIZON, wm_normalizer=norm
    )
    with pytest.raises(ValueError, match="at least one method"):
        run_open_loop({}, batch, wm_normalizer=norm, generator=torch.Generator())


def test_instructed_windows_skip_the_lead_in(tmp_path):
    from pijepa_trl.evaluation.windows import instructed_eval_windows

    for k in range(3):
        meta = {"instruction_start": 4} if k < 2 else {}
        ep = Episode(
            f"e{k}", np.zeros((12, 2, 2, 3), np.uint8), arc_poses(12, 0.0), ["go"], metadata=meta
        )
        write_episode(tmp_path, ep)
    store = EpisodeStore(tmp_path)
    w = instructed_eval_windows(store, split="train", context=2, horizon=3, count=100, seed=0)
    start_frame = w[:, 1] + 1
    assert (start_frame[w[:, 0] < 2] >= 4).all()
    # The episode without a lead-in keeps all its 8 windows; the others lose 3 each.
    assert (w[:, 0] == 2).sum() == 8 and (w[:, 0] == 0).sum() == 5


def test_paired_differences_see_a_consistent_gap_that_marginal_intervals_hide():
    from pijepa_trl.evaluation.open_loop import paired_differences

    g = torch.Generator().manual_seed(0)
    base = torch.rand(50, 3, generator=g) * 2.0  # widely spread per-window errors (N, S)
    errors = {
        "PiJEPA": {"ate_xy_final": base},
        "worse": {"ate_xy_final": base + 0.05},
        "same": {"ate_xy_final": base.clone()},
    }
    paired = paired_differences(
        errors, reference="PiJEPA", error_keys=("ate_xy_final",), generator=g
    )
    worse = paired["worse"]["ate_xy_final"]
    assert worse["mean"] == pytest.approx(0.05, abs=1e-6)
    assert 0.0 < worse["low"] <= worse["high"]  # significant, though the margins overlap
    assert worse["wins"] == 1.0
    same = paired["same"]["ate_xy_final"]
    assert same["mean"] == 0.0 and same["wins"] == 0.0
    assert set(paired) == {"worse", "same"}
    with pytest.raises(ValueError, match="reference"):
        paired_differences(errors, reference="Octo")


class StillOn(Still):
    """``Still``, checking that its input arrived on ``device``; plans there."""

    def __init__(self, normalizer, device):
        super().__init__(normalizer)
        self.device = torch.device(device)

    def forward(self, td):
        assert td[keys.LATENT].device.type == self.device.type
        return super().forward(td.to("cpu")).to(self.device)


CUDA = pytest.param(
    "cuda",
    marks=[
        pytest.mark.gpu,
        pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
    ],
)


@pytest.mark.parametrize("device", ["cpu", CUDA])
def test_open_loop_runs_methods_on_the_device_and_scores_on_the_cpu(store, device):
    norm = BoundsNormalizer(low=torch.full((4,), -1.5), high=torch.full((4,), 1.5))
    windows = eval_windows(store, split="val", context=CONTEXT, horizon=HORIZON, count=6, seed=0)
    batch = build_open_loop_batch(
        store, PoseLatents(store), windows, context=CONTEXT, horizon=HORIZON, wm_normalizer=norm
    )
    common = dict(wm_normalizer=norm, generator=torch.Generator(), seeds=(0,), progress=False)
    here = run_open_loop({"Still": Still(norm)}, batch, **common)
    there = run_open_loop({"Still": StillOn(norm, device)}, batch, device=device, **common)
    assert there.poses["Still"].device.type == "cpu"
    torch.testing.assert_close(there.poses["Still"], here.poses["Still"])


class FirstDraw(Still):
    """Records the first number it draws for each window, then draws ``extra`` more per
    window, as a planner does after sampling its policy."""

    def __init__(self, normalizer, generator, extra):
        super().__init__(normalizer)
        self.generator, self.extra, self.draws = generator, extra, []

    def forward(self, td):
        n = td.batch_size[0]
        self.draws.append(torch.rand(n, generator=self.generator))
        torch.rand(n, self.extra, generator=self.generator)
        return super().forward(td)


def test_every_batch_of_windows_gives_every_method_the_same_draws(store):
    """Common random numbers on every window, not only the first batch's: a method that
    draws more per window (MPPI) does not shift what the next method draws later."""
    norm = BoundsNormalizer(low=torch.full((4,), -1.5), high=torch.full((4,), 1.5))
    windows = eval_windows(store, split="val", context=CONTEXT, horizon=HORIZON, count=6, seed=0)
    batch = build_open_loop_batch(
        store, PoseLatents(store), windows, context=CONTEXT, horizon=HORIZON, wm_normalizer=norm
    )
    generator = torch.Generator()
    pick, search = FirstDraw(norm, generator, 0), FirstDraw(norm, generator, 50)
    run_open_loop(
        {"search": search, "pick": pick},
        batch,
        wm_normalizer=norm,
        generator=generator,
        seeds=(0, 1),
        batch_size=2,
        progress=False,
    )
    assert len(pick.draws) == len(search.draws) == 6  # 2 seeds x 3 batches
    for a, b in zip(pick.draws, search.draws, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    first = torch.cat(pick.draws)
    assert first.unique().numel() == first.numel()  # no two batches or seeds share draws
    # the first batch keeps the planning seed itself
    torch.testing.assert_close(
        pick.draws[3], torch.rand(2, generator=torch.Generator().manual_seed(1))
    )
    assert chunk_seed(1, 0) == 1 and chunk_seed(1, 2) == 1 + 2 * 2**16


@pytest.mark.parametrize("seed", [-1, 2**16, 1.5])
def test_planning_seeds_outside_16_bits_are_refused(seed):
    with pytest.raises(ValueError, match=r"seeds: expected integers in \[0, 2\*\*16\)"):
        chunk_seed(seed, 0)
    with pytest.raises(ValueError, match="seeds: expected integers"):
        Budget(seeds=(0, seed))


def test_planning_seeds_of_any_integer_type_are_kept_as_ints():
    assert Budget(seeds=(np.int64(2), 0)).seeds == (2, 0)
    assert type(Budget(seeds=(np.int64(2),)).seeds[0]) is int
    with pytest.raises(ValueError, match="seeds: expected integers"):
        Budget(seeds=(True,))
