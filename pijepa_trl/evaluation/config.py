"""Configuration of the main job (``pijepa plan``) and of ``pijepa evaluate``: one source each.

Every setting of a run is a field of :class:`PlanCastConfig` (nested:
data import, the world-model and policy training runs, the evaluation
:class:`Budget`). The command lines are generated from these dataclasses by
:mod:`pijepa_trl.configuration`, so defaults exist here and in the nested
configs only, once. See ``docs/architecture.md``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from pijepa_trl.configuration import POSITIONAL, RUNTIME, check_device, check_threads, from_dict
from pijepa_trl.data.cast import CastConfig
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.gnm import GNMConfig
from pijepa_trl.data.windows import WindowNeed, require_windows
from pijepa_trl.encoders import DEFAULT_ENCODER, check_weights
from pijepa_trl.encoders.cache import FeatureCache
from pijepa_trl.encoders.registry import SHORT_NAMES, check_encoder_name, registry_name
from pijepa_trl.evaluation.cases import OPEN_LOOP_CASES
from pijepa_trl.evaluation.methods import METHODS
from pijepa_trl.evaluation.open_loop import check_planning_seed
from pijepa_trl.evaluation.pooled import (
    check_pool_reference,
    check_pool_settings,
    read_run_config,
    settings_differences,
)
from pijepa_trl.navworld import ExpertConfig, RendererConfig
from pijepa_trl.planners import MPPIConfig
from pijepa_trl.policy.diffusion import Variance, check_guidance_weight, check_variance
from pijepa_trl.policy.train import PolicyTrainingConfig
from pijepa_trl.training import TrainerConfig
from pijepa_trl.training.checkpoint import (
    check_checkpoint,
    checkpoint_encoder_spec,
    checkpoint_model_config,
)
from pijepa_trl.world_model.config import PredictorConfig
from pijepa_trl.world_model.env import PLAN_COSTS, PlanCost
from pijepa_trl.world_model.train import WorldModelTrainingConfig

FORMATS = ("navworld", "cast", "gnm", "store")
#: Short encoder names of the command line -> registry names.
ENCODERS = SHORT_NAMES
#: The main job's departures from the paper's MPPI settings, chosen on tuning worlds of
#: another generator seed with ``examples/tune_planner.py`` (never the validation
#: windows; the measurement is in docs/results.md): keep the policy's own samples among the
#: candidates (TD-MPC2), let the policy's spread set the search width (sigma clamped to
#: [0.01, 1] instead of [0.01, 0.05]), and sample only headings the robot can do.
MAIN_JOB_MPPI = {"keep_prior_samples": True, "std_max": 1.0, "heading_on_circle": True}
#: The closed loop's further departures, chosen on the same tuning worlds (README, "The
#: main job's departures from the paper"): keep the previous control step's plan, one step
#: on, among the candidates (MPC's warm start, beside the policy's samples; PiJEPA 0.729 ->
#: 0.771 on 96 failing tasks), and where the policy's samples disagree (spread >= 0.15: walls
#: and landmarks, never the easy behaviours there) draw half of each iteration's candidates
#: from an exploring Gaussian that starts at Default MPPI's (0.971 -> 0.977 on 384 tasks,
#: walls 0.60 / 0.71 -> 0.80 / 0.64, every easy behaviour still 1.00); and execute the
#: lowest-cost candidate instead of drawing one of the K elites, which at the paper's
#: temperature are drawn uniformly (w_k 0.25-0.26 each in 512 closed-loop plans; 0.977 ->
#: 0.982 on the 384 tasks, 0.631 -> 0.663 on 160 wall tasks).
MAIN_JOB_CLOSED_LOOP_MPPI = {
    "keep_previous_plan": True,
    "explore_fraction": 0.5,
    "explore_min_sample_std": 0.15,
    "selection": "best",
}
#: Default MPPI's own departures, chosen on the same tuning worlds (README, "The main job's
#: departures from the paper"; ATE XY Final 0.453 -> 0.417 m with the noise, -> 0.396 m with
#: the plan too, while PiJEPA was 0.205 m with white noise and 0.210 m with coloured): sampling
#: noise correlated along the plan (iCEM), so that a search with no policy to start from tries
#: smooth paths rather than jitter, and the plan returned as the weighted mean of its elites
#: rather than one elite drawn from 4, which averages out the noise of a broad search. With no
#: policy to start from it also searches 4 times as wide: 128 candidates per iteration and 16
#: elites where PiJEPA has 32 and 4 (tuning worlds of seeds 7 and 21, 200 windows x 3 seeds:
#: 0.367 -> 0.307 m and 0.393 -> 0.322 m; docs/results.md). It does not take the closed loop's
#: exploring Gaussian: its own is that search already.
MAIN_JOB_DEFAULT_MPPI = {
    "noise_beta": 2.0,
    "selection": "mean",
    "num_samples": 128,
    "num_elites": 16,
    "explore_fraction": 0.0,
}


@dataclass
class Budget:
    """How much evaluation work the job does (training sizes are in the nested training configs).

    The defaults fit the main job in under 10 minutes on 2 CPU cores when the shared host
    runs at its usual speed (measured: 9 min 00 s, 9 min 25 s and 9 min 43 s; 10 min 38 s in a slow
    hour; with Default MPPI's 128 candidates, 6 min 59 s to 8 min 43 s for seeds 11-18 on an
    AMD EPYC in a slow hour; README "Results on the embedded default").
    """

    episodes: int = 2048
    """NavWorld episodes to generate (train + val). 2048 rather than 512: the world model's
    8-step error relative to copying the last frame fell from 0.65 to 0.50 on tuning worlds
    (README, "The main job's departures from the paper")."""
    mppi: dict = field(default_factory=lambda: dict(MAIN_JOB_MPPI))
    """Overrides of the paper's MPPI hyper-parameters (``MPPIConfig`` fields), as JSON
    (``{}``: the paper's own; the default is :data:`MAIN_JOB_MPPI`)."""
    windows: int = 200
    """Open-loop evaluation windows (validation split)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Planner seeds per window (integers in [0, 2**16): each batch of windows is seeded from
    its planning seed and its index, ``open_loop.chunk_seed``)."""
    closed_loop_episodes: int = 128
    """Closed-loop NavWorld tasks per method."""
    closed_loop_methods: tuple[str, ...] = ("Octo", "PiJEPA")
    """Methods driven closed loop (each replans every step; MPPI-based ones cost the most)."""
    closed_loop_plan_cost: PlanCost = "min"
    """How the world model scores candidates in the closed loop (``JEPAWorldModelEnv``'s
    ``plan_cost``): "min", the smallest latent distance to the goal over the plan's H
    frames (a task succeeds when the robot reaches the goal at any step), or "terminal",
    the paper's cost at the H-th frame, which the open loop always uses. On tuning worlds
    (``examples/closed_loop_ceiling.py``, README "What limits planning") "min" succeeded
    at least as often as "terminal" in every row, by 0.03 to 0.05 with the world model
    and 0.03 to 0.13 with true latents or poses."""
    closed_loop_mppi: dict = field(default_factory=lambda: dict(MAIN_JOB_CLOSED_LOOP_MPPI))
    """Overrides of ``mppi`` for the closed loop's planners only, as JSON (``{}``: the
    open loop's settings; the default is :data:`MAIN_JOB_CLOSED_LOOP_MPPI`)."""
    default_mppi: dict = field(default_factory=lambda: dict(MAIN_JOB_DEFAULT_MPPI))
    """Overrides of ``mppi`` for Default MPPI only (the zero-mean Gaussian prior), as JSON
    (``{}``: PiJEPA's settings; the default is :data:`MAIN_JOB_DEFAULT_MPPI`)."""
    closed_loop_parts: int = 2
    """Units the closed loop of each MPPI-based method is split into (whole rounds of 16
    tasks each, run by separate workers; the tasks and outcomes are those of one unit)."""
    latency_repeats: int = 10
    """Timed plans per method (after 2 warm-up plans)."""
    report_starts: int | None = None
    """Counterfactual starts of the instruction-following report (None: all)."""
    open_loop_batch: int = 64
    """Windows planned per call in open loop (part of the result: the random draws follow it)."""
    policy_variance: Variance = "posterior"
    """Noise variance of the policy's DDPM sampler (``OctoPolicyModule(variance=...)``):
    ``"beta"``, Octo's sigma_t^2 = beta_t, or ``"posterior"``, the variance of
    q(x_{t-1} | x_t, x_0), a colder sampler (less noise at every step). "posterior" rather
    than Octo's: on the tuning worlds (seed 7, the seed-0 models) the policy's `stop`
    chunks follow their instruction 1.00 of the time instead of 0.88 (their positions
    drifted 6 cm in the median), and every method plans closer (Octo 0.243 -> 0.233 m,
    Octo-WM 0.217 -> 0.198, PiJEPA 0.189 -> 0.177; README "The main job's departures")."""
    closed_loop_policy_variance: Variance | None = "beta"
    """The policy's DDPM variance in the closed loop (every method driven there), when it
    differs from :attr:`policy_variance` (None: the same). "beta", Octo's: on 384 closed-loop
    tasks of the tuning worlds the posterior's gained nothing there (PiJEPA 0.979 against
    0.982 with Octo's, final distance 0.153 against 0.149 m; Octo 0.948 with either), so the
    closed loop keeps the paper's sampler."""
    policy_guidance: float = 1.0
    """Classifier-free guidance weight of the policy's sampler wherever it samples
    (``OctoPolicyModule(guidance=...)``); 1: none, Octo's. Another weight needs a policy
    trained with instruction dropout (``--policy.instruction-dropout``). Off by default:
    with the frame-reading policy trained 3000 steps, dropout 0.1 and weight 2 followed walls
    on 0.83 / 0.86 of the tuning starts instead of 0.79 / 0.84, but on seed 0's validation
    that policy left PiJEPA 9% below Octo and tied with it in the closed loop
    (docs/results.md, "Why walls miss, and what did not fix it")."""
    compile_rollout: bool = False
    """Score world-model candidates through the ``torch.compile``'d rollout
    (``JEPAWorldModelEnv(compile_rollout=True)``): about 1.4x faster per rollout on one
    thread, costs within 1e-5 relative of the eager rollout; each evaluation worker
    compiles once (about 40 s cold with both workers compiling at once, 3-4 s from
    inductor's disk cache). Measured on the seed-0 evaluation: 268.6 s eager, 215.9 s
    (warm cache), 260.1 s (cold); ``results.md`` the same to its printed digits, while
    ``summary.json``'s unrounded closed-loop distances move in the 4th digit (PiJEPA's
    final distance 0.2312 vs 0.2315: rounding grows over a closed loop's steps). Off by
    default: the README's numbers are the eager rollout's."""

    def sampling_variance(self, *, closed_loop: bool = False) -> Variance:
        """The policy's DDPM variance in the open loop and the report, or in the closed loop."""
        if closed_loop and self.closed_loop_policy_variance is not None:
            return self.closed_loop_policy_variance
        return self.policy_variance

    def mppi_config(self, *, closed_loop: bool = False, default_mppi: bool = False) -> MPPIConfig:
        """The planners' settings: ``mppi`` over the paper's, for the closed loop
        ``closed_loop_mppi`` over those, and for Default MPPI ``default_mppi`` over all."""
        merged = {
            **self.mppi,
            **(self.closed_loop_mppi if closed_loop else {}),
            **(self.default_mppi if default_mppi else {}),
        }
        return MPPIConfig(**merged)

    def check_planner_settings(self) -> None:
        """Raise ValueError naming the planner whose merged MPPI settings are invalid.

        Each of the four planners merges its own overrides (PiJEPA open loop: ``mppi``;
        closed loop: with ``closed_loop_mppi``; Default MPPI: with ``default_mppi``), so a
        value one of them overrides cannot hide a bad value of another's.
        """
        for closed_loop, default_mppi, planner in (
            (False, False, "PiJEPA's open loop (mppi)"),
            (True, False, "PiJEPA's closed loop (mppi, closed_loop_mppi)"),
            (False, True, "Default MPPI's open loop (mppi, default_mppi)"),
            (True, True, "Default MPPI's closed loop (mppi, closed_loop_mppi, default_mppi)"),
        ):
            try:
                self.mppi_config(closed_loop=closed_loop, default_mppi=default_mppi)
            except ValueError as err:
                raise ValueError(f"{planner}: {err}") from None

    def check_default_mppi_closed_loop(self) -> None:
        """Raise ValueError if Default MPPI, driven closed loop, would gate exploring
        candidates on the spread of prior samples it does not have."""
        config = self.mppi_config(closed_loop=True, default_mppi=True)
        if config.gates_exploring:
            raise ValueError(
                "default_mppi: Default MPPI, driven closed loop, would gate its exploring "
                "candidates on the spread of prior samples it does not have "
                f"(explore_min_sample_std {config.explore_min_sample_std} from "
                "closed_loop_mppi); expected explore_fraction 0 or explore_min_sample_std 0 "
                "in default_mppi"
            )

    def __post_init__(self) -> None:
        for name in (
            "episodes",
            "windows",
            "latency_repeats",
            "open_loop_batch",
            "closed_loop_parts",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, found {getattr(self, name)}")
        if not self.seeds:
            raise ValueError("seeds: expected at least one seed, found none")
        for name in ("seeds", "closed_loop_methods"):  # one given twice would count twice
            values = list(getattr(self, name))
            if len(set(values)) != len(values):
                raise ValueError(f"{name}: expected distinct values, found {values}")
        unknown = sorted(set(self.closed_loop_methods) - set(METHODS))
        if unknown:
            raise ValueError(
                f"closed_loop_methods: unknown {unknown}; expected names from {METHODS}"
            )
        if self.closed_loop_episodes < 0:
            raise ValueError(
                f"closed_loop_episodes: expected >= 0, found {self.closed_loop_episodes}"
            )
        if self.closed_loop_plan_cost not in PLAN_COSTS:
            raise ValueError(
                f"closed_loop_plan_cost: expected one of {PLAN_COSTS}, "
                f"found {self.closed_loop_plan_cost!r}"
            )
        fields = {f.name for f in dataclasses.fields(MPPIConfig)}
        for name in ("mppi", "closed_loop_mppi", "default_mppi"):
            value = getattr(self, name)
            if not isinstance(value, dict):
                raise ValueError(
                    f"{name}: expected a JSON object of MPPIConfig fields, found {value!r}"
                )
            unknown = sorted(set(value) - fields)
            if unknown:
                raise ValueError(
                    f"{name}: unknown MPPIConfig fields {unknown}; expected some of {sorted(fields)}"
                )
        self.check_planner_settings()
        if "MPPI" in self.closed_loop_methods:
            self.check_default_mppi_closed_loop()
        check_variance(self.policy_variance, "policy_variance")
        if self.closed_loop_policy_variance is not None:
            check_variance(self.closed_loop_policy_variance, "closed_loop_policy_variance")
        check_guidance_weight(self.policy_guidance, "policy_guidance")
        if self.report_starts is not None and self.report_starts < 1:
            raise ValueError(f"report_starts: expected None or >= 1, found {self.report_starts}")
        self.seeds = tuple(check_planning_seed(seed) for seed in self.seeds)
        self.closed_loop_methods = tuple(self.closed_loop_methods)


@dataclass
class NavWorldCamera:
    """The robot's camera when the main job generates NavWorld (``--format navworld``)."""

    fov_deg: float = 90.0
    """Horizontal field of view (degrees, 20-170). The expert aims at landmarks within the
    same view, and the closed loop renders its tasks with this camera. The shipped learned
    encoder was trained on 90-degree frames: retrain it on the run's data for another view
    (``pijepa train-encoder --data OUT/data``, then ``--weights``)."""
    supersample: int = 1
    """Rays per pixel side of the renderer (2: anti-aliased frames, 4 times the rendering)."""

    def __post_init__(self) -> None:
        RendererConfig(fov_deg=self.fov_deg, supersample=self.supersample)  # validates both

    def generator_options(self) -> dict:
        """:func:`~pijepa_trl.navworld.generate_dataset` keywords for this camera."""
        return {
            "fov_deg": self.fov_deg,
            "supersample": self.supersample,
            "expert": ExpertConfig(fov_deg=self.fov_deg),
        }


@dataclass
class PlanCastConfig:
    """What the main job runs on, how each stage is configured, and where it writes."""

    out: str = "runs/plan_cast"
    """Output folder; every stage's result is cached under it."""
    data: str | None = None
    """Dataset folder (CAST root, GNM root or an episode store); None generates NavWorld."""
    format: str | None = None
    """``navworld``, ``cast``, ``gnm`` or ``store`` (None: navworld without --data, else store)."""
    encoder: str = DEFAULT_ENCODER
    """World-model encoder: ``navworld_learned`` (embedded, self-supervised), ``navworld``
    (embedded random features), ``dinov2``, ``vjepa2`` (or a full registry name)."""
    weights: str | None = None
    """Weights of the world-model encoder (file or Hugging Face folder)."""
    policy_encoder: str | None = None
    """Policy encoder (None: the world model's); a different one gives the cross-encoder setups."""
    policy_weights: str | None = None
    """Weights of the policy encoder."""
    image_size: int | None = None
    """Resize imported CAST/GNM frames to this square size (None keeps them)."""
    cast: CastConfig = field(default_factory=CastConfig)
    """CAST import options (``image_size`` comes from --image-size)."""
    gnm: GNMConfig = field(default_factory=GNMConfig)
    """GNM import options (``image_size`` comes from --image-size)."""
    navworld: NavWorldCamera = field(default_factory=NavWorldCamera)
    """NavWorld's camera, when the job generates the data (the 90-degree default otherwise)."""
    seed: int = 0
    """Seed of data generation, training and evaluation (also the trainers' seed)."""
    device: str = field(default="cpu", metadata=RUNTIME)
    """Device for encoding, training and planning (also the trainers' device)."""
    parallel_training: bool = field(default=True, metadata=RUNTIME)
    """Train the world model and the policy at once, in two processes."""
    parallel_evaluation: bool = field(default=True, metadata=RUNTIME)
    """Run the evaluation units (open loop per method, closed loop, report) in two processes."""
    threads: int | None = 1
    """CPU threads for torch (None: torch's default). One thread is the fastest on small,
    shared CPUs: the models are small and extra threads mostly spin."""
    world_model: WorldModelTrainingConfig = field(default_factory=WorldModelTrainingConfig)
    """World-model training (its trainer's seed, device and progress come from this config)."""
    policy: PolicyTrainingConfig = field(default_factory=PolicyTrainingConfig)
    """Policy training (its trainer's seed, device and progress come from this config)."""
    budget: Budget = field(default_factory=Budget)
    """Evaluation work."""
    progress: bool = field(default=True, metadata=RUNTIME)
    """Show progress."""

    #: Fields of the nested trainer configs that the job sets from its own fields.
    DERIVED = ("seed", "device", "progress", "out_dir", "exp_name")

    def __post_init__(self) -> None:
        # format stays as given: resolved here it would outlive a later --data (a CLI base
        # config, dataclasses.replace); data_format resolves it where it is read
        fmt = self.data_format
        if fmt not in FORMATS:
            raise ValueError(f"format: expected one of {FORMATS}, found {fmt!r}")
        if fmt != "navworld" and self.data is None:
            raise ValueError(f"format={fmt!r} needs --data PATH, found no --data")
        if fmt == "navworld" and self.data is not None:  # it would be left unread
            raise ValueError(
                f"format='navworld' generates its episodes into the run folder, found --data "
                f"{self.data}; to run on a store already generated, leave --format out (or "
                "give --format store)"
            )
        if self.data is not None and not Path(self.data).exists():
            raise FileNotFoundError(f"data: expected an existing folder, found {self.data!r}")
        if fmt != "navworld" and self.navworld != NavWorldCamera():
            raise ValueError(
                f"navworld: the camera options apply to generated NavWorld data, found them "
                f"with format={fmt!r} (a store keeps the camera it was made with)"
            )
        check_threads(self.threads)
        if self.image_size is not None and self.image_size < 1:
            raise ValueError(f"image_size: expected none or >= 1, found {self.image_size}")
        check_encoder_name("encoder", self.encoder_name)
        check_encoder_name("policy_encoder", self.policy_encoder_name)
        check_weights("weights", self.encoder_name, self.weights)
        if self.policy_encoder is not None:
            check_weights("policy_weights", self.policy_encoder_name, self.policy_weights)
        check_device(self.device)
        # model_overrides replace the training config's fields (PolicyTrainingConfig.model_config)
        dropout = self.policy.model_overrides.get(
            "instruction_dropout", self.policy.instruction_dropout
        )
        if self.budget.policy_guidance != 1.0 and dropout <= 0:
            raise ValueError(
                f"policy_guidance: a weight of {self.budget.policy_guidance:g} needs a policy "
                "trained with instruction dropout, found --policy.instruction-dropout 0"
            )
        # The job's seed, device and progress are its trainers': one source per setting.
        for stage, cfg in (("world_model", self.world_model), ("policy", self.policy)):
            trainer = dataclasses.replace(
                cfg.trainer,
                seed=self.seed,
                device=self.device,
                progress=self.progress,
                out_dir=str(Path(self.out) / stage),
                exp_name=stage,
            )
            setattr(self, stage, dataclasses.replace(cfg, trainer=trainer))

    @classmethod
    def smoke(cls, **overrides) -> PlanCastConfig:
        """A tiny configuration for tests: every stage runs, nothing is meaningful."""
        tiny = dict(steps=4, batch_size=8, warmup_steps=None, ckpt_every=500)
        config = dict(
            world_model=WorldModelTrainingConfig(
                predictor=PredictorConfig(width=16, depth=1, action_hidden=16),
                trainer=dataclasses.replace(WorldModelTrainingConfig().trainer, **tiny),
            ),
            policy=PolicyTrainingConfig(
                model_overrides={"transformer": {"dim": 16, "depth": 1, "heads": 2}},
                trainer=dataclasses.replace(PolicyTrainingConfig().trainer, **tiny),
            ),
            budget=Budget(
                episodes=24,
                mppi={"num_samples": 8, "iterations": 2},
                default_mppi={**MAIN_JOB_DEFAULT_MPPI, "num_samples": 8, "num_elites": 4},
                windows=6,
                seeds=(0,),
                closed_loop_episodes=2,
                closed_loop_methods=METHODS,
                latency_repeats=1,
                report_starts=6,
                open_loop_batch=4,  # 6 windows in 2 batches: the per-batch seeding runs
            ),
        )
        config.update(overrides)
        return cls(**config)

    @classmethod
    def from_run(cls, out: str | Path) -> PlanCastConfig:
        """The config a finished run in ``out`` used (its ``config.json``)."""
        path = Path(out) / "config.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: expected the config of a finished plan_cast run")
        saved = json.loads(path.read_text())["plan"]
        return dataclasses.replace(from_dict(cls, saved), out=str(out))

    @property
    def data_format(self) -> str:
        """:attr:`format`, or where it is None: ``navworld`` without --data, else ``store``."""
        if self.format is not None:
            return self.format
        return "navworld" if self.data is None else "store"

    @property
    def encoder_name(self) -> str:
        return registry_name(self.encoder)

    @property
    def policy_encoder_name(self) -> str:
        name = self.policy_encoder or self.encoder
        return registry_name(name)

    @property
    def cross_encoder(self) -> bool:
        return self.policy_encoder_name != self.encoder_name or (
            self.policy_encoder is not None and self.policy_weights != self.weights
        )

    def windows_read(self) -> tuple[WindowNeed, ...]:
        """Every window the stages read: the two trainings' and the open loop's."""
        w = self.world_model.predictor.window
        return (
            *self.world_model.windows_read(),
            *self.policy.windows_read(),
            open_loop_windows(context=w, budget=self.budget),
        )

    def import_config(self) -> CastConfig | GNMConfig:
        """The importer's config, with ``image_size`` set from :attr:`image_size`."""
        size = (self.image_size, self.image_size) if self.image_size else None
        base = self.cast if self.data_format == "cast" else self.gnm
        return dataclasses.replace(base, image_size=size)


def require_open_loop_windows(store: EpisodeStore, *, context: int, budget: Budget) -> None:
    """``ValueError`` unless ``store``'s val split holds an open-loop window: w + H frames
    (w: the world model's context, H: the planners' horizon). The main job and ``pijepa
    evaluate`` check it before any work."""
    require_windows(store, [open_loop_windows(context=context, budget=budget)])


def open_loop_windows(*, context: int, budget: Budget) -> WindowNeed:
    """The windows the open loop plans on: val windows of w + H frames."""
    return WindowNeed("the open-loop evaluation", "val", context, budget.mppi_config().horizon)


@dataclass
class EvaluateConfig:
    """``pijepa evaluate``: score existing checkpoints on an episode store, same reports."""

    world_model: str = ""
    """World-model checkpoint (file, or the training folder holding ``checkpoint.pt``)."""
    policy: str = ""
    """Policy checkpoint (file, or the training folder holding ``checkpoint.pt``)."""
    data: str = ""
    """Episode store to evaluate on (its validation split)."""
    features: str | None = None
    """Feature cache of that store for the world model's encoder (None: encoded into --out)."""
    policy_features: str | None = None
    """Feature cache for the policy's encoder, when it differs (None: encoded into --out)."""
    out: str = "runs/evaluate"
    """Output folder: reports, and the cached evaluation units."""
    seed: int = 0
    """Seed of the evaluation windows and planners."""
    device: str = field(default="cpu", metadata=RUNTIME)
    """Device for encoding and planning."""
    threads: int | None = 1
    """CPU threads for torch (None: torch's default)."""
    parallel_evaluation: bool = field(default=True, metadata=RUNTIME)
    """Run the evaluation units in two processes."""
    budget: Budget = field(default_factory=Budget)
    """Evaluation work (``episodes`` is unused here)."""
    progress: bool = field(default=True, metadata=RUNTIME)
    """Show progress."""

    def __post_init__(self) -> None:
        for name in ("world_model", "policy", "data"):
            value = getattr(self, name)
            if not value:
                raise ValueError(
                    f"{name}: expected a path (--{name.replace('_', '-')}), found none"
                )
            if not Path(value).exists():
                raise FileNotFoundError(f"{name}: expected an existing path, found {value!r}")
        for name in ("world_model", "policy"):  # the kind each checkpoint holds, unloaded
            try:
                check_checkpoint(getattr(self, name), name)
            except (ValueError, FileNotFoundError) as e:
                raise ValueError(f"{name}: {e}") from None
        for name in ("features", "policy_features"):
            value = getattr(self, name)
            if value is not None and not (Path(value) / "cache.json").is_file():
                raise FileNotFoundError(
                    f"{name}: expected a feature cache folder (with cache.json), found {value!r}"
                )
        self._check_given_features()
        self._check_windows()
        check_threads(self.threads)
        check_device(self.device)

    def _check_windows(self) -> None:
        """The open loop plans on ``data``'s val windows of w + H frames (w: the world
        model's context): a store without one would fail only after it was encoded."""
        store = EpisodeStore(self.data)  # "not an episode store" before any work
        w = checkpoint_model_config(self.world_model).get("window")
        if not isinstance(w, int):
            return
        require_open_loop_windows(store, context=w, budget=self.budget)

    def _check_given_features(self) -> None:
        """A given feature cache is an input: it must be ``data``'s. Evaluating would
        otherwise encode ``data``'s frames into it, over the latents of the store it holds
        (hours of a foundation encoder's work), and leave that store without them."""
        given = [(n, getattr(self, n)) for n in ("features", "policy_features")]
        given = [(n, v) for n, v in given if v is not None]
        if not given:
            return
        store = EpisodeStore(self.data)
        for name, value in given:
            cache = FeatureCache(value)
            checkpoint = self.world_model if name == "features" else self.policy
            wanted, found = checkpoint_encoder_spec(checkpoint), cache.encoder
            sha = [s.get("options", {}).get("weights_sha256") for s in (wanted, found)]
            if found.get("name") != wanted["name"] or (None not in sha and sha[0] != sha[1]):
                raise ValueError(
                    f"{name}: expected a feature cache of {checkpoint}'s encoder "
                    f"{wanted['name']!r}, found {value} encoded by {found.get('name')!r}"
                    + (" with other weights" if found.get("name") == wanted["name"] else "")
                )
            problem = cache.misalignment(store)
            if problem is not None:
                raise ValueError(
                    f"{name}: expected the feature cache of --data {self.data}, found {value} "
                    f"holding another store's ({problem}); give the cache encoded from "
                    f"{self.data}, or leave --{name.replace('_', '-')} out to encode into "
                    f"{Path(self.out) / 'features'}"
                )


@dataclass
class PoolConfig:
    """``pijepa pool``: the main job's results of several runs, side by side and pooled."""

    runs: tuple[str, ...] = field(metadata=POSITIONAL)
    """Output folders of main-job runs (for instance one per NavWorld generator seed)."""
    out: str | None = field(default=None, metadata=RUNTIME)
    """Folder for pooled.md, pooled.json, pooled.png and, where the runs report their world
    model's error, pooled_world_model.png (none: print the tables only)."""
    reference: str = "PiJEPA"
    """The method compared with every other one."""
    metric: str = "ate_xy_final"
    """The open-loop error compared (one of the trajectory errors of results.csv)."""
    resamples: int = 2000
    """Bootstrap resamples of the pooled interval."""
    seed: int = 0
    """Seed of the pooled bootstrap."""
    mixed_settings: bool = field(default=False, metadata=RUNTIME)  # allows, never changes, a result
    """Pool runs whose settings differ in more than their seed, paths and resources (the
    report lists the differences); without it such runs are refused."""

    def __post_init__(self) -> None:
        if not self.runs:
            raise ValueError("runs: expected at least one main-job output folder, found none")
        resolved = [Path(r).resolve() for r in self.runs]
        if len(set(resolved)) != len(resolved):
            raise ValueError(f"runs: expected distinct folders, found {list(self.runs)}")
        for run in self.runs:
            if not (Path(run) / OPEN_LOOP_CASES).is_file():
                raise FileNotFoundError(
                    f"runs: expected a main-job output folder holding {OPEN_LOOP_CASES}, found "
                    f"{run!r} without it (a cached rerun of the main job writes it)"
                )
        check_pool_settings(self.metric, self.resamples)
        check_pool_reference(self.runs, self.reference)
        differ = settings_differences(
            [read_run_config(r) for r in self.runs], [str(r) for r in self.runs]
        )
        if differ and not self.mixed_settings:
            shown = "; ".join(differ[:4]) + (
                f"; and {len(differ) - 4} more" if len(differ) > 4 else ""
            )
            raise ValueError(
                f"runs: expected runs of the same settings but for their seed, found {shown} "
                "(--mixed-settings pools them anyway and lists the differences)"
            )


__all__ = [
    "Budget",
    "ENCODERS",
    "EvaluateConfig",
    "FORMATS",
    "PlanCastConfig",
    "PoolConfig",
    "TrainerConfig",
    "check_device",
    "check_encoder_name",
]
