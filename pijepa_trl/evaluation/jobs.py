"""The evaluation as independent units: cached, and spread over processes.

A unit is one ``(kind, method)`` pair: ``("open_loop", "PiJEPA")``,
``("closed_loop", "Octo")`` or ``("instruction_following", "policy")``; the
closed loop of an MPPI-based method is split into ``Budget.closed_loop_parts``
units ``("closed_loop", "PiJEPA", part, parts)`` of whole rounds of tasks, so
that two workers share the longest unit (the parts' outcomes, concatenated,
are the one unit's: :func:`merge_parts`). Each
re-seeds its generator itself (per seed, per round), so its result depends
only on the models, the budget and the seed, never on which other units ran
before it or in which process. Hence:

* results are cached per unit in ``<run>/evaluation/<kind>-<method>.pt`` with
  a fingerprint of what they depend on: checkpoint and feature-cache digests,
  the budget fields the unit reads, the seed, and the code of the modules the
  unit runs (the static import closure of its entry modules, docstrings and
  comments left out), so editing the report, a docstring or an unrelated
  module re-runs nothing, and changing the MPPI settings re-runs only the
  MPPI-based units;
* units are tasks of a :mod:`~pijepa_trl.evaluation.graph` (:func:`unit_tasks`):
  each waits only for the trainings of the models it loads (``Octo`` and the
  instruction-following report need the policy alone, ``MPPI`` the world
  model alone), loads them lazily, and runs in one of ``processes`` spawned
  workers (one torch thread each by default), the longest critical path
  first; the merged results equal a serial run (tested).

A unit that does not run the world model still plans in its action space and
context (:class:`~pijepa_trl.evaluation.stages.WorldModelInterface`): that is
what its fingerprint holds of the world model, so it can run, and be cached,
while the world model trains.

See ``docs/architecture.md``, "Evaluation".
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from functools import cached_property, partial
from pathlib import Path
from typing import NamedTuple

import torch

import pijepa_trl
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.encoders import load_encoder
from pijepa_trl.encoders.cache import FeatureCache
from pijepa_trl.evaluation.closed_loop import ClosedLoopResult, join_outcomes, run_closed_loop
from pijepa_trl.evaluation.config import Budget
from pijepa_trl.evaluation.fingerprint import code_digest, plain_digest
from pijepa_trl.evaluation.graph import Task, run_graph
from pijepa_trl.evaluation.layout import RunLayout
from pijepa_trl.evaluation.methods import (
    DEFAULT_MPPI,
    METHOD_SPECS,
    METHODS,
    POLICY,
    SPECS,
    WORLD_MODEL,
    build_methods,
)
from pijepa_trl.evaluation.open_loop import MethodPlans, build_open_loop_batch, run_open_loop
from pijepa_trl.evaluation.result_cache import ResultCache, Unit
from pijepa_trl.evaluation.stages import (
    WorldModelInterface,
    set_threads,
    world_model_interface_of_checkpoint,
)
from pijepa_trl.evaluation.windows import instructed_eval_windows
from pijepa_trl.io import file_digest
from pijepa_trl.navworld import NavWorldEnv, NavWorldEnvConfig, renderer_of
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.planners import MPPIConfig
from pijepa_trl.planners.closed_loop import ClosedLoopPlanner
from pijepa_trl.policy.report import (
    counterfactual_starts,
    input_reliance,
    instruction_following_report,
)
from pijepa_trl.policy.train import load_policy
from pijepa_trl.progress import progress_bar
from pijepa_trl.training.interrupt import interrupt_once_per_stop
from pijepa_trl.world_model import JEPAWorldModelEnv
from pijepa_trl.world_model.env import PlanCost
from pijepa_trl.world_model.train import load_world_model

KINDS = ("open_loop", "closed_loop", "instruction_following", "policy_inputs")
#: Kinds that load the policy alone.
POLICY_KINDS = ("instruction_following", "policy_inputs")
#: Rough seconds of each unit on CPU (the graph runs the longest critical path first), from
#: the method registry.
UNIT_COST = {
    **{("open_loop", m.name): m.open_loop_cost for m in METHOD_SPECS},
    **{("closed_loop", m.name): m.closed_loop_cost for m in METHOD_SPECS},
    ("instruction_following", "policy"): 1.0,
    ("policy_inputs", "policy"): 0.2,
}
#: The work UNIT_COST was measured at: open-loop windows x seeds, closed-loop tasks.
_COST_AT = {"open_loop": 200 * 3, "closed_loop": 32}


def unit_cost(unit: Unit, budget: Budget) -> float:
    """UNIT_COST scaled by the unit's share of the budget (128 closed-loop tasks cost 4x 32)."""
    kind = unit[0]
    work = {
        "open_loop": budget.windows * len(budget.seeds),
        "closed_loop": budget.closed_loop_episodes,
    }
    scale = work[kind] / _COST_AT[kind] if kind in work else 1.0
    parts = unit[3] if len(unit) > 2 else 1
    return UNIT_COST.get(unit[:2], 1.0) * scale / parts


