"""The open-loop protocol (docs/architecture.md, "Evaluation") for any planner or baseline.

A window of a validation episode gives the context frames ``o_{t-w+1..t}``,
the goal frame ``o_{t+H}`` and the episode's instruction. A method (any
TensorDictModule that writes ``keys.PLAN``, (..., H, 4) normalised
world-model actions) plans H actions; they are unnormalised with the world
model's statistics, integrated from ``(0, 0, 0)`` and compared with the
ground-truth poses ``p_{t+1..t+H}`` expressed in the frame of ``p_t``.
"""

from __future__ import annotations

import dataclasses
import operator
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase

from pijepa_trl import keys
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.windows import sample_instructions, window_actions, window_poses
from pijepa_trl.geometry import actions_to_poses, relative_poses
from pijepa_trl.metrics import ERROR_KEYS, aggregate, bootstrap_interval, trajectory_errors
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.planners.closed_loop import REST_ACTION
from pijepa_trl.progress import progress_bar

Method = Callable[[TensorDictBase], TensorDictBase]


@dataclass
class OpenLoopBatch:
    """Everything the protocol needs for a set of windows.

    Attributes:
        observations: TensorDict [N] with ``keys.LATENT_CONTEXT`` (N, w, n, d),
            ``keys.LATENT`` (N, n, d) (the start frame), ``keys.ACTION_CONTEXT``
            (N, w, 4) the normalised local actions that led to each context frame
            (the first, which no model reads, is the rest action), ``keys.GOAL_LATENT``
            (N, n, d) and ``keys.INSTRUCTION``.
        gt_poses: (N, H, 3) ground-truth poses 1..H in the start frame.
        windows: (N, 2) ``(episode_index, start)``.
        instructions: the N instructions.
    """

    observations: TensorDict
    gt_poses: torch.Tensor
    windows: torch.Tensor
    instructions: list[str]


def build_open_loop_batch(
    store: EpisodeStore,
    latents,
    windows: torch.Tensor,
    *,
    context: int,
    horizon: int,
    wm_normalizer: BoundsNormalizer,
    instruction_seed: int = 0,
    policy_latents=None,
    dtype: torch.dtype = torch.float32,
) -> OpenLoopBatch:
    """Gather latents, goals, action context, instructions and ground truth for ``windows``.

    Args:
        store: the episode store the windows index.
        latents: a feature cache aligned with ``store`` (``.latents(i, start, stop)``).
        windows: (N, 2) windows of ``context + horizon`` frames.
        context: w, frames of latent context.
        horizon: H.
        wm_normalizer: the world model's local-frame action statistics.
        instruction_seed: seed of the draw among each episode's instruction alternatives.
        policy_latents: the policy's feature cache when its encoder differs from the
            world model's (cross-encoder setups); ``keys.LATENT`` then comes from it.
    """
    windows = torch.as_tensor(windows, dtype=torch.long)
    if context < 1 or horizon < 1:
        raise ValueError(f"context and horizon must be >= 1, found {context} and {horizon}")
    lat_ctx, goal = [], []
    for ep, start in windows.tolist():
        frames = latents.latents(ep, start, start + context + horizon)  # (w+H, n, d)
        lat_ctx.append(torch.as_tensor(np.asarray(frames[:context]), dtype=dtype))
        goal.append(torch.as_tensor(np.asarray(frames[-1]), dtype=dtype))
    lat_ctx = torch.stack(lat_ctx)  # (N, w, n, d)
    if policy_latents is None:
        start_latent = lat_ctx[:, -1]  # (N, n, d)
    else:
        t = windows[:, 1] + context - 1
        start_latent = torch.stack(
            [
                torch.as_tensor(np.asarray(policy_latents.latents(ep, s, s + 1)[0]), dtype=dtype)
                for ep, s in zip(windows[:, 0].tolist(), t.tolist())
            ]
        )  # (N, n_pi, d_pi)
    poses = window_poses(store, windows, context + horizon)  # (N, w+H, 3) world frame
    gt = relative_poses(poses[:, context:], poses[:, context - 1])  # (N, H, 3) start frame
    rest = torch.tensor(REST_ACTION, dtype=dtype).expand(len(windows), 1, 4)  # (N, 1, 4)
    if context > 1:
        led_to = window_actions(store, windows, context, "local").to(dtype)  # (N, w-1, 4)
        past = torch.cat((rest, led_to), dim=1)  # (N, w, 4)
    else:
        past = rest
    past = wm_normalizer.normalize(past).values
    instructions = sample_instructions(
        store,
        windows[:, 0],
        generator=torch.Generator().manual_seed(instruction_seed),
        starts=windows[:, 1] + context - 1,  # pose-labelled stores (GNM): the start's behaviour
    )
    n = len(windows)
    obs = TensorDict(
        {
            keys.LATENT_CONTEXT: lat_ctx,
            keys.LATENT: start_latent,
            keys.ACTION_CONTEXT: past,
            keys.GOAL_LATENT: torch.stack(goal),
            keys.INSTRUCTION: NonTensorStack(*instructions, batch_size=[n]),
        },
        batch_size=[n],
    )
    return OpenLoopBatch(obs, gt.to(dtype), windows, instructions)


