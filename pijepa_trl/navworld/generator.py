"""NavWorld dataset generator: worlds -> expert episodes with counterfactuals -> episode store.

Each world hosts a few *groups*; a group is one start pose (reached after a
short shared prefix) and several behaviours the expert can do from there, one
episode each: the first is the factual one, the others are counterfactual
(same start, same prefix frames, other instruction, other actions). Train and
validation worlds come from disjoint seeds (even / odd). Everything is derived
from ``seed``, so the same call writes the same bytes; worlds render in
parallel processes, and episodes already on disk are skipped (resume).

Example:
    >>> import tempfile
    >>> out = tempfile.mkdtemp()
    >>> summary = generate_dataset(out, episodes=4, seed=0, resolution=32, progress=False, workers=1)
    >>> summary["written"], sorted(summary["splits"])
    (4, ['train', 'val'])
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pijepa_trl.configuration import ReuseRefused, flatten_json
from pijepa_trl.data.episodes import Episode, _init_store, safe_episode_id, write_episode
from pijepa_trl.io import atomic_write_json
from pijepa_trl.navworld.expert import (
    ExpertConfig,
    Segment,
    feasible_segments,
    prefix_poses,
    sample_start,
)
from pijepa_trl.navworld.instructions import paraphrases
from pijepa_trl.navworld.renderer import SUPPORTED_RESOLUTIONS, Renderer, RendererConfig
from pijepa_trl.navworld.world import World, WorldConfig, make_world
from pijepa_trl.progress import progress_bar

#: Default number of episodes of ``pijepa navworld generate``.
DEFAULT_EPISODES = 512
#: Worlds per split per seed (world seeds are ``2 * (seed * _SEED_STRIDE + i) + split``).
_SEED_STRIDE = 100_000
_SPLIT_CODE = {"train": 0, "val": 1}
_META_FILE = "navworld.json"
#: Relative preference of behaviours in groups ("stop" is always feasible: damp it).
_PRIOR = {"stop": 0.4}
_FORMAT = "pijepa_trl.navworld/1"


@dataclass
class GeneratorConfig:
    """What :func:`generate_dataset` makes."""

    episodes: int = DEFAULT_EPISODES
    """Total number of episodes (train + val)."""
    seed: int = 0
    """Seed of everything (worlds, starts, behaviours, noise)."""
    resolution: int = 64
    """Image side in pixels."""
    fov_deg: float = 90.0
    """Camera horizontal field of view."""
    supersample: int = 1
    """Rays per pixel side of the renderer (:class:`RendererConfig`.supersample)."""
    val_fraction: float = 0.1
    """Fraction of episodes in the validation split (from their own worlds)."""
    group_size: int = 3
    """Episodes per start pose (1 factual + counterfactuals), when feasible."""
    groups_per_world: int = 4
    """Start poses per world."""
    instructions_per_episode: int = 3
    """Paraphrases stored per episode."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """World generation options."""
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    """Expert options."""

    def __post_init__(self) -> None:
        if isinstance(self.world, dict):
            self.world = WorldConfig(**self.world)
        if isinstance(self.expert, dict):
            self.expert = ExpertConfig(**self.expert)
        if (
            isinstance(self.episodes, bool)
            or not isinstance(self.episodes, int)
            or self.episodes < 1
        ):
            raise ValueError(f"episodes: expected an int >= 1, found {self.episodes!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: expected an int >= 0, found {self.seed!r}")
        if self.resolution not in SUPPORTED_RESOLUTIONS:
            raise ValueError(
                f"resolution: expected one of {SUPPORTED_RESOLUTIONS}, found {self.resolution!r}"
            )
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction: expected in [0, 1), found {self.val_fraction}")
        if not 1 <= self.group_size <= 9:
            raise ValueError(f"group_size: expected in [1, 9], found {self.group_size}")
        if self.groups_per_world < 1:
            raise ValueError(f"groups_per_world: expected >= 1, found {self.groups_per_world}")
        if self.instructions_per_episode < 1:
            raise ValueError(
                f"instructions_per_episode: expected >= 1, found {self.instructions_per_episode}"
            )
        self.renderer_config()  # validates fov and supersample

    def renderer_config(self) -> RendererConfig:
        """The camera the episodes are rendered with."""
        return RendererConfig(
            resolution=self.resolution, fov_deg=self.fov_deg, supersample=self.supersample
        )

    def split_sizes(self) -> dict[str, int]:
        """Episodes per split."""
        n_val = round(self.episodes * self.val_fraction)
        if self.val_fraction > 0 and self.episodes >= 2:
            n_val = max(n_val, 1)
        return {"train": self.episodes - n_val, "val": n_val}

    @property
    def episode_frames(self) -> int:
        """Frames of every episode: the prefix's, then the instructed segment's and its end."""
        return self.expert.prefix_steps + self.expert.segment_steps + 1

    @property
    def episodes_per_world(self) -> int:
        """Episodes each world holds (the last world of a split may hold fewer)."""
        return self.group_size * self.groups_per_world

    def to_dict(self) -> dict:
        """JSON form (stored as ``navworld.json`` in the output folder)."""
        return asdict(self)


def world_seed(seed: int, split: str, index: int) -> int:
    """Seed of world ``index`` of ``split``: even for train, odd for val, never shared."""
    if not 0 <= index < _SEED_STRIDE:
        raise ValueError(f"world index: expected in [0, {_SEED_STRIDE}), found {index}")
    return 2 * (seed * _SEED_STRIDE + index) + _SPLIT_CODE[split]


@dataclass
class EpisodePlan:
    """One planned episode (poses known, frames not yet rendered)."""

    episode_id: str
    split: str
    poses: np.ndarray
    """(P + S + 1, 3): prefix then the instructed segment."""
    behaviour: str
    instructions: list[str]
    metadata: dict


def _distinct(a: Segment, b: Segment, tol: float = 0.3) -> bool:
    """Whether two segments from one start differ enough to teach the instruction's role."""
    gap = np.hypot(*(a.poses[:, :2] - b.poses[:, :2]).T).max()
    heading = np.abs((a.poses[:, 2] - b.poses[:, 2] + np.pi) % (2 * np.pi) - np.pi).max()
    return bool(gap > tol or heading > np.radians(20))


