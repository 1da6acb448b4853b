"""The main job's orchestration: data -> features -> world model + policy -> the comparison.

This module only orchestrates: the settings are in
:mod:`pijepa_trl.evaluation.config`, the paths in
:mod:`pijepa_trl.evaluation.layout`, the stages in
:mod:`pijepa_trl.evaluation.stages`, the evaluation units in
:mod:`pijepa_trl.evaluation.jobs` and the reports in
:mod:`pijepa_trl.evaluation.report`. Imports go one way (config -> layout ->
graph -> stages -> jobs -> pipeline), see ``docs/architecture.md``.

* :func:`run_plan_cast` (``pijepa plan``, ``examples/plan_cast.py``) runs or
  resumes every stage under ``config.out``: data and features, then one task
  graph (:mod:`pijepa_trl.evaluation.graph`) of the two trainings and the
  evaluation units on two workers, each unit waiting only for the models it
  loads (``docs/architecture.md``, "The main job's schedule");
* :func:`evaluate_checkpoints` (``pijepa evaluate``) scores existing
  checkpoints on any episode store and writes the same reports.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.configuration import to_dict
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.encoders.cache import FeatureCache
from pijepa_trl.evaluation.closed_loop import failure_summary, paired_closed_loop
from pijepa_trl.evaluation.config import (
    ENCODERS,
    FORMATS,
    Budget,
    EvaluateConfig,
    PlanCastConfig,
)
from pijepa_trl.evaluation.diagnostics import window_behaviours
from pijepa_trl.evaluation.graph import GraphRun, Task, run_graph
from pijepa_trl.evaluation.jobs import (
    EvaluationContext,
    EvaluationSetup,
    evaluation_units,
    init_worker,
    merge_parts,
    unit_tasks,
    warm_fingerprints,
)
from pijepa_trl.evaluation.latency import measure_latency
from pijepa_trl.evaluation.layout import RunLayout
from pijepa_trl.evaluation.methods import METHODS
from pijepa_trl.evaluation.open_loop import OpenLoopResult
from pijepa_trl.evaluation.report import write_reports
from pijepa_trl.evaluation.stages import (
    TRAINING_TASKS,
    log,
    machine_cores,
    prepare_features,
    prepare_store,
    set_threads,
    training_tasks,
    world_model_interface,
)
from pijepa_trl.io import atomic_write_json
from pijepa_trl.training.checkpoint import checkpoint_encoder_spec, safe_torch_load
from pijepa_trl.world_model.evaluate import (
    action_use,
    ratio_to_copy,
    rollout_errors,
    token_errors,
)
from pijepa_trl.world_model.train import WorldModelEvalConfig, validation_batch


def layout_of(config: PlanCastConfig) -> RunLayout:
    """The run folder of a main-job config (the store is ``--data`` itself for ``format=store``)."""
    return RunLayout.for_run(
        config.out, store=config.data if config.data_format == "store" else None
    )


def setup_of(config: PlanCastConfig) -> EvaluationSetup:
    """What the evaluation units of a main-job run read."""
    return EvaluationSetup(
        layout=layout_of(config),
        budget=config.budget,
        wm_encoder=config.encoder_name,
        policy_encoder=config.policy_encoder_name,
        seed=config.seed,
        device=config.device,
        threads=config.threads,
    )


def run_plan_cast(config: PlanCastConfig) -> dict:
    """Run (or resume) the whole job and write its reports; returns the summary dict."""
    set_threads(config.threads)
    t0 = time.perf_counter()
    layout = layout_of(config)
    layout.root.mkdir(parents=True, exist_ok=True)
    store = prepare_store(config, layout)
    # imported frames were resized by the import's policy; the encoders resize the same way
    encoder_options = (
        {"resize_policy": config.import_config().resize}
        if config.data_format in ("cast", "gnm")
        else {}
    )

    def encoder_with_features(name: str, weights):
        folder = layout.features(name)
        kwargs = dict(device=config.device, options=encoder_options, progress=config.progress)
        if config.threads is not None:  # nothing else runs yet: every core encodes
            kwargs["threads"] = max(config.threads, machine_cores())
        return prepare_features(store, name, weights, folder, **kwargs)[0]

    wm_encoder = encoder_with_features(config.encoder_name, config.weights)
    policy_encoder = wm_encoder
    if config.cross_encoder:
        policy_encoder = encoder_with_features(config.policy_encoder_name, config.policy_weights)
    stage_times = {"data_and_features_s": time.perf_counter() - t0}

    started = time.perf_counter()
    training = training_tasks(config, layout)  # both reuse checks, before any work
    # The run's config, once every stage has accepted the folder: a refused run leaves
    # the previous run's config.json as it was.
    atomic_write_json(layout.config, {"plan": to_dict(config)})
    setup = dataclasses.replace(
        setup_of(config), world_model_interface=world_model_interface(config, layout)
    )
    return _evaluate(
        setup,
        store,
        wm_encoder=wm_encoder,
        policy_encoder=policy_encoder,
        navworld=config.data_format == "navworld" or _is_navworld(store),
        parallel=config.parallel_evaluation,
        progress=config.progress,
        stage_times=stage_times,
        t0=t0,
        config=config,
        training=training,
        parallel_training=config.parallel_training,
        started=started,
    )


def evaluate_checkpoints(config: EvaluateConfig) -> dict:
    """Score existing world-model and policy checkpoints on ``config.data``; the same reports.

    The encoders are the ones the checkpoints were trained on (their specs are
    stored in the checkpoints); their feature caches of ``config.data`` are
    ``config.features`` / ``config.policy_features`` or are encoded into
    ``config.out/features``.
    """
    set_threads(config.threads)
    t0 = time.perf_counter()
    store = EpisodeStore(config.data)
    root = Path(config.out)
    root.mkdir(parents=True, exist_ok=True)
    specs = {
        "world_model": checkpoint_encoder_spec(config.world_model),
        "policy": checkpoint_encoder_spec(config.policy),
    }
    given = {"world_model": config.features, "policy": config.policy_features}
    if given["policy"] is None and specs["policy"] == specs["world_model"]:
        given["policy"] = given["world_model"]
    names = {role: spec["name"] for role, spec in specs.items()}
    if specs["policy"] != specs["world_model"] and names["policy"] == names["world_model"]:
        names["policy"] += "-policy"  # same architecture, other weights: its own cache
    features = {names[role]: given[role] for role in specs if given[role] is not None}
    layout = RunLayout.for_checkpoints(
        root,
        store=config.data,
        world_model=config.world_model,
        policy=config.policy,
        features=features,
    )
    atomic_write_json(layout.config, {"evaluate": to_dict(config)})
    encoders = {}
    for role, spec in specs.items():
        folder = layout.features(names[role])
        if role == "policy" and names["policy"] == names["world_model"]:
            encoders[role] = encoders["world_model"]
            continue
        encoders[role], _ = prepare_features(
            store,
            spec["name"],
            spec.get("weights"),
            folder,
            device=config.device,
            options=spec.get("options"),
            progress=config.progress,
        )
        FeatureCache(folder, store=store)  # aligned with the store, or a clear error
    setup = EvaluationSetup(
        layout=layout,
        budget=config.budget,
        wm_encoder=names["world_model"],
        policy_encoder=names["policy"],
        seed=config.seed,
        device=config.device,
        threads=config.threads,
    )
    return _evaluate(
        setup,
        store,
        wm_encoder=encoders["world_model"],
        policy_encoder=encoders["policy"],
        navworld=_is_navworld(store),
        parallel=config.parallel_evaluation,
        progress=config.progress,
        stage_times={"data_and_features_s": time.perf_counter() - t0},
        t0=t0,
        config=config,
    )


def _evaluate(
    setup: EvaluationSetup,
    store: EpisodeStore,
    *,
    wm_encoder,
    policy_encoder,
    navworld: bool,
    parallel: bool,
    progress: bool,
    stage_times: dict,
    t0: float,
    config,
    training: list[Task] | None = None,
    parallel_training: bool = True,
    started: float | None = None,
) -> dict:
    """The trainings (main job) and the evaluation units (cached), latency, reports.

    Shared by both entry points. With ``parallel`` and ``parallel_training``
    alike, the trainings and the units are one graph (on 2 workers, or in this
    process one after the other); else the trainings run first, then the units.
    ``started``: when the main job's training stage began (its reuse checks).
    """
    entered = time.perf_counter()
    t = entered if started is None else started
    main_job, training = training is not None, list(training or [])
    context = EvaluationContext(setup)
    context.wm_encoder = wm_encoder  # reuse the encoder loaded above (cached_property slot)
    units = evaluation_units(setup, navworld=navworld)
    one_graph = parallel == parallel_training or not training
    trains = {task.name for task in training}
    after = {m: name for m, name in TRAINING_TASKS.items() if name in trains and one_graph}
    tasks, results = unit_tasks(context, units, after=after, progress=progress)
    found = len(context.windows)  # the val split may hold fewer than asked: all are used
    if found < setup.budget.windows:
        print(
            f"warning: windows: {setup.budget.windows} asked, the validation split holds "
            f"{found} distinct open-loop windows; all {found} are used",
            file=sys.stderr,
            flush=True,
        )
    log(
        config,
        (f"training ({', '.join(sorted(trains))}) and " if trains else "")
        + f"evaluation: {found} windows x {len(setup.budget.seeds)} seeds open "
        + "loop"
        + (", closed loop and the policy report" if len(units) > len(METHODS) else "")
        + (" in one graph" if trains and one_graph else ""),
    )
    options = dict(
        initializer=init_worker,
        initargs=(setup,),
        log=lambda m: log(config, m),
        prepare=lambda: warm_fingerprints(units),  # while the workers train
    )
    if one_graph:
        phases = [(training + tasks, 2 if parallel else 1)]
    else:
        phases = [(training, 2 if parallel_training else 1), (tasks, 2 if parallel else 1)]
    runs = [run_graph(graph, processes=processes, **options) for graph, processes in phases]
    results = merge_parts(results)  # a split closed loop is one result again
    trained = [end for run in runs if (end := run.end_of(sorted(trains))) is not None]
    training_end = max(trained, default=entered)
    if main_job:
        stage_times["training_s"] = training_end - t  # reuse checks included, as before
    batch = context.open_loop_batch
    plans = {name: results["open_loop", name] for name in METHODS}  # the paper's order
    open_loop = OpenLoopResult.from_poses(
        {name: p.poses for name, p in plans.items()},
        batch.gt_poses,
        {name: p.diagnostics for name, p in plans.items()},
    )
    stage_times["evaluation_s"] = time.perf_counter() - training_end

    # Latency of one plan, the whole pipeline (encoding both frames included), after warm-up.
    t = time.perf_counter()
    windows = batch.windows
    one = batch.observations[:1].clone().to(setup.device)
    frames = torch.from_numpy(
        store.frames(int(windows[0, 0]), int(windows[0, 1]), int(windows[0, 1]) + 2)
    )  # on the host, like camera frames: the encoder's timed call moves them

    def encode() -> None:
        with torch.no_grad():
            wm_encoder(TensorDict({keys.PIXELS: frames}, [2]))
            if setup.cross_encoder:
                policy_encoder(TensorDict({keys.PIXELS: frames}, [2]))

    methods, timed_policy = context.methods
    latency = measure_latency(
        methods,
        one,
        encode=encode,
        timed_policy=timed_policy,
        generator=context.generator,
        repeats=setup.budget.latency_repeats,
        device=setup.device,
    )
    stage_times["latency_s"] = time.perf_counter() - t
    stage_times["total_s"] = time.perf_counter() - t0

    extra = {
        **checkpoint_reports(setup.layout),
        **world_model_reports(context, config),
        "schedule": schedule_summary(runs, origin=t0, one_graph=one_graph),
    }
    if ("instruction_following", "policy") in results:
        extra["instruction_following"] = results["instruction_following", "policy"]
    if ("policy_inputs", "policy") in results:
        extra["policy_inputs"] = results["policy_inputs", "policy"]
    closed = {n: results["closed_loop", n] for n in METHODS if ("closed_loop", n) in results}
    if closed:
        extra["closed_loop"] = {
            name: closed[name].summary(generator=torch.Generator().manual_seed(0))
            for name in methods
            if name in closed
        }
        extra["closed_loop_by_behaviour"] = {n: r.by_behaviour() for n, r in closed.items()}
        extra["closed_loop_failures"] = {n: failure_summary(r) for n, r in closed.items()}
        extra["closed_loop_paired"] = paired_closed_loop(
            closed, generator=torch.Generator().manual_seed(0)
        )
    return write_reports(
        setup.layout.root,
        open_loop=open_loop,
        batch=batch,
        latency=latency,
        extra=extra,
        stage_times=stage_times,
        config=config,
        behaviours=window_behaviours(store, batch.windows),
        closed_loop_results=closed,
    )


def schedule_summary(runs: list[GraphRun], *, origin: float, one_graph: bool) -> dict:
    """How the graph(s) used the workers: busy seconds per worker, utilisation, task spans.

    ``utilisation`` is the busy share of ``workers`` x ``wall_s`` (the graphs'
    wall time, data, features and latency excluded). Spans are seconds since
    the job started; cached units take no worker (``worker`` None, ``cached``).
    """
    workers = max(run.workers for run in runs)
    busy = [0.0] * workers
    for run in runs:
        for i, seconds in enumerate(run.busy_s()):
            busy[i] += seconds
    wall = sum(run.wall_s for run in runs)
    tasks = [task for run in runs for task in run.summary(origin)["tasks"]]
    return {
        "graph": "one" if one_graph else "training, then evaluation",
        "workers": workers,
        "wall_s": wall,
        "busy_s": busy,
        "utilisation": sum(busy) / (workers * wall) if wall > 0 else 1.0,
        "tasks": tasks,
    }


def checkpoint_reports(layout: RunLayout) -> dict:
    """What the checkpoints recorded while training, each checkpoint read once.

    ``training_throughput``: samples per second of each training (None when not
    recorded). ``world_model_quality``: the world model's validation rollout error
    per step against copying the last context frame, from its last evaluation
    (``WorldModelEvalConfig``: validation windows, the planner's horizon); None when
    the checkpoint has none. The gap to a perfect world model is
    ``examples/oracle_ceiling.py``'s (it renders every candidate).
    """
    states = {
        name: safe_torch_load(path, map_location="cpu", mmap=True)
        for name, path in (
            ("world_model", layout.world_model_checkpoint),
            ("policy", layout.policy_checkpoint),
        )
    }
    return {
        "training_throughput": {name: st.get("samples_per_s") for name, st in states.items()},
        "world_model_quality": _rollout_quality(states["world_model"].get("last_eval") or {}),
    }


def world_model_reports(context: EvaluationContext, config) -> dict:
    """The world model on the validation windows its checkpoint names
    (``WorldModelEvalConfig``; the windows of ``world_model_quality`` when the store is
    the one it trained on).

    ``world_model_tokens``: where in the frame it errs
    (:func:`~pijepa_trl.world_model.token_errors` at the last rollout step).
    ``world_model_actions``: whether it acts on its actions
    (:func:`~pijepa_trl.world_model.action_use`: its error with another window's
    actions and with the mean action), and ``train_ratio_to_copy``, its error with the
    true actions on as many windows of the training split (seen worlds), drawn the same
    way: the gap to the validation windows is what it learnt of the training worlds
    themselves. Each is None, with a log line, when this store has no such windows:
    the diagnostics never fail a finished evaluation.
    """
    predictor = context.predictor
    recorded = (getattr(predictor, "extras", {}).get("config") or {}).get("eval")
    eval_config = WorldModelEvalConfig(**recorded) if recorded else WorldModelEvalConfig()
    window = predictor.config.window

    def windows(split: str) -> TensorDict | None:
        try:
            return validation_batch(
                context.store,
                context.features.world_model,
                predictor.normalizer,
                context=window,
                config=dataclasses.replace(eval_config, split=split),
            )
        except ValueError as err:
            log(config, f"world-model diagnostics on the {split} split skipped: {err}")
            return None

    val = windows(eval_config.split)
    if val is None:
        return {"world_model_tokens": None, "world_model_actions": None}
    errors = rollout_errors(predictor, val, context=window)  # shared by both reports
    tokens = token_errors(errors)
    actions = None
    if val.shape[0] >= 2:
        generator = torch.Generator().manual_seed(eval_config.seed)
        actions = action_use(
            predictor, val, context=window, generator=generator, true_errors=errors
        )
        train = windows("train") if eval_config.split != "train" else None
        if train is not None:
            actions["train_windows"] = train.shape[0]
            actions["train_ratio_to_copy"] = ratio_to_copy(
                rollout_errors(predictor, train, context=window)
            )
    return {"world_model_tokens": tokens, "world_model_actions": actions}


def _rollout_quality(last: dict) -> dict | None:
    """Per-step model and copy errors of a world model's ``rollout_metrics``, and their ratio."""
    steps = sorted(int(k[len("rollout_mse_h") :]) for k in last if k.startswith("rollout_mse_h"))
    if not steps or any(f"copy_mse_h{h}" not in last for h in steps):
        return None
    model = [float(last[f"rollout_mse_h{h}"]) for h in steps]
    copy = [float(last[f"copy_mse_h{h}"]) for h in steps]
    ratio = [m / max(c, 1e-12) for m, c in zip(model, copy)]
    return {
        "steps": steps,
        "rollout_mse": model,
        "copy_mse": copy,
        "ratio_to_copy": ratio,
        "final_ratio_to_copy": ratio[-1],
    }


def _is_navworld(store: EpisodeStore) -> bool:
    return len(store) > 0 and store.info(0).get("source") == "navworld"


__all__ = [
    "Budget",
    "ENCODERS",
    "EvaluateConfig",
    "FORMATS",
    "PlanCastConfig",
    "evaluate_checkpoints",
    "layout_of",
    "run_plan_cast",
    "schedule_summary",
    "setup_of",
]