def plan_to_poses(plan: torch.Tensor, wm_normalizer: BoundsNormalizer) -> torch.Tensor:
    """(..., H, 4) normalised local actions -> (..., H, 3) poses 1..H from the origin."""
    metric = wm_normalizer.unnormalize(plan)
    return actions_to_poses(metric, "local", circle_tol=None)[..., 1:, :]


@dataclass
class OpenLoopResult:
    """Per-method errors and trajectories.

    Attributes:
        errors: ``{method: {error_key: (N, S)}}`` over windows and seeds.
        poses: ``{method: (S, N, H, 3)}`` predicted poses.
        gt_poses: (N, H, 3).
    """

    errors: dict[str, dict[str, torch.Tensor]]
    poses: dict[str, torch.Tensor]
    gt_poses: torch.Tensor
    diagnostics: dict[str, dict[str, torch.Tensor]] = dataclasses.field(default_factory=dict)
    """``{method: {name: (S, N, ...)}}`` for planners that write their search
    (:func:`plan_diagnostics`), absent for the others."""

    @classmethod
    def from_poses(
        cls,
        poses: Mapping[str, torch.Tensor],
        gt_poses: torch.Tensor,
        diagnostics: Mapping[str, Mapping[str, torch.Tensor]] | None = None,
    ) -> OpenLoopResult:
        """Score predicted poses ``{method: (S, N, H, 3)}`` against ``gt_poses`` (N, H, 3)."""
        errors = {}
        for name, stacked in poses.items():
            errs = trajectory_errors(stacked, gt_poses.expand_as(stacked))  # key -> (S, N)
            errors[name] = {k: errs[k].transpose(0, 1) for k in ERROR_KEYS}  # (N, S)
        diagnostics = {k: dict(v) for k, v in (diagnostics or {}).items() if v}
        return cls(errors=errors, poses=dict(poses), gt_poses=gt_poses, diagnostics=diagnostics)

    def summary(
        self, *, generator: torch.Generator | None = None, n_resamples: int = 1000
    ) -> dict[str, dict[str, dict[str, float]]]:
        """Mean and 95% bootstrap interval over windows of the per-window mean over seeds.

        Every method is resampled with the same window indices (a paired bootstrap,
        from the generator's current state), so its interval does not depend on
        which methods come before it.
        """
        state = None if generator is None else generator.get_state()
        out = {}
        for method, errs in self.errors.items():
            if state is not None:
                generator.set_state(state)
            out[method] = aggregate(
                {k: v.mean(dim=1) for k, v in errs.items()},
                generator=generator,
                n_resamples=n_resamples,
            )
        return out


#: Errors compared pairwise in :meth:`OpenLoopResult.paired`.
PAIRED_KEYS = ("ate_xy_rmse", "ate_xy_final", "ate_hdg_rmse")