#: Methods whose results depend on the MPPI settings beyond the horizon.
MPPI_METHODS = tuple(m.name for m in METHOD_SPECS if m.uses_mppi)
#: Modules each kind of unit runs (their import closure is fingerprinted).
UNIT_MODULES = {
    "open_loop": (
        "pijepa_trl.evaluation.open_loop",
        "pijepa_trl.evaluation.methods",
        "pijepa_trl.evaluation.windows",
        "pijepa_trl.world_model.env",
        "pijepa_trl.world_model.predictor",
        "pijepa_trl.policy.module",
    ),
    "closed_loop": (
        "pijepa_trl.evaluation.closed_loop",
        "pijepa_trl.evaluation.methods",
        "pijepa_trl.navworld.env",
        "pijepa_trl.planners.closed_loop",
        "pijepa_trl.world_model.env",
        "pijepa_trl.world_model.predictor",
        "pijepa_trl.policy.module",
        "pijepa_trl.encoders.registry",
    ),
    "instruction_following": ("pijepa_trl.policy.report", "pijepa_trl.policy.module"),
    "policy_inputs": (
        "pijepa_trl.policy.report",
        "pijepa_trl.policy.module",
        "pijepa_trl.policy.loss",
        "pijepa_trl.policy.data",
    ),
}
#: Counted with their own code only: the unit runner, and the checkpoint loaders.
UNIT_LEAVES = (
    "pijepa_trl.evaluation.jobs",
    "pijepa_trl.evaluation.fingerprint",
    "pijepa_trl.evaluation.result_cache",
    "pijepa_trl.evaluation.stages",
    "pijepa_trl.world_model.train",
    "pijepa_trl.policy.train",
)


def unit_needs(unit: Unit) -> tuple[str, ...]:
    """The trained models a unit loads (``"world_model"``, ``"policy"``): it waits for them."""
    kind, name = unit[:2]
    return (POLICY,) if kind in POLICY_KINDS else SPECS[name].needs


def unit_task_name(unit: Unit) -> str:
    """The unit's name in the job's graph: ``"open_loop PiJEPA"``, ``"closed_loop PiJEPA 1/2"``."""
    part = f" {unit[2] + 1}/{unit[3]}" if len(unit) > 2 else ""
    return f"{unit[0]} {unit[1]}{part}"


#: Closed-loop tasks driven in parallel per round (the env's batch).
CLOSED_LOOP_ROUND = 16