def _choose(feasible: dict[str, Segment], counts: dict[str, int], k: int, rng) -> list[str]:
    """Pick up to ``k`` mutually distinct behaviours, favouring those this world has made least."""
    names = sorted(feasible)
    chosen: list[str] = []
    while len(chosen) < k:
        left = [
            b
            for b in names
            if b not in chosen and all(_distinct(feasible[b], feasible[c]) for c in chosen)
        ]
        if not left:
            break
        weights = np.array([_PRIOR.get(b, 1.0) / (1 + counts.get(b, 0)) ** 2 for b in left])
        chosen.append(left[int(rng.choice(len(left), p=weights / weights.sum()))])
        counts[chosen[-1]] = counts.get(chosen[-1], 0) + 1
    return chosen


def plan_world(
    world: World, *, split: str, world_index: int, n_episodes: int, config: GeneratorConfig
) -> list[EpisodePlan]:
    """Plan ``n_episodes`` episodes in ``world`` (deterministic in the config's seed)."""
    rng = np.random.default_rng([config.seed, _SPLIT_CODE[split], world_index, 11])
    ecfg = config.expert
    counts: dict[str, int] = {}
    plans: list[EpisodePlan] = []
    group = 0
    attempts = 0
    while len(plans) < n_episodes:
        attempts += 1
        if attempts > 400:
            raise RuntimeError(f"world {world.seed}: could not place {n_episodes} episodes")
        want = min(config.group_size, n_episodes - len(plans))
        start = sample_start(world, rng, config=ecfg)
        if start is None:
            continue
        prefix = prefix_poses(world, start, rng=rng, config=ecfg)
        if prefix is None:
            continue
        feasible = feasible_segments(world, start, rng=rng, config=ecfg)
        # Insist on full groups for a while, then accept what the world allows.
        if len(feasible) < want and attempts < 200:
            continue
        trial = dict(counts)
        chosen = _choose(feasible, trial, want, rng)
        if len(chosen) < want and attempts < 200:
            continue
        counts = trial
        group_id = f"{split}-w{world_index:05d}-g{group:02d}"
        for k, behaviour in enumerate(chosen):
            seg = feasible[behaviour]
            lm = seg.landmark
            poses = np.concatenate((prefix[:-1], seg.poses), axis=0)
            meta = {
                "behaviour": behaviour,
                "group": group_id,
                "counterfactual": k > 0,
                "world_seed": world.seed,
                "world_kind": world.kind,
                "world_config": asdict(config.world),
                "metres_per_step": ecfg.metres_per_step,
                "landmark": lm.to_dict() if lm is not None else None,
                "instruction_start": ecfg.prefix_steps,
                "segment_steps": ecfg.segment_steps,
                "resolution": config.resolution,
                "fov_deg": config.fov_deg,
                "supersample": config.supersample,
                "generator": _FORMAT,
            }
            texts = paraphrases(
                behaviour, lm.name if lm else None, rng=rng, count=config.instructions_per_episode
            )
            plans.append(
                EpisodePlan(
                    episode_id=f"navworld-{group_id}-e{k}",
                    split=split,
                    poses=poses,
                    behaviour=behaviour,
                    instructions=texts,
                    metadata=meta,
                )
            )
        group += 1
    return plans