def paired_differences(
    errors: Mapping[str, Mapping[str, torch.Tensor]],
    *,
    reference: str,
    error_keys: Sequence[str] = PAIRED_KEYS,
    generator: torch.Generator | None = None,
    n_resamples: int = 1000,
) -> dict[str, dict[str, dict[str, float]]]:
    """Each method's error minus ``reference``'s on the same windows, with a paired bootstrap.

    Marginal intervals of methods that share windows overlap even when one is
    better on nearly every window; the per-window difference is the test that
    sees it. ``errors``: ``{method: {key: (N, S)}}`` (windows, seeds).

    Returns ``{method: {key: {"mean", "low", "high", "wins"}}}`` where ``mean``
    is the mean over windows of (method - reference) after averaging seeds
    (> 0: the reference is better), ``low``/``high`` its 95% interval and
    ``wins`` the fraction of windows where the reference is strictly better.
    """
    if reference not in errors:
        raise ValueError(f"reference: expected one of {sorted(errors)}, found {reference!r}")
    state = None if generator is None else generator.get_state()
    out = {}
    for method, errs in errors.items():
        if method == reference:
            continue
        out[method] = {}
        for key in error_keys:
            diff = errs[key].mean(dim=1) - errors[reference][key].mean(dim=1)  # (N,)
            if state is not None:
                generator.set_state(state)  # the same resampled windows for every method
            mean, low, high = bootstrap_interval(diff, n_resamples=n_resamples, generator=generator)
            out[method][key] = {
                "mean": mean,
                "low": low,
                "high": high,
                "wins": float((diff > 0).double().mean()),
            }
    return out


@dataclass
class MethodPlans:
    """One method's open-loop output: its poses and, for planners that search, diagnostics."""

    poses: torch.Tensor
    """(S, N, H, 3) predicted poses per seed and window."""
    diagnostics: dict[str, torch.Tensor] = dataclasses.field(default_factory=dict)
    """``{name: (S, N, ...)}`` from :func:`plan_diagnostics` (empty for non-planners)."""


#: What :func:`plan_diagnostics` records per window, for planners that write their search.
DIAGNOSTIC_KEYS = ("cost_first", "cost_last", "plan_cost", "shift", "prior_mean_poses")


def plan_diagnostics(out: TensorDictBase, wm_normalizer: BoundsNormalizer) -> dict | None:
    """Per-window search diagnostics of one planner call, or None if it wrote none.

    ``cost_first`` / ``cost_last``: mean candidate cost at MPPI's first and last
    iteration (N,); ``plan_cost``: the returned plan's cost; ``shift``: mean
    absolute difference between the plan and the prior mean (normalised action
    units); ``prior_mean_poses`` (N, H, 3): where the prior mean alone would go,
    to tell whether the search improved on it in true error.
    """
    names = out.keys(include_nested=True)
    if keys.PLAN_COSTS not in names or keys.PRIOR_MEAN not in names:
        return None
    costs = out[keys.PLAN_COSTS].detach().float().cpu()  # (N, J, C)
    finite = torch.where(torch.isfinite(costs), costs, torch.nan)
    plan = out[keys.PLAN].detach().float().cpu()
    prior = out[keys.PRIOR_MEAN].detach().float().cpu()  # (N, H, A)
    return {
        "cost_first": finite[:, 0].nanmean(-1),
        "cost_last": finite[:, -1].nanmean(-1),
        "plan_cost": out[keys.PLAN_COST].detach().float().cpu(),
        "shift": (plan - prior).abs().mean((-1, -2)),
        "prior_mean_poses": plan_to_poses(prior, wm_normalizer),
    }


#: Planning seeds take the low 16 bits of a batch's generator seed, the batch's index the
#: next 16: the CPU generator (mt19937) keeps only a seed's low 32 bits.
SEED_BITS = 16


def check_planning_seed(seed, name: str = "seeds") -> int:
    """``seed`` as an int (any integer type); ``ValueError`` unless it lies in [0, 2**16)."""
    try:
        value = operator.index(seed) if not isinstance(seed, bool) else None
    except TypeError:
        value = None
    if value is None or not 0 <= value < 2**SEED_BITS:
        raise ValueError(f"{name}: expected integers in [0, 2**{SEED_BITS}), found {seed!r}")
    return value