def closed_loop_rounds(budget: Budget) -> tuple[int, int]:
    """(tasks per round, rounds) of a closed-loop unit: rounds of up to 16 parallel tasks."""
    batch = min(budget.closed_loop_episodes, CLOSED_LOOP_ROUND)
    return batch, max(1, -(-budget.closed_loop_episodes // batch))


def part_rounds(part: int, parts: int, rounds: int) -> range:
    """The rounds of part ``part`` of ``parts`` (consecutive, as even as possible)."""
    return range(part * rounds // parts, (part + 1) * rounds // parts)


def merge_parts(results: Mapping[Unit, object]) -> dict[Unit, object]:
    """``results`` with each split closed loop's parts joined into its ``(kind, method)`` unit."""
    merged = {unit: r for unit, r in results.items() if len(unit) == 2}
    parts: dict[tuple, list] = {}
    for unit, r in results.items():
        if len(unit) > 2:
            parts.setdefault(unit[:2], []).append((unit[2], unit[3], r))
    for unit, rows in parts.items():
        rows.sort(key=lambda row: row[0])
        if [row[0] for row in rows] != list(range(rows[0][1])):
            raise ValueError(f"{unit}: expected parts 0..{rows[0][1] - 1}, found {rows}")
        merged[unit] = join_outcomes([row[2] for row in rows])
    return merged


class Models(NamedTuple):
    """The trained models a run's units use."""

    predictor: torch.nn.Module
    """The world model (``FrameCausalPredictor``, eval mode)."""
    normalizer: object
    """The world model's local-frame action normaliser."""
    policy: torch.nn.Module
    """The policy (``OctoPolicyModule``)."""


class Features(NamedTuple):
    """Feature caches of the store: the world model's and the policy's (the same unless cross-encoder)."""

    world_model: FeatureCache
    policy: FeatureCache


class Methods(NamedTuple):
    """The compared methods by name, and the timed wrapper of their shared policy."""

    by_name: dict
    timed_policy: object


@dataclass(frozen=True)
class EvaluationSetup:
    """What the units read: where the run's inputs are, and the evaluation settings."""

    layout: RunLayout
    """Paths of the run (store, checkpoints, feature caches, evaluation cache)."""
    budget: Budget
    """Evaluation work."""
    wm_encoder: str
    """Registry name of the world model's encoder (its feature cache: ``layout.features``)."""
    policy_encoder: str
    """Registry name of the policy's encoder."""
    seed: int = 0
    """Seed of windows, instructions and planners."""
    device: str = "cpu"
    """Where the models run."""
    threads: int | None = 1
    """torch CPU threads per process."""
    world_model_interface: WorldModelInterface | None = None
    """The world model's window and action normaliser when known before its checkpoint
    (the main job, while it trains); None: read from the checkpoint."""

    @property
    def cross_encoder(self) -> bool:
        return self.layout.features(self.wm_encoder) != self.layout.features(self.policy_encoder)


def evaluation_units(setup: EvaluationSetup, *, navworld: bool) -> list[Unit]:
    """The units of a run (closed loop and the instruction-following report on NavWorld only)."""
    units: list[Unit] = [("open_loop", name) for name in METHODS] + [("policy_inputs", "policy")]
    if navworld:
        units.append(("instruction_following", "policy"))
        if setup.budget.closed_loop_episodes > 0 and not setup.cross_encoder:
            parts = min(setup.budget.closed_loop_parts, closed_loop_rounds(setup.budget)[1])
            for name in METHODS:
                if name not in setup.budget.closed_loop_methods:
                    continue
                if name in MPPI_METHODS and parts > 1:
                    units += [("closed_loop", name, i, parts) for i in range(parts)]
                else:
                    units.append(("closed_loop", name))
    return units


def interface_digest(interface: WorldModelInterface) -> str:
    """SHA-256 of a world model's window and normaliser (what policy-only units read of it)."""
    h = hashlib.sha256()
    plain_digest(h, {"window": interface.window, "normalizer": interface.normalizer})
    return h.hexdigest()


def interface_of(setup: EvaluationSetup) -> WorldModelInterface:
    """The world model's interface of a run: given by the setup, else from its checkpoint."""
    if setup.world_model_interface is not None:
        return setup.world_model_interface
    return world_model_interface_of_checkpoint(setup.layout.world_model_checkpoint)


def unit_code_digest(unit: Unit) -> str:
    """:func:`code_digest` of what ``unit`` runs: its kind's modules, this module's own code."""
    return code_digest(UNIT_MODULES[unit[0]], UNIT_LEAVES)


def warm_fingerprints(units: Iterable[Unit]) -> None:
    """Compute (and keep) the code digests of ``units``: the slow part of a fingerprint."""
    for unit in units:
        unit_code_digest(unit)


def unit_fingerprint(setup: EvaluationSetup, unit: Unit) -> str:
    """What a unit's result depends on, hashed: models, features, budget, seed, code.

    Only the checkpoints of the models the unit loads count (:func:`unit_needs`);
    an open- or closed-loop unit without the world model counts its interface
    (window and normaliser) instead, so retraining the world model leaves
    ``Octo`` cached, and retraining the policy leaves ``MPPI`` cached.
    """
    layout, budget = setup.layout, setup.budget
    kind = unit[0]
    needs = unit_needs(unit)
    if WORLD_MODEL in needs:
        world_model = file_digest(layout.world_model_checkpoint)
    elif kind not in POLICY_KINDS:
        world_model = {"interface": interface_digest(interface_of(setup))}
    else:
        world_model = None
    inputs = {
        "unit": list(unit),
        "version": pijepa_trl.__version__,
        "code": unit_code_digest(unit),
        "world_model": world_model,
        "policy": file_digest(layout.policy_checkpoint) if POLICY in needs else None,
        "policy_variance": (
            budget.sampling_variance(closed_loop=kind == "closed_loop") if POLICY in needs else None
        ),
        # only a departure from plain sampling enters, so that earlier units stay cached
        **(
            {"policy_guidance": budget.policy_guidance}
            if POLICY in needs and budget.policy_guidance != 1.0
            else {}
        ),
        "features": [
            file_digest(layout.features(name) / "cache.json")
            for name in sorted({setup.wm_encoder, setup.policy_encoder})
        ],
        "store": str(Path(layout.store).resolve()),
        "seed": setup.seed,
        "device": str(setup.device),
        "threads": setup.threads,
        "horizon": budget.mppi.get("horizon"),
    }
    if unit[1] in MPPI_METHODS:
        inputs["mppi"] = dict(sorted(budget.mppi.items()))
    if unit[1] == DEFAULT_MPPI and budget.default_mppi:
        inputs["default_mppi"] = dict(sorted(budget.default_mppi.items()))
    if WORLD_MODEL in needs and budget.compile_rollout:  # rounding differs from the eager path
        inputs["compile_rollout"] = True
    if kind == "open_loop":
        inputs.update(
            windows=budget.windows, seeds=list(budget.seeds), batch=budget.open_loop_batch
        )
    elif kind == "closed_loop":
        inputs.update(episodes=budget.closed_loop_episodes)
        if WORLD_MODEL in needs:
            inputs.update(plan_cost=budget.closed_loop_plan_cost)
        if unit[1] in MPPI_METHODS and budget.closed_loop_mppi:
            inputs["closed_loop_mppi"] = dict(sorted(budget.closed_loop_mppi.items()))
    elif kind == "instruction_following":
        inputs.update(report_starts=budget.report_starts)
    blob = json.dumps(inputs, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()


@dataclass
class EvaluationContext:
    """Everything the units need, built once per process, each part when first used.

    The models load lazily and one by one: a process that runs only policy
    units never reads the world-model checkpoint (it may still be training).
    """

    setup: EvaluationSetup

    @cached_property
    def store(self) -> EpisodeStore:
        return EpisodeStore(self.setup.layout.store)

    @cached_property
    def features(self) -> Features:
        """The world model's and the policy's feature caches (one object unless cross-encoder)."""
        layout = self.setup.layout
        wm = FeatureCache(layout.features(self.setup.wm_encoder), store=self.store)
        if not self.setup.cross_encoder:
            return Features(wm, wm)
        policy = FeatureCache(layout.features(self.setup.policy_encoder), store=self.store)
        return Features(wm, policy)

    @cached_property
    def generator(self) -> torch.Generator:
        return torch.Generator().manual_seed(self.setup.seed)

    @cached_property
    def interface(self) -> WorldModelInterface:
        """The world model's window and action normaliser (no weights loaded)."""
        return interface_of(self.setup)

    @cached_property
    def normalizer(self) -> BoundsNormalizer:
        """The world model's local-frame action normaliser."""
        return BoundsNormalizer.from_state_dict(self.interface.normalizer)

    @cached_property
    def predictor(self) -> torch.nn.Module:
        """The trained world model; its window and normaliser must be the interface's."""
        path = self.setup.layout.world_model_checkpoint
        predictor = load_world_model(path, map_location=self.setup.device)
        found = WorldModelInterface(predictor.config.window, predictor.normalizer.state_dict())
        if interface_digest(found) != interface_digest(self.interface):
            raise ValueError(
                f"{path}: expected the window ({self.interface.window}) and the action "
                "normaliser the units without the world model planned with (fitted on the "
                f"train split before its training), found window {found.window} and "
                "another normaliser"
            )
        return predictor.to(self.setup.device)

    @cached_property
    def policy(self) -> torch.nn.Module:
        """The trained policy (``OctoPolicyModule``), sampling with :attr:`generator`."""
        policy = load_policy(
            self.setup.layout.policy_checkpoint,
            device=self.setup.device,
            variance=self.setup.budget.policy_variance,
            guidance=self.setup.budget.policy_guidance,
            generator=self.generator,
        )
        if self.setup.cross_encoder and policy.policy.config.history != 1:
            raise ValueError("cross-encoder planning needs a policy with history=1")
        return policy

    def policy_sampling(self, *, closed_loop: bool = False) -> torch.nn.Module:
        """:attr:`policy`, or in the closed loop the same networks sampling with the budget's
        closed-loop variance when that differs."""
        variance = self.setup.budget.sampling_variance(closed_loop=closed_loop)
        if variance == self.policy.variance:
            return self.policy
        if variance not in self._policies:
            self._policies[variance] = self.policy.with_variance(variance)
        return self._policies[variance]

    @property
    def models(self) -> Models:
        """The trained world model, its action normaliser and the policy (both loaded)."""
        return Models(self.predictor, self.normalizer, self.policy)

    @cached_property
    def mppi(self) -> MPPIConfig:
        return self.setup.budget.mppi_config()

    @cached_property
    def closed_loop_mppi(self) -> MPPIConfig:
        """The closed loop's MPPI settings: ``mppi`` with ``closed_loop_mppi``'s overrides."""
        return self.setup.budget.mppi_config(closed_loop=True)

    def default_mppi(self, *, closed_loop: bool = False) -> MPPIConfig:
        """Default MPPI's settings: those of PiJEPA with ``default_mppi``'s overrides."""
        return self.setup.budget.mppi_config(closed_loop=closed_loop, default_mppi=True)

    @cached_property
    def methods(self) -> Methods:
        """Every method by name (both models loaded), and the timed policy wrapper."""
        by_name, timed_policy = build_methods(
            wm_env=JEPAWorldModelEnv(
                predictor=self.predictor, compile_rollout=self.setup.budget.compile_rollout
            ),
            policy=self.policy,
            wm_normalizer=self.normalizer,
            generator=self.generator,
            mppi=self.mppi,
            default_mppi=self.default_mppi(),
        )
        return Methods(by_name, timed_policy)

    @cached_property
    def _one_method(self) -> dict:
        return {}

    @cached_property
    def _policies(self) -> dict:
        return {}

    def method(self, name: str, *, plan_cost: PlanCost = "terminal", closed_loop: bool = False):
        """One method, built from the models it needs only (loading them if needed).

        ``plan_cost``: how its world model scores candidates (``JEPAWorldModelEnv``);
        ``closed_loop``: with :attr:`closed_loop_mppi` instead of :attr:`mppi`.
        """
        key = (name, plan_cost, closed_loop)
        if key not in self._one_method:
            needs = SPECS[name].needs
            wm_env = (
                JEPAWorldModelEnv(
                    predictor=self.predictor,
                    plan_cost=plan_cost,
                    compile_rollout=self.setup.budget.compile_rollout,
                )
                if WORLD_MODEL in needs
                else None
            )
            built, _ = build_methods(
                wm_env=wm_env,
                policy=self.policy_sampling(closed_loop=closed_loop) if POLICY in needs else None,
                wm_normalizer=self.normalizer,
                generator=self.generator,
                mppi=self.closed_loop_mppi if closed_loop else self.mppi,
                default_mppi=self.default_mppi(closed_loop=closed_loop),
                names=(name,),
            )
            self._one_method[key] = built[name]
        return self._one_method[key]

    @property
    def context_frames(self) -> int:
        return self.interface.window

    @cached_property
    def windows(self) -> torch.Tensor:
        return instructed_eval_windows(
            self.store,
            split="val",
            context=self.context_frames,
            horizon=self.mppi.horizon,
            count=self.setup.budget.windows,
            seed=self.setup.seed,
        )

    @cached_property
    def open_loop_batch(self):
        return build_open_loop_batch(
            self.store,
            self.features.world_model,
            self.windows,
            context=self.context_frames,
            horizon=self.mppi.horizon,
            wm_normalizer=self.normalizer,
            instruction_seed=self.setup.seed,
            policy_latents=self.features.policy if self.setup.cross_encoder else None,
        )

    @cached_property
    def wm_encoder(self):
        """The world model's frozen encoder, rebuilt from its feature cache's spec."""
        spec = self.features.world_model.encoder
        return load_encoder(
            spec["name"], spec.get("weights"), device=self.setup.device, **spec.get("options", {})
        )

    # ------------------------------------------------------------------ units
    def run(self, unit: Unit, *, progress: bool = False):
        """Compute one unit's result (poses, closed-loop outcomes or report rows)."""
        kind, name = unit[:2]
        if kind == "open_loop":
            return self._open_loop(name, progress)
        if kind == "closed_loop":
            return self._closed_loop(name, progress, part=unit[2:] or None)
        if kind == "instruction_following":
            return self._instruction_following()
        if kind == "policy_inputs":
            return input_reliance(
                self.policy, self.store, self.features.policy, split="val", seed=self.setup.seed
            )
        raise ValueError(f"unit: expected a kind in {KINDS}, found {kind!r}")

    def _open_loop(self, name: str, progress: bool) -> MethodPlans:
        """The method's plans for every seed, each seed kept as it finishes."""

        def one_seed(seed: int) -> MethodPlans:
            result = run_open_loop(
                {name: self.method(name)},
                self.open_loop_batch,
                wm_normalizer=self.normalizer,
                generator=self.generator,  # re-seeded per seed and chunk: seeds are independent
                seeds=(seed,),
                batch_size=self.setup.budget.open_loop_batch,
                progress=progress,
                device=self.setup.device,
            )
            return MethodPlans(result.poses[name], result.diagnostics.get(name, {}))

        seeds = self.setup.budget.seeds
        plans = self._in_pieces(
            ("open_loop", name), {f"seed{s}": partial(one_seed, s) for s in seeds}, "seeds"
        )
        diagnostics = [p.diagnostics for p in plans]
        return MethodPlans(
            torch.cat([p.poses for p in plans]),  # (S, N, H, 3)
            {k: torch.cat([d[k] for d in diagnostics]) for k in diagnostics[0]}
            if all(diagnostics)
            else {},
        )

    def _in_pieces(self, unit: Unit, pieces: Mapping[str, Callable[[], object]], what: str):
        """Each piece's result, computed or read back: a piece is stored as it finishes
        (:meth:`ResultCache.save_piece`), so a stopped unit loses only the one it was in."""
        cache = ResultCache(self.setup.layout.evaluation)
        fingerprint = unit_fingerprint(self.setup, unit)
        results = []
        for piece, compute in pieces.items():
            result = cache.load_piece(unit, piece, fingerprint)
            if result is None:
                try:
                    result = compute()
                except KeyboardInterrupt:
                    kept = cache.pieces_folder(unit)
                    raise KeyboardInterrupt(
                        f"stopped with {len(results)} of {len(pieces)} {what} done"
                        + (f", kept in {kept}; run again, it goes on from there" if results else "")
                    ) from None
                cache.save_piece(unit, piece, fingerprint, result)
            results.append(result)
        return results

    def closed_loop_env(
        self, batch: int, *, dataset_seed: int | None = None, behaviours=None
    ) -> NavWorldEnv:
        """NavWorld's closed-loop tasks with the store's camera, in the world model's action
        space: validation worlds of generator ``dataset_seed`` (default: the run's seed)."""
        seed = self.setup.seed if dataset_seed is None else dataset_seed
        camera = renderer_of(self.store.info(0)["metadata"]).config  # as the frames were made
        return NavWorldEnv(
            normalizer=self.normalizer,
            batch_size=batch,
            config=NavWorldEnvConfig(
                resolution=camera.resolution,
                fov_deg=camera.fov_deg,
                supersample=camera.supersample,
                split="val",
                dataset_seed=seed,
                behaviours=tuple(behaviours) if behaviours else None,
            ),
            device=self.setup.device,
            seed=seed,
        )

    def _closed_loop(self, name: str, progress: bool, part: tuple[int, int] | None = None):
        """Every round of tasks, or those of ``part`` = (index, parts)."""
        setup = self.setup
        normalizer = self.normalizer
        batch, rounds = closed_loop_rounds(setup.budget)
        todo = range(rounds) if part is None else part_rounds(*part, rounds)
        env = self.closed_loop_env(batch)
        planner = ClosedLoopPlanner(
            planner=self.method(
                name, plan_cost=setup.budget.closed_loop_plan_cost, closed_loop=True
            ),
            encoder=self.wm_encoder,
            normalizer=normalizer,
            context=self.context_frames,
        )
        unit = ("closed_loop", name, *part) if part is not None else ("closed_loop", name)

        def one_round(r: int) -> ClosedLoopResult:
            results = run_closed_loop(
                env,
                {name: planner},
                rounds=1,
                first_round=r,  # env and generator re-seeded per round: rounds are independent
                seed=setup.seed,
                generator=self.generator,
                progress=progress,
            )
            return results[name]

        outcomes = self._in_pieces(
            unit, {f"round{r}": partial(one_round, r) for r in todo}, "rounds"
        )
        return join_outcomes(outcomes)

    def _instruction_following(self):
        starts = counterfactual_starts(self.store, "val")
        if self.setup.budget.report_starts is not None:
            starts = starts[: self.setup.budget.report_starts]
        return instruction_following_report(
            self.policy,
            self.store,
            self.features.policy,
            split="val",
            episodes=starts,
            generator=torch.Generator().manual_seed(self.setup.seed),
        )


# ---------------------------------------------------------------------- workers
_WORKER: EvaluationContext | None = None


def init_worker(setup: EvaluationSetup) -> None:
    """Build the worker's context (the units' graph initializer)."""
    global _WORKER
    interrupt_once_per_stop()  # a Ctrl-C arrives twice here: directly and passed on
    set_threads(setup.threads)
    _WORKER = EvaluationContext(setup)


def _run_in_worker(unit: Unit):
    return _WORKER.run(unit)


def unit_tasks(
    context: EvaluationContext,
    units: Iterable[Unit],
    *,
    after: Mapping[str, str] | None = None,
    progress: bool = True,
) -> tuple[list[Task], dict[Unit, object]]:
    """The units as graph tasks, and the dict their results land in as they finish.

    ``after`` maps a model (``"world_model"``, ``"policy"``) to the task that
    trains it: a unit waits for the trainings of the models it loads. Once
    they are done, its fingerprint is computed and a cached result with that
    fingerprint is used; else it runs (in a worker: ``context.setup`` is
    rebuilt there; here: ``context.run``) and is written to the cache.
    """
    setup, after = context.setup, dict(after or {})
    units = list(units)
    cache = ResultCache(setup.layout.evaluation)
    results: dict[Unit, object] = {}
    fingerprints: dict[Unit, str] = {}
    cost = {unit: unit_cost(unit, setup.budget) for unit in units}
    bar = None
    advanced = 0.0  # estimated seconds of the units finished (cached or computed)

    def open_bar() -> None:
        nonlocal bar
        if bar is None:  # at the first unit that has to run
            bar = progress_bar(
                total=sum(cost.values()),
                initial=advanced,
                desc=f"evaluation ({len(units)} units)",
                unit="s",
                bar_format="{l_bar}{bar}| {elapsed}<{remaining}{postfix}",  # est. seconds
                disable=not progress,
                leave=False,
            )

    def advance(unit: Unit, note: str) -> None:
        nonlocal advanced
        advanced += cost[unit]
        if bar is not None:
            bar.set_postfix_str(f"{unit[0]} {unit[1]} {note}")
            bar.update(cost[unit])
            if len(results) == len(units):
                bar.close()

    def lookup(unit: Unit):
        fingerprints[unit] = unit_fingerprint(setup, unit)
        cached = cache.load(unit, fingerprints[unit])
        if cached is None:
            open_bar()
        else:
            results[unit] = cached
            advance(unit, "cached")
        return cached

    def done(unit: Unit, result) -> None:
        computed = unit not in results  # else the cached result
        if computed:
            cache.save(unit, fingerprints[unit], result)
        # the pieces a stopped run kept are in the stored unit now (a run stopped after
        # storing it, before this, left them beside its cached result)
        cache.drop_pieces(unit)
        if computed:
            results[unit] = result
            advance(unit, "done")

    tasks = [
        Task(
            unit_task_name(unit),
            _run_in_worker,
            (unit,),
            needs=tuple(after[m] for m in unit_needs(unit) if m in after),
            cost=cost[unit],
            local=lambda unit=unit: context.run(unit),
            lookup=lambda unit=unit: lookup(unit),
            done=lambda result, unit=unit: done(unit, result),
        )
        for unit in units
    ]
    return tasks, results


def run_units(
    context: EvaluationContext,
    units: Iterable[Unit],
    *,
    processes: int = 2,
    progress: bool = True,
) -> dict[Unit, object]:
    """Every unit's result: from the cache when its fingerprint matches, else computed.

    Computed units run longest first, in ``processes`` spawned workers (or in
    this process when ``processes <= 1`` or only one unit is left), and are
    written to the cache as they finish (:func:`unit_tasks` on a graph of
    units alone). The parts of a split closed loop come back joined
    (:func:`merge_parts`).
    """
    units = list(units)
    tasks, results = unit_tasks(context, units, progress=progress)
    run_graph(
        tasks,
        processes=processes,
        initializer=init_worker,
        initargs=(context.setup,),
        prepare=lambda: warm_fingerprints(units),
    )
    return merge_parts(results)


__all__ = [
    "EvaluationContext",
    "EvaluationSetup",
    "Features",
    "Methods",
    "Models",
    "KINDS",
    "ResultCache",
    "UNIT_COST",
    "evaluation_units",
    "file_digest",
    "init_worker",
    "interface_digest",
    "interface_of",
    "merge_parts",
    "run_units",
    "unit_fingerprint",
    "unit_needs",
    "unit_task_name",
    "unit_tasks",
    "warm_fingerprints",
]
