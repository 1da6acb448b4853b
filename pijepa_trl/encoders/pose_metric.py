"""Does an encoder serve planning? Latent distance vs. pose distance on NavWorld.

The planner's cost is the squared token distance to the goal's latent,
``(1/n) sum_i ||z_1,i - z_0,i||^2``, so an encoder serves planning when that
distance grows with the distance between the poses the two frames were taken
from. Pose distance, for two poses in the same world:

    ``d = ||xy_1 - xy_0|| + heading_weight * |wrap(yaw_1 - yaw_0)|``

in metres, with heading_weight = 1 m/rad (a 57 degree turn counts as 1 m).
The figure is Spearman's rank correlation between d and the latent distance,
over pairs less than ``max_xy`` = 2 m apart (also reported against the xy and
heading terms alone). Two ways to draw the pairs:

- :func:`trajectory_pair_spearman`: every pair of frames of the same NavWorld
  episode whose positions are < 2 m apart (what the planner faces: a start
  frame and a goal frame a few steps later on a trajectory);
  ``group="world"`` pairs frames of any episodes of the same world instead;
- :func:`random_pose_spearman`: an anchor pose uniform in the free space of a
  world, a second pose uniform in the 2 m disc around it (free, in line of
  sight), headings differing by a uniform draw in ``[-max_dyaw, max_dyaw]``.
  A much harder test: pairs from anywhere, with arbitrary turns, so the scale
  of the image change depends mostly on what is in view (a wall at 1 m or a
  yard), for any encoder built on image similarity, raw pixels included.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.geometry import wrap_angle
from pijepa_trl.navworld import (
    ROBOT_RADIUS,
    Renderer,
    RendererConfig,
    make_world,
    renderer_of,
    world_of,
)
from pijepa_trl.world_model.predictor import goal_cost


@dataclass
class PoseMetricConfig:
    """How the pose/latent pairs are drawn."""

    worlds: int = 8
    """NavWorld worlds (seeds ``seed, seed + 1, ...``)."""
    pairs_per_world: int = 100
    """Pairs drawn in each world."""
    max_xy: float = 2.0
    """Largest position difference of a pair (m)."""
    max_dyaw: float = float(np.pi / 2)
    """Largest heading difference of a pair (rad)."""
    heading_weight: float = 1.0
    """Metres per radian of heading difference in the pose distance."""
    resolution: int = 64
    """Rendered frame side (px)."""
    supersample: int = RendererConfig.supersample
    """Rays per pixel side of the renderer (as NavWorld's generator renders by default)."""
    seed: int = 0
    """Seed of the worlds and of the pose draws."""

    def __post_init__(self) -> None:
        if self.worlds < 1 or self.pairs_per_world < 2:
            raise ValueError(
                f"need worlds >= 1 and pairs_per_world >= 2, found {self.worlds}, {self.pairs_per_world}"
            )
        if self.max_xy <= 0 or self.max_dyaw < 0 or self.heading_weight < 0:
            raise ValueError(
                f"max_xy must be > 0, max_dyaw and heading_weight >= 0; found {self.max_xy}, "
                f"{self.max_dyaw}, {self.heading_weight}"
            )


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two 1-D arrays (ties broken by order; continuous data).

    Example:
        >>> spearman(np.array([1.0, 2.0, 3.0, 4.0]), np.array([10.0, 20.0, 25.0, 100.0]))
        1.0
    """
    ra = np.argsort(np.argsort(a)).astype(np.float64)
    rb = np.argsort(np.argsort(b)).astype(np.float64)
    ra -= ra.mean()
    rb -= rb.mean()
    return float((ra * rb).sum() / np.sqrt((ra * ra).sum() * (rb * rb).sum()))


def sample_pose_pairs(
    world, n: int, config: PoseMetricConfig, rng: np.random.Generator
) -> np.ndarray:
    """(n, 2, 3) pose pairs in ``world`` as described in the module docstring."""
    rows, cols = world.grid.shape
    pairs = []
    tries = 0
    while len(pairs) < n:
        tries += 1
        if tries > 200 * n:
            raise ValueError(f"world {world.seed}: could not draw {n} free pose pairs")
        p0 = np.array([rng.uniform(0, cols), rng.uniform(0, rows)])
        if not world.is_free(p0, ROBOT_RADIUS)[0]:
            continue
        r, a = config.max_xy * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
        p1 = p0 + r * np.array([np.cos(a), np.sin(a)])
        if not world.is_free(p1, ROBOT_RADIUS)[0] or not world.segment_free(p0, p1, ROBOT_RADIUS):
            continue
        yaw0 = rng.uniform(-np.pi, np.pi)
        yaw1 = yaw0 + rng.uniform(-config.max_dyaw, config.max_dyaw)
        pairs.append([[*p0, yaw0], [*p1, yaw1]])
    return np.asarray(pairs)


def random_pose_spearman(encoder, config: PoseMetricConfig | None = None) -> dict:
    """Spearman correlation between latent and pose distance on NavWorld frames.

    Args:
        encoder: a frozen encoder (``encode(uint8 (B, H, W, 3)) -> (B, n, d)``).
        config: pair sampling (defaults: 8 worlds x 100 pairs, < 2 m, |dyaw| < 90 deg).

    Returns:
        dict with ``spearman`` (pose distance), ``spearman_xy``, ``spearman_heading``,
        ``pairs`` and the config.
    """
    config = config or PoseMetricConfig()
    rng = np.random.default_rng(config.seed)
    renderer = Renderer(
        config=RendererConfig(resolution=config.resolution, supersample=config.supersample)
    )
    pose_d, xy_d, yaw_d, lat_d = [], [], [], []
    for w in range(config.worlds):
        world = make_world(config.seed + w)
        pairs = sample_pose_pairs(world, config.pairs_per_world, config, rng)  # (P, 2, 3)
        frames = renderer.render(world, pairs)  # (P, 2, H, W, 3)
        z = encoder.encode(torch.from_numpy(frames)).float()  # (P, 2, n, d)
        lat_d.append(goal_cost(z[:, 1], z[:, 0]).cpu().numpy())  # (P,)
        dxy = np.linalg.norm(pairs[:, 1, :2] - pairs[:, 0, :2], axis=-1)
        dyaw = np.abs(wrap_angle(torch.from_numpy(pairs[:, 1, 2] - pairs[:, 0, 2])).numpy())
        xy_d.append(dxy)
        yaw_d.append(dyaw)
        pose_d.append(dxy + config.heading_weight * dyaw)
    pose_d, xy_d, yaw_d, lat_d = (np.concatenate(v) for v in (pose_d, xy_d, yaw_d, lat_d))
    return {
        "spearman": spearman(pose_d, lat_d),
        "spearman_xy": spearman(xy_d, lat_d),
        "spearman_heading": spearman(yaw_d, lat_d),
        "pairs": int(len(pose_d)),
        "config": asdict(config),
    }


def _pair_distances(poses: np.ndarray, a: np.ndarray, b: np.ndarray, heading_weight: float):
    dxy = np.linalg.norm(poses[b, :2] - poses[a, :2], axis=-1)
    dyaw = np.abs((poses[b, 2] - poses[a, 2] + np.pi) % (2 * np.pi) - np.pi)
    return dxy, dyaw, dxy + heading_weight * dyaw


def trajectory_pair_spearman(
    encoder,
    store,
    *,
    max_xy: float = 2.0,
    heading_weight: float = 1.0,
    episodes: int | None = None,
    split: str | None = None,
    group: str = "episode",
    max_pairs_per_group: int = 20000,
    seed: int = 0,
) -> dict:
    """Spearman correlation of latent vs. pose distance over frame pairs of a NavWorld store.

    Args:
        encoder: a frozen encoder (``encode(uint8 (B, H, W, 3)) -> (B, n, d)``).
        store: an :class:`~pijepa_trl.data.episodes.EpisodeStore` (or its folder) of NavWorld episodes.
        max_xy: pairs whose positions are at least this far apart (m) are left out.
        heading_weight: metres per radian in the pose distance.
        episodes: use the first ``episodes`` episodes of the split (all when None).
        split: ``"train"``, ``"val"``, ``"test"`` or None (all).
        group: ``"episode"``: pairs of frames of the same episode; ``"world"``: pairs of
            frames of any episodes of the same world (``metadata["world_seed"]``),
            which adds pairs seen from unrelated headings.
        max_pairs_per_group: pairs kept per group (a uniform subsample beyond it).
        seed: seed of that subsample.

    Returns:
        dict with ``spearman``, ``spearman_xy``, ``spearman_heading``, ``pairs``, ``episodes``.
    """
    if group not in ("episode", "world"):
        raise ValueError(f"group must be 'episode' or 'world', found {group!r}")
    if not isinstance(store, EpisodeStore):
        store = EpisodeStore(store)
    rng = np.random.default_rng(seed)
    indices = store.indices(split)[:episodes]
    groups: dict = {}
    for i in indices:
        key = (
            i
            if group == "episode"
            else store.info(i).get("metadata", {}).get("world_seed", f"episode-{i}")
        )
        groups.setdefault(key, []).append(i)
    cols = {"pose": [], "xy": [], "heading": [], "latent": []}
    for members in groups.values():
        poses, frames = [], []
        for i in members:
            keep = np.nonzero(~np.asarray(store.placeholder(i)))[0]
            poses.append(np.asarray(store.pose(i))[keep])  # (T, 3)
            frames.append(np.array(store.pixels(i))[keep])  # (T, H, W, 3)
        poses = np.concatenate(poses)
        a, b = np.triu_indices(len(poses), 1)
        close = np.linalg.norm(poses[b, :2] - poses[a, :2], axis=-1) < max_xy
        a, b = a[close], b[close]
        if len(a) > max_pairs_per_group:
            pick = rng.choice(len(a), max_pairs_per_group, replace=False)
            a, b = a[pick], b[pick]
        if len(a) == 0:
            continue
        z = encoder.encode(torch.from_numpy(np.concatenate(frames))).float()  # (T, n, d)
        cols["latent"].append(goal_cost(z[b], z[a]).cpu().numpy())
        dxy, dyaw, dpose = _pair_distances(poses, a, b, heading_weight)
        cols["pose"].append(dpose)
        cols["xy"].append(dxy)
        cols["heading"].append(dyaw)
    if not cols["latent"]:
        raise ValueError(
            f"{store.root}: no frame pairs closer than {max_xy} m in the chosen episodes"
        )
    pose, xy, heading, latent = (
        np.concatenate(cols[k]) for k in ("pose", "xy", "heading", "latent")
    )
    return {
        "spearman": spearman(pose, latent),
        "spearman_xy": spearman(xy, latent),
        "spearman_heading": spearman(heading, latent),
        "pairs": int(len(pose)),
        "episodes": len(indices),
        "group": group,
        "max_xy": max_xy,
        "heading_weight": heading_weight,
    }


@dataclass
class SelectionProbeConfig:
    """Candidates around a goal pose, for :func:`selection_recovery`."""

    windows: int = 300
    """Goal frames drawn (uniformly over the store's episodes of ``split``)."""
    candidates: int = 4
    """Candidate end poses per goal (N_pi of the policy prior)."""
    sigma_xy: float = 0.15
    """Std (m) of the candidates' position around the goal pose."""
    sigma_yaw: float = 0.1
    """Std (rad) of the candidates' heading around the goal heading."""
    horizon: int = 8
    """Goal frame = frame ``t + horizon`` of a window (as in the open-loop protocol)."""
    split: str = "val"
    """Split whose episodes give the goals."""
    seed: int = 0
    """Seed of the draws."""


def selection_recovery(encoder, store, config: SelectionProbeConfig | None = None) -> dict:
    """How much of the best-of-N gain does choosing by latent distance to the goal recover?

    For each goal frame of a NavWorld store, ``candidates`` end poses are drawn
    around the goal pose, rendered and encoded; the one whose latent is closest
    to the goal frame's (the planner's terminal cost) is chosen. With ``e`` the
    position errors of the candidates, the figure is

        ``recovery = (mean(e) - e[chosen]) / (mean(e) - min(e))``

    averaged over goals in numerator and denominator: 0 is a random pick, 1 the
    best candidate every time. (The real one, over the policy's own samples,
    is ``pijepa_trl.evaluation``'s oracle stage.)
    """
    config = config or SelectionProbeConfig()
    if not isinstance(store, EpisodeStore):
        store = EpisodeStore(store)
    rng = np.random.default_rng(config.seed)
    episodes = [i for i in store.indices(config.split) if store.info(i)["length"] > config.horizon]
    if not episodes:
        raise ValueError(
            f"{store.root}: no {config.split!r} episode longer than {config.horizon} frames"
        )
    chosen, mean, best = [], [], []
    for _ in range(config.windows):
        e = episodes[rng.integers(len(episodes))]
        info = store.info(e)
        meta = info["metadata"]
        t = int(rng.integers(0, info["length"] - config.horizon)) + config.horizon
        goal = np.asarray(store.pose(e))[t]
        noise = np.concatenate(
            (
                rng.normal(0.0, config.sigma_xy, (config.candidates, 2)),
                rng.normal(0.0, config.sigma_yaw, (config.candidates, 1)),
            ),
            axis=1,
        )
        poses = goal[None] + noise  # (N, 3)
        frames = np.concatenate(
            (np.asarray(store.pixels(e))[t][None], renderer_of(meta).render(world_of(meta), poses))
        )  # (1 + N, H, W, 3): the goal frame, then the candidates'
        z = encoder.encode(torch.from_numpy(frames)).float()  # (1 + N, n, d)
        cost = goal_cost(z[1:], z[:1]).cpu().numpy()  # (N,)
        err = np.linalg.norm(noise[:, :2], axis=1)
        chosen.append(err[cost.argmin()])
        mean.append(err.mean())
        best.append(err.min())
    c, m, b = (float(np.mean(v)) for v in (chosen, mean, best))
    return {
        "recovery": (m - c) / max(m - b, 1e-12),
        "error_chosen": c,
        "error_random_pick": m,
        "error_best": b,
        "config": asdict(config),
    }
