"""The main job's stages: data, features, the two trainings, loading the trained models.

A stage is a function of the job's config (:class:`~pijepa_trl.evaluation.config.PlanCastConfig`)
and its :class:`~pijepa_trl.evaluation.layout.RunLayout`. Each is skipped when
its result is already there; whether a finished training may be reused is
decided by :func:`pijepa_trl.configuration.check_reuse` alone (the saved,
resolved config against the requested one; a refusal names the fields that
differ). The two trainings are :class:`~pijepa_trl.evaluation.graph.Task` objects
(:func:`training_tasks`) of the main job's graph. See ``docs/architecture.md``.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import torch

from pijepa_trl.configuration import ReuseRefused, check_reuse
from pijepa_trl.data.cast import import_cast
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.gnm import import_gnm
from pijepa_trl.data.sources import check_import_source, check_resumed_import
from pijepa_trl.data.windows import fit_action_normalizer, require_windows
from pijepa_trl.encoders import load_encoder
from pijepa_trl.encoders.cache import FeatureCache, encode_store
from pijepa_trl.evaluation.config import PlanCastConfig
from pijepa_trl.evaluation.graph import Task, run_graph
from pijepa_trl.evaluation.layout import RunLayout
from pijepa_trl.navworld import GeneratorConfig, check_generated, generate_dataset
from pijepa_trl.policy.diffusion import Variance
from pijepa_trl.policy.train import CHECKPOINT_KIND as POLICY
from pijepa_trl.policy.train import load_policy, train_policy
from pijepa_trl.training.checkpoint import safe_torch_load
from pijepa_trl.world_model.train import CHECKPOINT_KIND as WORLD_MODEL
from pijepa_trl.world_model.train import load_world_model, train_world_model


def log(config, message: str) -> None:
    """One progress line of the job (silent with ``progress=False``)."""
    if config.progress:
        print(f"[plan_cast] {message}", flush=True)


def set_threads(threads: int | None) -> None:
    if threads is not None:
        torch.set_num_threads(threads)


def machine_cores() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@contextmanager
def torch_threads(threads: int | None):
    """Run a block with ``threads`` torch threads (None: unchanged), then restore the count."""
    before = torch.get_num_threads()
    set_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# --------------------------------------------------------------------------- data


def navworld_generator(config: PlanCastConfig) -> GeneratorConfig:
    """The NavWorld generation of the main job's store: its budget's episodes, its seed and
    its camera."""
    options = config.navworld.generator_options()
    return GeneratorConfig(episodes=config.budget.episodes, seed=config.seed, **options)


def prepare_store(config: PlanCastConfig, layout: RunLayout) -> EpisodeStore:
    """The episode store: generated (NavWorld), imported (CAST/GNM) or given."""
    out = layout.store
    if config.data_format == "store":
        return EpisodeStore(out)
    if config.data_format == "navworld":
        summary = generate_dataset(
            out, progress=config.progress, **navworld_generator(config).to_dict()
        )
        log(config, f"NavWorld data: {summary['written']} written, {summary['skipped']} cached")
        return EpisodeStore(out)
    if config.data_format == "cast":
        report = import_cast(
            config.data, out, config=config.import_config(), progress=config.progress
        )
    else:
        report = import_gnm(
            config.data, out, config=config.import_config(), progress=config.progress
        )
    log(config, f"imported {report.written} episodes ({report.skipped} already there)")
    return EpisodeStore(out)


def prepare_features(
    store: EpisodeStore,
    name: str,
    weights,
    folder: Path,
    *,
    device: str = "cpu",
    options: dict | None = None,
    progress: bool = True,
    threads: int | None = None,
):
    """Encode every frame once with encoder ``name`` into ``folder``; (encoder, feature cache).

    ``threads``: torch threads while encoding (None: the current count). The main
    job's encoding runs alone, so it takes every core; the embedded encoders'
    latents are the same to the bit with 1 or 2 threads (tested).
    """
    encoder = load_encoder(name, weights, device=device, **(options or {}))
    with torch_threads(threads):
        cache = encode_store(store, encoder, folder, progress=progress)
    return encoder, cache


# --------------------------------------------------------------------------- training


def training_done(folder: Path, kind: str, config) -> bool:
    """Whether the training in ``folder`` is finished with exactly ``config`` (else train/resume).

    Raises :class:`~pijepa_trl.configuration.ReuseRefused` when the folder
    holds a run of other settings (never rewritten), or a checkpoint with no
    saved config (written before configs were saved: its settings are unknown).
    """
    checkpoint = folder / "checkpoint.pt"
    if not check_reuse(folder, {kind: config}, what=f"the {kind.replace('_', ' ')} training"):
        if checkpoint.exists():
            raise ReuseRefused(
                f"{checkpoint} has no saved config.json (an older run): its settings cannot be "
                "checked; use another output folder, or delete that one to train again"
            )
        return False
    if not checkpoint.exists():
        return False  # started, not checkpointed yet: the trainer starts over
    # mmap: only the step is read, not the weights and optimiser state
    state = safe_torch_load(checkpoint, map_location="cpu", mmap=True)
    return int(state.get("step", 0)) >= config.trainer.steps


def resolved_world_model_config(config: PlanCastConfig, layout: RunLayout):
    """The world-model training config with its token shape from the feature cache."""
    return config.world_model.resolve(FeatureCache(layout.features(config.encoder_name)))


def train_world_model_stage(config: PlanCastConfig, layout: RunLayout) -> None:
    """Train the world model into ``layout.world_model_dir`` unless it is finished."""
    wm = resolved_world_model_config(config, layout)
    if training_done(layout.world_model_dir, WORLD_MODEL, wm):
        return
    set_threads(config.threads)
    log(config, "training the world model")
    store = EpisodeStore(layout.store)
    train_world_model(
        store=store,
        features=FeatureCache(layout.features(config.encoder_name), store=store),
        config=wm,
    )


def train_policy_stage(config: PlanCastConfig, layout: RunLayout) -> None:
    """Train the policy into ``layout.policy_dir`` unless it is finished."""
    if training_done(layout.policy_dir, POLICY, config.policy):
        return
    set_threads(config.threads)
    log(config, "training the policy")
    store = EpisodeStore(layout.store)
    train_policy(
        store=store,
        features=FeatureCache(layout.features(config.policy_encoder_name), store=store),
        config=config.policy,
    )


#: Graph task name of each training (the evaluation units that load a model wait for it).
TRAINING_TASKS = {WORLD_MODEL: "train world_model", POLICY: "train policy"}
#: Seconds of each training at its reference size, one torch thread on the 2-core reference
#: CPU (the default run, 2048 episodes: 2150 steps x 32 windows of the rollout loss at
#: 300 samples/s with the 2-block predictor, 1500 steps x 64 windows at 440 samples/s; README).
TRAINING_COST = {WORLD_MODEL: 236.0, POLICY: 218.0}
_TRAINING_COST_AT = {WORLD_MODEL: 2150 * 32, POLICY: 1500 * 64}


def training_cost(kind: str, trainer) -> float:
    """Estimated seconds of a training: :data:`TRAINING_COST` scaled by steps x batch size."""
    return TRAINING_COST[kind] * trainer.steps * trainer.batch_size / _TRAINING_COST_AT[kind]


def training_tasks(config: PlanCastConfig, layout: RunLayout) -> list[Task]:
    """The graph tasks of the trainings still to run (none when both are finished).

    Both reuse checks run here, so a refusal comes before any training.
    """
    wm = resolved_world_model_config(config, layout)
    tasks = []
    for kind, fn, resolved in (
        (WORLD_MODEL, train_world_model_stage, wm),
        (POLICY, train_policy_stage, config.policy),
    ):
        folder = layout.world_model_dir if kind == WORLD_MODEL else layout.policy_dir
        if not training_done(folder, kind, resolved):
            cost = training_cost(kind, resolved.trainer)
            tasks.append(Task(TRAINING_TASKS[kind], fn, (config, layout), cost=cost))
    return tasks


def check_run_folder(config: PlanCastConfig, layout: RunLayout) -> None:
    """The main job's refusals that need no work, checked before any.

    Raises :class:`~pijepa_trl.configuration.ReuseRefused` when ``layout`` holds a
    generated NavWorld store, or a training (finished or started), of other settings
    than ``config``'s: the stages would refuse them later, after minutes of the others'
    work. (A world-model training is checked here when its feature cache exists: its
    settings include the cache's token shape; otherwise before training, as ever.)
    """
    if config.data_format == "navworld":
        check_generated(layout.store, navworld_generator(config))
        check_generated_windows(config)
    if config.data_format in ("cast", "gnm"):  # the source's listing, before importing it
        check_import_source(config.data_format, config.data)
        # a resumed import would keep the stored frames under the new settings' name
        check_resumed_import(
            config.data_format,
            config.data,
            layout.store,
            config.import_config(),
            remedy="use another output folder, or delete that one to import again",
        )
    if config.data_format == "store":  # imports are checked once imported
        check_store_windows(config, EpisodeStore(layout.store))
    check_run_data(config, layout)
    training_done(layout.policy_dir, POLICY, config.policy)
    if (layout.features(config.encoder_name) / "cache.json").is_file():
        training_done(
            layout.world_model_dir, WORLD_MODEL, resolved_world_model_config(config, layout)
        )


def _saved_source(layout: RunLayout) -> tuple[str, str | None] | None:
    """(format, data) of the run the folder holds (None: no saved main-job config)."""
    try:
        saved = json.loads(layout.config.read_text()).get("plan")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(saved, dict):
        return None
    data = saved.get("data")
    return saved.get("format") or ("navworld" if data is None else "store"), data


def _same_folder(saved: str, asked: str) -> bool:
    """Whether a run's recorded source folder is ``asked`` (a relative path recorded from
    another working folder cannot be told apart: it passes)."""
    a, b = Path(saved), Path(asked)
    if a.exists() and b.exists():
        return os.path.samefile(a, b)
    return a.resolve() == b.resolve() or not a.is_absolute()


def check_run_data(config: PlanCastConfig, layout: RunLayout) -> None:
    """Raise :class:`~pijepa_trl.configuration.ReuseRefused` when the folder's trainings were
    made from other data than ``config``'s. Every stage checks its own settings, none the
    data: the run's features would be encoded again from the new store, its models (trained
    on the old one) kept, and its results written over with an evaluation of the two mixed.

    Another format, or another CAST / GNM source folder, is other data. An episode store is
    compared by content (the run's feature caches against its episodes), so a store that
    moved is still the same one.
    """
    if not (layout.world_model_checkpoint.is_file() or layout.policy_checkpoint.is_file()):
        return  # nothing made from the data yet: its features are encoded again if needed
    refuse = f"; use another output folder, or delete {layout.root} to run it again on this data"
    saved = _saved_source(layout)
    if saved is not None and saved[0] != config.data_format:
        raise ReuseRefused(
            f"out: {layout.root} holds a run made from {saved[0]} data "
            f"({saved[1] or 'generated'}), not {config.data_format}{refuse}"
        )
    imported = config.data_format in ("cast", "gnm") and saved is not None and saved[1]
    if imported and not _same_folder(saved[1], config.data):
        raise ReuseRefused(f"out: {layout.root} holds a run made from {saved[1]}{refuse}")
    if config.data_format != "store":
        return  # a generated store: check_generated compares its settings
    store = EpisodeStore(layout.store)
    for name in dict.fromkeys((config.encoder_name, config.policy_encoder_name)):
        folder = layout.features(name)
        if (folder / "cache.json").is_file():
            problem = FeatureCache(folder).misalignment(store)
            if problem is not None:
                raise ReuseRefused(
                    f"out: {layout.root} holds a run trained on another store than "
                    f"{config.data} (its feature cache {folder}: {problem}){refuse}"
                )


def check_store_windows(config: PlanCastConfig, store: EpisodeStore) -> None:
    """``ValueError`` unless ``store`` holds windows as long as the stages read
    (:meth:`PlanCastConfig.windows_read`). Checked before any work: episodes too short
    for them would otherwise fail the training only after every frame was encoded."""
    require_windows(store, config.windows_read())


def check_generated_windows(config: PlanCastConfig) -> None:
    """``ValueError`` unless the NavWorld episodes the main job generates are as long as the
    windows its stages read: every episode has the generator's ``episode_frames``, known
    before a frame is rendered."""
    frames = navworld_generator(config).episode_frames
    for need in config.windows_read():
        if need.length > frames:
            raise ValueError(
                f"{need.reader} reads windows of {need.length} frames (context "
                f"{need.context} + {need.horizon} steps), found generated NavWorld episodes "
                f"of {frames} frames; ask for shorter windows"
            )


def train_stages(config: PlanCastConfig, layout: RunLayout) -> None:
    """Train the world model and the policy, side by side in two processes when allowed.

    The two trainings are independent and each uses ``config.threads`` threads,
    so on a 2-core CPU running them at once halves the wall-clock time. Both
    reuse checks run here first, so a refusal comes before any training. (The
    main job runs them in its one graph with the evaluation units instead.)
    """
    processes = 2 if config.parallel_training else 1
    run_graph(training_tasks(config, layout), processes=processes)


# --------------------------------------------------------------------------- loading


def load_models(
    layout: RunLayout,
    *,
    device: str,
    generator: torch.Generator,
    variance: Variance = "beta",
    guidance: float = 1.0,
):
    """(predictor, world-model normaliser, policy module) from the run's checkpoints; the
    policy samples with the DDPM ``variance`` (``Budget.policy_variance``) and the
    classifier-free ``guidance`` weight (``Budget.policy_guidance``)."""
    predictor = load_world_model(layout.world_model_checkpoint, map_location=device)
    normalizer = predictor.normalizer
    policy = load_policy(
        layout.policy_checkpoint,
        device=device,
        variance=variance,
        guidance=guidance,
        generator=generator,
    )
    return predictor, normalizer, policy


class WorldModelInterface(NamedTuple):
    """What the units that do not run the world model read of it.

    Octo and the policy prior plan in the world model's action space and its
    context: the policy-only units need these, not its weights, so they can
    run while the world model trains.
    """

    window: int
    """Context frames of the predictor (``PredictorConfig.window``)."""
    normalizer: dict
    """State of its local-frame action normaliser (``BoundsNormalizer.state_dict()``)."""


def world_model_interface_of_checkpoint(path: Path) -> WorldModelInterface:
    """The interface of a trained world model, read from its checkpoint (weights not loaded)."""
    state = safe_torch_load(path, map_location="cpu", mmap=True)
    extras = state.get("extras", {})
    normalizer = extras["normalizer"] if "normalizer" in extras else extras["action_normalizer"]
    return WorldModelInterface(int(state["model_config"]["window"]), normalizer)


def world_model_interface(config: PlanCastConfig, layout: RunLayout) -> WorldModelInterface:
    """The world model's interface before (or without) its training.

    From the checkpoint when the training is finished; else its window from
    the config and its normaliser fitted as :func:`~pijepa_trl.world_model.train.train_world_model`
    fits it (local frame, train split). The units that load the world model
    check that its checkpoint agrees.
    """
    wm = resolved_world_model_config(config, layout)
    if training_done(layout.world_model_dir, WORLD_MODEL, wm):
        return world_model_interface_of_checkpoint(layout.world_model_checkpoint)
    normalizer = fit_action_normalizer(EpisodeStore(layout.store), frame="local", split="train")
    return WorldModelInterface(int(wm.predictor.window), normalizer.state_dict())


__all__ = [
    "TRAINING_TASKS",
    "WorldModelInterface",
    "load_models",
    "log",
    "prepare_features",
    "prepare_store",
    "resolved_world_model_config",
    "set_threads",
    "train_policy_stage",
    "train_stages",
    "train_world_model_stage",
    "training_cost",
    "training_done",
    "training_tasks",
    "world_model_interface",
    "world_model_interface_of_checkpoint",
]
