"""Tuning worlds: NavWorld episodes of another generator seed, rendered like a run's own store.

The main job's departures from the paper are chosen on these worlds, never on the
run's validation split (``examples/tune_planner.py`` for the planners,
``examples/tune_policy.py`` for the policy). Both keep the tuning store and its
features under the run's folder, ``OUT/tuning/seed-<seed>/episodes-<N>/``, so calls
of either script with the same worlds and size share them. (The size is in the path:
the scripts' defaults differ, 256 episodes for the planners and 2048 for the policy,
and a store of one size is never rewritten to the other.)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pijepa_trl.configuration import check_output_file, check_threads
from pijepa_trl.encoders import load_encoder
from pijepa_trl.encoders.cache import FeatureCache, encode_store
from pijepa_trl.evaluation.config import PlanCastConfig
from pijepa_trl.navworld import generate_dataset, generator_config_of


def tuning_root(out: Path, *, seed: int, episodes: int) -> Path:
    """The folder of a run's tuning store of ``episodes`` episodes of generator seed ``seed``
    (its ``data`` and ``features``)."""
    return Path(out) / "tuning" / f"seed-{seed}" / f"episodes-{episodes}"


def tuning_store(
    out: Path, *, seed: int, episodes: int, progress: bool, like: Path | None = None
) -> Path:
    """NavWorld episodes of generator seed ``seed`` under :func:`tuning_root`'s ``data``,
    generated like the store ``like`` (its camera, worlds and expert) when that is a
    NavWorld store: a run on a wide camera is tuned on frames of that camera.

    Generation resumes: episodes already there are kept."""
    root = tuning_root(out, seed=seed, episodes=episodes) / "data"
    made_like = generator_config_of(like) if like is not None else None
    options = {} if made_like is None else made_like.to_dict()
    options.update(episodes=episodes, seed=seed)
    generate_dataset(root, progress=progress, **options)
    return root


def tuning_features(
    store_root: Path, run_features: Path, *, name: str, progress: bool
) -> FeatureCache:
    """The tuning store encoded with the encoder of a run's feature cache ``run_features``
    (the frozen encoder its models were trained on), cached beside the store under
    ``features/<name>`` (the encoder's registry name)."""
    spec = FeatureCache(run_features).encoder
    encoder = load_encoder(spec["name"], spec.get("weights"), **spec.get("options", {}))
    features_dir = Path(store_root).parent / "features" / name
    return encode_store(store_root, encoder, features_dir, progress=progress)


def add_tuning_arguments(parser: argparse.ArgumentParser, *, episodes: int) -> None:
    """The options every tuning script shares: the run, the tuning worlds, threads, progress."""
    parser.add_argument(
        "--out", default="runs/plan_cast", help="a finished plan_cast.py output folder"
    )
    parser.add_argument(
        "--tuning-seed", type=int, default=7, help="NavWorld generator seed of the tuning worlds"
    )
    parser.add_argument(
        "--episodes", type=int, default=episodes, help="tuning episodes to generate"
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--no-progress", dest="progress", action="store_false")


def check_tuning_run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Path:
    """``args.out`` as a path, after the checks that need no run config: a finished run
    (its ``config.json``) and at least 2 tuning episodes (one per split)."""
    out = Path(args.out)
    if not (out / "config.json").is_file():
        parser.error(f"{out}: expected a finished plan_cast run (config.json), found none")
    if args.episodes < 2:
        parser.error(f"--episodes: expected >= 2, found {args.episodes}")
    if args.tuning_seed < 0:
        parser.error(f"--tuning-seed: expected a generator seed >= 0, found {args.tuning_seed}")
    try:
        check_threads(args.threads, "--threads")
        check_output_file(getattr(args, "json", None), "--json")
    except ValueError as e:
        parser.error(str(e))
    return out


def tuning_run_config(parser: argparse.ArgumentParser, args: argparse.Namespace) -> PlanCastConfig:
    """The run's :class:`PlanCastConfig`, refusing tuning worlds that are the run's own."""
    config = PlanCastConfig.from_run(Path(args.out))
    if args.tuning_seed == config.seed:
        parser.error(
            f"--tuning-seed {args.tuning_seed} is the run's own seed: its worlds are the run's"
        )
    return config
