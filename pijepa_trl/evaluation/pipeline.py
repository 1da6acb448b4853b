"""The main job: data -> features -> world model + policy -> the paper's comparison.

:func:`run_plan_cast` is what ``examples/plan_cast.py`` runs. Every stage is
cached under ``config.out`` and skipped when its result is already there:

    out/data/                     episode store (NavWorld generated, or CAST/GNM imported)
    out/features/<encoder>/       feature cache (one per encoder)
    out/world_model/checkpoint.pt world model + its local-frame action statistics
    out/policy/checkpoint.pt      policy + its start-frame action statistics
    out/evaluation/               one result per evaluation unit, with its fingerprint
                                  (see :mod:`pijepa_trl.evaluation.jobs`)
    out/results.md, results.csv, trajectories.png, instruction_following.csv,
    out/closed_loop.csv, out/summary.json
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.data.episodes import EpisodeStore

FORMATS = ("navworld", "cast", "gnm", "store")
ENCODERS = {"navworld": "navworld", "dinov2": "dinov2_vits14", "vjepa2": "vjepa2_vitl"}


@dataclass
class Budget:
    """How much work each stage does (the defaults fit 15 minutes on 2 CPU cores)."""

    episodes: int = 512
    """NavWorld episodes to generate (train + val)."""
    wm_steps: int = 1400
    """World-model optimisation steps."""
    wm_rollout_steps: int = 8
    """K_roll of the world model's rollout loss (8 = the planning horizon H)."""
    wm_batch_size: int = 32
    """World-model batch size."""
    wm_width: int | None = None
    """World-model predictor width (None: ``PredictorConfig``'s embedded default)."""
    wm_depth: int | None = None
    """World-model predictor depth (None: ``PredictorConfig``'s embedded default)."""
    policy_steps: int = 1500
    """Policy optimisation steps."""
    policy_batch_size: int = 64
    """Policy batch size."""
    policy_model: dict = field(default_factory=dict)
    """Overrides of the policy's embedded preset (``PolicyTrainingConfig.model_overrides``)."""
    mppi: dict = field(default_factory=dict)
    """Overrides of the paper's MPPI hyper-parameters (``MPPIConfig`` fields)."""
    windows: int = 200
    """Open-loop evaluation windows (validation split)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Planner seeds per window."""
    closed_loop_episodes: int = 32
    """Closed-loop NavWorld tasks per method."""
    closed_loop_methods: tuple[str, ...] = ("Octo", "PiJEPA")
    """Methods driven closed loop (each replans every step; MPPI-based ones cost the most)."""
    latency_repeats: int = 10
    """Timed plans per method (after 2 warm-up plans)."""
    report_starts: int | None = None
    """Counterfactual starts of the instruction-following report (None: all)."""

    @classmethod
    def smoke(cls) -> Budget:
        """A tiny budget for tests: every stage runs, nothing is meaningful."""
        return cls(
            episodes=24,
            wm_steps=4,
            wm_batch_size=8,
            wm_width=16,
            wm_depth=1,
            policy_steps=4,
            policy_batch_size=8,
            policy_model={"transformer": {"dim": 16, "depth": 1, "heads": 2}},
            mppi={"num_samples": 8, "iterations": 2},
            windows=6,
            seeds=(0,),
            closed_loop_episodes=2,
            closed_loop_methods=("Octo", "MPPI", "Octo-WM", "PiJEPA"),
            latency_repeats=1,
            report_starts=6,
        )

    def __post_init__(self) -> None:
        for name in (
            "episodes",
            "wm_steps",
            "wm_rollout_steps",
            "wm_batch_size",
            "policy_steps",
            "policy_batch_size",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, found {getattr(self, name)}")
        if self.windows < 1 or not self.seeds:
            raise ValueError(
                f"windows and seeds: expected >= 1 and non-empty, found {self.windows}, {self.seeds}"
            )
        from pijepa_trl.evaluation.methods import METHODS

        unknown = sorted(set(self.closed_loop_methods) - set(METHODS))
        if unknown:
            raise ValueError(
                f"closed_loop_methods: unknown {unknown}; expected names from {METHODS}"
            )
        if self.closed_loop_episodes < 0 or self.latency_repeats < 1:
            raise ValueError(
                f"closed_loop_episodes >= 0 and latency_repeats >= 1 expected, found "
                f"{self.closed_loop_episodes}, {self.latency_repeats}"
            )


@dataclass
class PlanCastConfig:
    """What the main job runs on and where it writes."""

    out: str = "runs/plan_cast"
    """Output folder; every stage's result is cached under it."""
    data: str | None = None
    """Dataset folder (CAST root, GNM root or an episode store); None generates NavWorld."""
    format: str = "navworld"
    """``navworld`` (embedded), ``cast``, ``gnm`` or ``store`` (an existing episode store)."""
    encoder: str = "navworld"
    """World-model encoder: ``navworld``, ``dinov2``, ``vjepa2`` (or a full registry name)."""
    weights: str | None = None
    """Weights of the world-model encoder (file or Hugging Face folder)."""
    policy_encoder: str | None = None
    """Policy encoder (None: the world model's); a different one gives the cross-encoder setups."""
    policy_weights: str | None = None
    """Weights of the policy encoder."""
    text_encoder: str = "navworld"
    """Text encoder of the policy: ``navworld`` (embedded) or ``t5``."""
    text_weights: str | None = None
    """Local T5 folder."""
    image_size: int | None = None
    """Resize imported CAST/GNM frames to this square size (None keeps them)."""
    seed: int = 0
    """Seed of data generation, training and evaluation."""
    device: str = "cpu"
    """Device for encoding, training and planning."""
    parallel_training: bool = True
    """Train the world model and the policy at once, in two processes."""
    parallel_evaluation: bool = True
    """Run the evaluation units (open loop per method, closed loop, report) in two processes."""
    threads: int | None = 1
    """CPU threads for torch (None: torch's default). One thread is the fastest on small,
    shared CPUs: the models are small and extra threads mostly spin."""
    budget: Budget = field(default_factory=Budget)
    """Work per stage."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise ValueError(f"format: expected one of {FORMATS}, found {self.format!r}")
        if self.format != "navworld" and self.data is None:
            raise ValueError(f"format={self.format!r} needs --data PATH")
        if self.data is not None and not Path(self.data).exists():
            raise FileNotFoundError(f"data: {self.data} does not exist")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads: expected None or >= 1, found {self.threads}")

    @classmethod
    def from_run(cls, out: str | Path) -> PlanCastConfig:
        """The config a finished run in ``out`` used (from its ``summary.json``)."""
        path = Path(out) / "summary.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: expected the summary of a finished plan_cast run")
        saved = dict(json.loads(path.read_text())["config"])
        budget = dict(saved.pop("budget"))
        for name in ("seeds", "closed_loop_methods"):
            budget[name] = tuple(budget[name])
        fields = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in saved.items() if k in fields}
        return cls(**{**kwargs, "out": str(out), "budget": Budget(**budget)})

    @property
    def encoder_name(self) -> str:
        return ENCODERS.get(self.encoder, self.encoder)

    @property
    def policy_encoder_name(self) -> str:
        name = self.policy_encoder or self.encoder
        return ENCODERS.get(name, name)

    @property
    def cross_encoder(self) -> bool:
        return self.policy_encoder_name != self.encoder_name or (
            self.policy_encoder is not None and self.policy_weights != self.weights
        )


def _log(config: PlanCastConfig, message: str) -> None:
    if config.progress:
        print(f"[plan_cast] {message}", flush=True)


# --------------------------------------------------------------------------- stages


def prepare_store(config: PlanCastConfig) -> EpisodeStore:
    """The episode store: generated (NavWorld), imported (CAST/GNM) or given."""
    out = store_root(config)
    if config.format == "store":
        return EpisodeStore(out)
    if config.format == "navworld":
        from pijepa_trl.navworld import generate_dataset

        summary = generate_dataset(
            out, episodes=config.budget.episodes, seed=config.seed, progress=config.progress
        )
        _log(config, f"NavWorld data: {summary['written']} written, {summary['skipped']} cached")
        return EpisodeStore(out)
    size = (config.image_size, config.image_size) if config.image_size else None
    if config.format == "cast":
        from pijepa_trl.data.cast import CastConfig, import_cast

        report = import_cast(
            config.data, out, config=CastConfig(image_size=size), progress=config.progress
        )
    else:
        from pijepa_trl.data.gnm import GNMConfig, import_gnm

        report = import_gnm(
            config.data, out, config=GNMConfig(image_size=size), progress=config.progress
        )
    _log(config, f"imported {report.written} episodes ({report.skipped} already there)")
    return EpisodeStore(out)


def prepare_features(config: PlanCastConfig, store: EpisodeStore, name: str, weights):
    """Encode every frame once with encoder ``name``; returns (encoder, feature cache)."""
    from pijepa_trl.encoders import load_encoder
    from pijepa_trl.encoders.cache import encode_store

    encoder = load_encoder(name, weights, device=config.device)
    folder = Path(config.out) / "features" / name
    cache = encode_store(store, encoder, folder, progress=config.progress)
    return encoder, cache


def _predictor_config(config: PlanCastConfig, cache_dir: Path):
    from pijepa_trl.world_model import PredictorConfig

    n, d = _tokens_shape(cache_dir)
    sizes = {}
    if config.budget.wm_width is not None:
        sizes.update(width=config.budget.wm_width, action_hidden=config.budget.wm_width)
    if config.budget.wm_depth is not None:
        sizes.update(depth=config.budget.wm_depth)
    return PredictorConfig(num_tokens=n, token_dim=d, **sizes)


def train_world_model_stage(config: PlanCastConfig, store_root: Path, cache_dir: Path) -> None:
    """Train the world model into ``out/world_model`` unless a finished checkpoint is there."""
    from pijepa_trl.world_model import WorldModelLossConfig
    from pijepa_trl.world_model.train import train_world_model

    out = Path(config.out) / "world_model"
    if _finished(
        out / "checkpoint.pt", config.budget.wm_steps, _expected_settings(config, "world_model")
    ):
        return
    _set_threads(config)
    _log(config, "training the world model")
    predictor_config = _predictor_config(config, cache_dir)
    train_world_model(
        data=store_root,
        cache=cache_dir,
        predictor_config=predictor_config,
        loss_config=WorldModelLossConfig(
            context=predictor_config.window, rollout_steps=config.budget.wm_rollout_steps
        ),
        trainer_config=_trainer_config(
            config,
            steps=config.budget.wm_steps,
            batch_size=config.budget.wm_batch_size,
            lr=2e-3,
            out=out,
        ),
    )


def train_policy_stage(config: PlanCastConfig, store_root: Path, cache_dir: Path) -> None:
    """Train the policy into ``out/policy`` unless a finished checkpoint is there."""
    from pijepa_trl.encoders.cache import FeatureCache
    from pijepa_trl.policy.train import PolicyTrainingConfig, train_policy

    out = Path(config.out) / "policy"
    if _finished(
        out / "checkpoint.pt", config.budget.policy_steps, _expected_settings(config, "policy")
    ):
        return
    _set_threads(config)
    _log(config, "training the policy")
    store = EpisodeStore(store_root)
    train_policy(
        store=store,
        cache=FeatureCache(cache_dir, store=store),
        trainer_config=_trainer_config(
            config,
            steps=config.budget.policy_steps,
            batch_size=config.budget.policy_batch_size,
            lr=1e-3,
            out=out,
        ),
        config=PolicyTrainingConfig(
            text_encoder=config.text_encoder,
            text_weights=config.text_weights,
            model_overrides=dict(config.budget.policy_model),
        ),
    )


def train_stages(
    config: PlanCastConfig, store_root: Path, wm_cache: Path, policy_cache: Path
) -> None:
    """Train the world model and the policy, side by side in two processes when allowed.

    The two trainings are independent and each uses ``config.threads`` threads,
    so on a 2-core CPU running them at once halves the wall-clock time.
    """
    out = Path(config.out)
    jobs = [
        (fn, cache)
        for fn, cache, folder, steps in (
            (train_world_model_stage, wm_cache, "world_model", config.budget.wm_steps),
            (train_policy_stage, policy_cache, "policy", config.budget.policy_steps),
        )
        if not _finished(out / folder / "checkpoint.pt", steps, _expected_settings(config, folder))
    ]
    if not config.parallel_training or len(jobs) < 2:
        for fn, cache in jobs:
            fn(config, store_root, cache)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    context = multiprocessing.get_context("spawn")  # no forked torch state in the workers
    with ProcessPoolExecutor(max_workers=2, mp_context=context) as pool:
        futures = [pool.submit(fn, config, store_root, cache) for fn, cache in jobs]
        for future in futures:
            future.result()  # re-raises a worker's error here


def load_models(config: PlanCastConfig, wm_cache: Path, generator: torch.Generator):
    """(predictor, world-model normaliser, policy module) from the trained checkpoints."""
    from pijepa_trl.policy.train import load_policy
    from pijepa_trl.world_model.train import load_world_model

    out = Path(config.out)
    predictor, normalizer, _ = load_world_model(
        out / "world_model" / "checkpoint.pt",
        expected_config=_predictor_config(config, wm_cache),
        map_location=config.device,
    )
    policy = load_policy(
        out / "policy" / "checkpoint.pt", device=config.device, generator=generator
    )
    return predictor, normalizer, policy


def _set_threads(config: PlanCastConfig) -> None:
    if config.threads is not None:
        torch.set_num_threads(config.threads)


def _trainer_config(config: PlanCastConfig, *, steps: int, batch_size: int, lr: float, out: Path):
    """The shared trainer's settings for one stage: warm-up, checkpoints, logging under ``out``."""
    from pijepa_trl.training import TrainerConfig

    return TrainerConfig(
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        warmup_steps=min(100, steps // 10),
        out_dir=str(out),
        seed=config.seed,
        device=config.device,
        progress=config.progress,
        ckpt_every=500,
        exp_name=out.name,
    )


def _tokens_shape(cache_dir: Path) -> tuple[int, int]:
    from pijepa_trl.encoders.cache import FeatureCache

    return tuple(FeatureCache(cache_dir).tokens_shape)


def _finished(checkpoint: Path, steps: int, expected: dict | None = None) -> bool:
    """True when ``checkpoint`` holds a run that reached ``steps``.

    ``expected`` maps dotted paths in the checkpoint (``"trainer_config.batch_size"``)
    to the values this budget asks for. A checkpoint trained otherwise is
    neither reused nor overwritten: the error names the differences.
    """
    if not checkpoint.exists():
        return False
    # mmap: only the small entries read below are loaded, not the weights and optimiser state
    state = torch.load(checkpoint, map_location="cpu", weights_only=False, mmap=True)
    differ = []
    for dotted, want in (expected or {}).items():
        found = state
        for part in dotted.split("."):
            found = found.get(part) if isinstance(found, dict) else None
        if found != want:
            differ.append(f"{dotted}: checkpoint={found!r} asked={want!r}")
    if differ:
        raise ValueError(
            f"{checkpoint} was trained with other settings ({'; '.join(differ)}); "
            "use another --out, or delete that folder to retrain"
        )
    return int(state.get("step", 0)) >= steps


def _expected_settings(config: PlanCastConfig, stage: str) -> dict:
    """The settings a reusable checkpoint of ``stage`` must have been trained with."""
    budget = config.budget
    if stage == "world_model":
        return {
            "trainer_config.batch_size": budget.wm_batch_size,
            "extras.loss_config.rollout_steps": budget.wm_rollout_steps,
        }
    return {"trainer_config.batch_size": budget.policy_batch_size}


# --------------------------------------------------------------------------- evaluation


def run_plan_cast(config: PlanCastConfig) -> dict:
    """Run (or resume) the whole job and write its reports; returns the summary dict."""
    from pijepa_trl.evaluation.jobs import EvaluationContext, evaluation_units, run_units
    from pijepa_trl.evaluation.latency import measure_latency
    from pijepa_trl.evaluation.methods import METHODS
    from pijepa_trl.evaluation.open_loop import OpenLoopResult
    from pijepa_trl.evaluation.report import write_reports

    _set_threads(config)
    t0 = time.perf_counter()
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    store = prepare_store(config)
    wm_encoder, _ = prepare_features(config, store, config.encoder_name, config.weights)
    policy_encoder = wm_encoder
    if config.cross_encoder:
        policy_encoder, _ = prepare_features(
            config, store, config.policy_encoder_name, config.policy_weights
        )
    stage_times = {"data_and_features_s": time.perf_counter() - t0}

    t = time.perf_counter()
    features = Path(config.out) / "features"
    train_stages(
        config, store.root, features / config.encoder_name, features / config.policy_encoder_name
    )
    stage_times["training_s"] = time.perf_counter() - t

    # Evaluation units (open loop per method, closed loop, the policy report): cached, in parallel.
    t = time.perf_counter()
    context = EvaluationContext(config)
    context.wm_encoder = wm_encoder  # reuse the encoder loaded above (cached_property slot)
    units = evaluation_units(config, navworld=config.format == "navworld" or _is_navworld(store))
    batch = context.open_loop_batch
    _log(
        config,
        f"evaluation: {len(batch.windows)} windows x {len(config.budget.seeds)} seeds open loop"
        + (", closed loop and the policy report" if len(units) > 4 else ""),
    )
    results = run_units(
        context,
        units,
        processes=2 if config.parallel_evaluation else 1,
        progress=config.progress,
    )
    open_loop = OpenLoopResult.from_poses(
        {name: results["open_loop", name] for name in METHODS},  # the paper's order
        batch.gt_poses,
    )
    stage_times["evaluation_s"] = time.perf_counter() - t

    # Latency of one plan, the whole pipeline (encoding both frames included), after warm-up.
    t = time.perf_counter()
    windows = batch.windows
    one = batch.observations[:1].clone().to(config.device)
    frames = torch.from_numpy(
        store.frames(int(windows[0, 0]), int(windows[0, 1]), int(windows[0, 1]) + 2)
    )  # on the host, like camera frames: the encoder's timed call moves them

    def encode() -> None:
        with torch.no_grad():
            wm_encoder(TensorDict({keys.PIXELS: frames}, [2]))
            if config.cross_encoder:
                policy_encoder(TensorDict({keys.PIXELS: frames}, [2]))

    methods, timed_policy = context.methods
    latency = measure_latency(
        methods,
        one,
        encode=encode,
        timed_policy=timed_policy,
        generator=context.generator,
        repeats=config.budget.latency_repeats,
        device=config.device,
    )
    stage_times["latency_s"] = time.perf_counter() - t
    stage_times["total_s"] = time.perf_counter() - t0

    extra = {}
    if ("instruction_following", "policy") in results:
        extra["instruction_following"] = results["instruction_following", "policy"]
    closed = {name: r for (kind, name), r in results.items() if kind == "closed_loop"}
    if closed:
        extra["closed_loop"] = {
            name: closed[name].summary(generator=torch.Generator().manual_seed(0))
            for name in methods
            if name in closed
        }
    return write_reports(
        out,
        open_loop=open_loop,
        batch=batch,
        latency=latency,
        extra=extra,
        stage_times=stage_times,
        config=config,
    )


def store_root(config: PlanCastConfig) -> Path:
    """Where the job's episode store lives (``--data`` itself for ``format="store"``)."""
    return Path(config.data) if config.format == "store" else Path(config.out) / "data"


def _is_navworld(store: EpisodeStore) -> bool:
    return len(store) > 0 and store.info(0).get("source") == "navworld"


def config_dict(config: PlanCastConfig) -> dict:
    """The config as plain JSON data."""
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


__all__ = [
    "Budget",
    "PlanCastConfig",
    "config_dict",
    "prepare_features",
    "load_models",
    "prepare_store",
    "store_root",
    "train_policy_stage",
    "train_stages",
    "train_world_model_stage",
    "run_plan_cast",
]