def chunk_seed(seed: int, index: int) -> int:
    """The generator seed of the ``index``-th batch of windows under planning seed ``seed``.

    Re-seeding every batch keeps common random numbers across methods: with one
    seed per planning seed, the draws of a batch would depend on how many numbers
    the method drew for the batches before it (MPPI draws many, Octo-WM none), so
    two methods' policies would sample differently on every window past the first
    batch and their paired difference would carry the samples' noise. Batch 0
    keeps the planning seed itself; later batches put their index above the
    seed's 16 bits, so no two (seed, batch) pairs share a seed.
    """
    seed = check_planning_seed(seed)
    if not 0 <= index < 2**SEED_BITS:
        raise ValueError(f"index: expected a batch index in [0, 2**{SEED_BITS}), found {index}")
    return seed | (index << SEED_BITS)


def seeded_chunks(
    generator: torch.Generator, seed: int, n: int, batch_size: int
) -> Iterator[slice]:
    """The batches of ``n`` windows, ``batch_size`` at a time, ``generator`` re-seeded
    (:func:`chunk_seed`) before each is yielded: how every open-loop planner is run."""
    for index, start in enumerate(range(0, n, batch_size)):
        generator.manual_seed(chunk_seed(seed, index))
        yield slice(start, min(start + batch_size, n))


def run_open_loop(
    methods: Mapping[str, Method],
    batch: OpenLoopBatch,
    *,
    wm_normalizer: BoundsNormalizer,
    generator: torch.Generator,
    seeds: Sequence[int] = (0, 1, 2),
    batch_size: int = 64,
    prepare: Callable[[TensorDictBase], TensorDictBase] | None = None,
    progress: bool = True,
    device: torch.device | str | None = None,
) -> OpenLoopResult:
    """Run every method on every window for every seed and score its plans.

    Args:
        methods: ``{name: module}``; each reads an observation TensorDict and writes ``keys.PLAN``.
        batch: from :func:`build_open_loop_batch`.
        wm_normalizer: to unnormalise the plans.
        generator: the generator the methods sample with; re-seeded before each
            method's every batch of windows (:func:`chunk_seed`), so every method sees
            the same seeds, and each batch the same draws whatever the methods drew
            before it: methods that sample the policy first (Octo, Octo-WM, PiJEPA)
            start from the same policy samples on every window.
        seeds: planner seeds.
        batch_size: windows planned per call (all planners plan a batch in one call).
        prepare: maps an observation TensorDict to the methods' input (e.g. ``env.reset``).
        device: where the methods run (observations are moved there, plans back to the CPU).
    """
    if not methods:
        raise ValueError("methods: expected at least one method, found none")
    n = batch.observations.shape[0]
    poses: dict[str, torch.Tensor] = {}
    diagnostics: dict[str, dict[str, torch.Tensor]] = {}
    total = len(methods) * len(seeds) * -(-n // batch_size)
    bar = progress_bar(total=total, desc="open-loop", disable=not progress, leave=False)
    for name, method in methods.items():
        per_seed, diag_per_seed = [], []
        for seed in seeds:
            plans, diags = [], []
            for sl in seeded_chunks(generator, seed, n, batch_size):
                td = batch.observations[sl].clone()
                if device is not None:
                    td = td.to(device)
                if prepare is not None:
                    td = prepare(td)
                with torch.no_grad():
                    out = method(td)
                plans.append(out[keys.PLAN].detach().to("cpu", batch.gt_poses.dtype))
                diags.append(plan_diagnostics(out, wm_normalizer))
                bar.update()
            per_seed.append(plan_to_poses(torch.cat(plans), wm_normalizer))  # (N, H, 3)
            if all(d is not None for d in diags):
                diag_per_seed.append({k: torch.cat([d[k] for d in diags]) for k in diags[0]})
        poses[name] = torch.stack(per_seed)  # (S, N, H, 3)
        if len(diag_per_seed) == len(seeds):
            diagnostics[name] = {
                k: torch.stack([d[k] for d in diag_per_seed]) for k in DIAGNOSTIC_KEYS
            }  # (S, N, ...)
    bar.close()
    return OpenLoopResult.from_poses(poses, batch.gt_poses, diagnostics)
