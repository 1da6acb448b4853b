"""Tuning worlds: NavWorld episodes of another generator seed, rendered like a run's own store.

The main job's departures from the paper are chosen on these worlds, never on the
run's validation split (``examples/tune_planner.py`` for the planners,
``examples/tune_policy.py`` for the policy). Both keep the tuning store and its
features under the run's folder, ``OUT/tuning/seed-<seed>/``, so the two scripts
and later calls share them.
"""

from __future__ import annotations

from pathlib import Path

from pijepa_trl.encoders import load_encoder
from pijepa_trl.encoders.cache import FeatureCache, encode_store
from pijepa_trl.navworld import generate_dataset, generator_config_of


def tuning_store(
    out: Path, *, seed: int, episodes: int, progress: bool, like: Path | None = None
) -> Path:
    """NavWorld episodes of generator seed ``seed`` under ``out/tuning/seed-<seed>/data``,
    generated like the store ``like`` (its camera, worlds and expert) when that is a
    NavWorld store: a run on a wide camera is tuned on frames of that camera.

    Generation resumes: episodes already there are kept."""
    root = Path(out) / "tuning" / f"seed-{seed}" / "data"
    made_like = generator_config_of(like) if like is not None else None
    options = {} if made_like is None else made_like.to_dict()
    options.update(episodes=episodes, seed=seed)
    generate_dataset(root, progress=progress, **options)
    return root


def tuning_features(
    store_root: Path, run_features: Path, *, progress: bool, name: str | None = None
) -> FeatureCache:
    """The tuning store encoded with the encoder of a run's feature cache ``run_features``
    (the frozen encoder its models were trained on), cached beside the store under
    ``features/<name>`` (default: the run cache's folder name)."""
    spec = FeatureCache(run_features).encoder
    encoder = load_encoder(spec["name"], spec.get("weights"), **spec.get("options", {}))
    features_dir = Path(store_root).parent / "features" / (name or Path(run_features).name)
    return encode_store(store_root, encoder, features_dir, progress=progress)