def _world_job(job: tuple) -> tuple[int, int]:
    """Plan, render and write one world's episodes; returns (written, skipped)."""
    out, split, index, n_episodes, cfg_dict = job
    config = GeneratorConfig(**cfg_dict)
    world = make_world(world_seed(config.seed, split, index), config.world)
    plans = plan_world(world, split=split, world_index=index, n_episodes=n_episodes, config=config)
    root = Path(out) / "episodes"
    todo = [
        p for p in plans if not (root / safe_episode_id(p.episode_id) / "episode.json").exists()
    ]
    if not todo:
        return 0, len(plans)
    renderer = Renderer(config=config.renderer_config())
    for plan in todo:
        pixels = renderer.render(world, plan.poses)  # (T, H, W, 3)
        episode = Episode(
            episode_id=plan.episode_id,
            pixels=pixels,
            pose=plan.poses,
            instructions=plan.instructions,
            split=plan.split,
            source="navworld",
            metadata=plan.metadata,
        )
        write_episode(out, episode, overwrite=True)
    return len(todo), len(plans) - len(todo)


def _jobs(out: Path, config: GeneratorConfig) -> list[tuple]:
    jobs = []
    per_world = config.episodes_per_world
    for split, n in config.split_sizes().items():
        for i in range(math.ceil(n / per_world)):
            jobs.append((str(out), split, i, min(per_world, n - i * per_world), config.to_dict()))
    return jobs


def generator_config_of(store: str | os.PathLike) -> GeneratorConfig | None:
    """The :class:`GeneratorConfig` a NavWorld store was generated with (None: not generated).

    What a tool needs to render more worlds like a run's own: the same camera
    (resolution, field of view, supersampling), worlds and expert, under another seed.
    """
    found = _saved_config(Path(store))
    return None if found is None else GeneratorConfig(**found)


def _saved_config(out: Path) -> dict | None:
    """The generator config (JSON) ``out``'s metadata holds (None: no NavWorld store there)."""
    meta = out / _META_FILE
    if not meta.exists():
        return None
    found = json.loads(meta.read_text()).get("config")
    if not isinstance(found, dict):
        raise ValueError(f"{meta}: expected a 'config' object, found {found!r}")
    return {"supersample": 1, **found}  # stores from before the option: one ray per pixel


def check_generated(out: str | os.PathLike, config: GeneratorConfig) -> None:
    """Raise :class:`~pijepa_trl.configuration.ReuseRefused` if ``out`` holds a NavWorld
    store generated with another ``config`` (what :func:`generate_dataset` refuses; callers
    check it before their other work)."""
    found = _saved_config(Path(out))
    asked = json.loads(json.dumps(config.to_dict()))
    if found is not None and found != asked:
        saved, wanted = flatten_json(found), flatten_json(asked)
        differ = [
            f"{k}: saved={saved.get(k)!r} asked={wanted.get(k)!r}"
            for k in sorted(set(saved) | set(wanted))
            if saved.get(k) != wanted.get(k)
        ]
        raise ReuseRefused(
            f"{out}: holds a NavWorld dataset made with another configuration "
            f"({'; '.join(differ)}); use a new --out folder"
        )


def check_generation_folder(out: str | os.PathLike, config: GeneratorConfig) -> None:
    """Raise :class:`~pijepa_trl.configuration.ReuseRefused` unless ``out`` is new, or a
    NavWorld store of ``config`` (to resume): never a store of other settings
    (:func:`check_generated`), nor one holding episodes NavWorld did not generate (an
    imported CAST or GNM store), which generated ones would be mixed into."""
    check_generated(out, config)
    out = Path(out)
    episodes = out / "episodes"
    has_episodes = episodes.is_dir() and any(episodes.iterdir())
    if not (out / _META_FILE).exists() and (has_episodes or (out / "import.json").exists()):
        raise ReuseRefused(
            f"{out}: holds an episode store that NavWorld did not generate (imported data); "
            "generated episodes go into a store of their own: use a new --out folder"
        )


def is_generated_store(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` holds a store that NavWorld generates (its ``navworld.json``)."""
    return (Path(folder) / _META_FILE).is_file()


def generate_dataset(
    out: str | os.PathLike,
    *,
    episodes: int = DEFAULT_EPISODES,
    seed: int = 0,
    resolution: int = 64,
    val_fraction: float = 0.1,
    workers: int | None = None,
    progress: bool = True,
    **options,
) -> dict:
    """Generate a NavWorld episode store at ``out`` (resumable; existing episodes are kept).

    Args:
        out: output folder (an episode store, see :mod:`pijepa_trl.data.episodes`).
        episodes: total number of episodes (train + val).
        seed: seed of everything; same seed, same bytes.
        resolution: image side in pixels (e.g. 64 or 128).
        val_fraction: share of episodes in the ``val`` split, from separate worlds.
        workers: processes rendering worlds in parallel (default: up to 2 CPUs; 1 = in-process).
        progress: show a tqdm bar.
        **options: further :class:`GeneratorConfig` fields (``group_size``, ``fov_deg``, ...).

    Returns:
        A summary dict: ``written``, ``skipped``, ``splits`` (episodes per split), ``worlds``, ``seconds``.
    """
    config = GeneratorConfig(
        episodes=episodes, seed=seed, resolution=resolution, val_fraction=val_fraction, **options
    )
    out = Path(out)
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    if workers < 1:
        raise ValueError(f"workers: expected >= 1, found {workers}")
    check_generated(out, config)
    jobs = _jobs(out, config)
    t0 = time.perf_counter()
    if _complete(out, config):  # a finished run: no world planned again to find its episodes
        return _summary(out, config, jobs, 0, config.episodes, t0)
    out.mkdir(parents=True, exist_ok=True)
    _init_store(out)  # store.json, before workers write episodes
    atomic_write_json(out / _META_FILE, {"format": _FORMAT, "config": config.to_dict()})
    written = skipped = 0
    bar = progress_bar(
        total=config.episodes, desc="navworld episodes", unit="ep", disable=not progress
    )
    try:
        if workers == 1 or len(jobs) == 1:
            results = map(_world_job, jobs)
            pool = None
        else:
            ctx = multiprocessing.get_context(
                "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
            )
            pool = ctx.Pool(min(workers, len(jobs)))
            results = pool.imap_unordered(_world_job, jobs)
        for w, s in results:
            written += w
            skipped += s
            bar.update(w + s)
        if pool is not None:
            pool.close()
            pool.join()
    finally:
        bar.close()
    meta = {"format": _FORMAT, "config": config.to_dict(), "complete": True}
    atomic_write_json(out / _META_FILE, meta)
    return _summary(out, config, jobs, written, skipped, t0)


def _complete(out: Path, config: GeneratorConfig) -> bool:
    """Whether ``out`` holds a finished run of ``config``: marked complete, every episode there.

    Otherwise every world is planned again to name its episodes, and the missing ones
    are written (18 s for 2048 episodes on 2 cores, measured).
    """
    meta = out / _META_FILE
    if not meta.exists() or not json.loads(meta.read_text()).get("complete"):
        return False
    return sum(1 for _ in (out / "episodes").glob("*/episode.json")) == config.episodes


def _summary(out: Path, config: GeneratorConfig, jobs, written: int, skipped: int, t0) -> dict:
    return {
        "out": str(out),
        "written": written,
        "skipped": skipped,
        "splits": config.split_sizes(),
        "worlds": len(jobs),
        "seconds": round(time.perf_counter() - t0, 2),
    }
