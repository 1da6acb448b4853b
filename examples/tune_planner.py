"""Tune the planners' settings on a separate tuning split, never on the validation windows.

Reads a finished ``examples/plan_cast.py --out`` folder (its world model,
policy and encoder) and scores MPPI settings on NavWorld worlds of another
generator seed (``--tuning-seed``; neither the run's training nor its
validation worlds), in the open-loop protocol of the main job. Every variant
is compared with Octo window by window (paired bootstrap). The main job's
departures from the paper's MPPI settings were chosen with this script; its
table is in docs/results.md.

    python examples/tune_planner.py --out runs/plan_cast --windows 128 \\
        --variant paper '{}' --variant wide '{"std_max": 0.5}'
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import ExitStack
from pathlib import Path

import torch

from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.evaluation.config import PlanCastConfig
from pijepa_trl.evaluation.methods import build_methods
from pijepa_trl.evaluation.open_loop import (
    build_open_loop_batch,
    paired_differences,
    run_open_loop,
)
from pijepa_trl.evaluation.pipeline import layout_of
from pijepa_trl.evaluation.stages import load_models
from pijepa_trl.evaluation.tuning import (
    add_tuning_arguments,
    check_tuning_run,
    tuning_features,
    tuning_run_config,
    tuning_store,
)
from pijepa_trl.evaluation.windows import instructed_eval_windows
from pijepa_trl.folder_lock import hold_for_script
from pijepa_trl.io import atomic_write_json
from pijepa_trl.planners import MPPIConfig
from pijepa_trl.policy.diffusion import VARIANCES
from pijepa_trl.world_model import JEPAWorldModelEnv

#: Variants scored when no --variant is given: the paper's settings and the main job's candidates.
DEFAULT_VARIANTS = {
    "paper": {},
    "keep": {"keep_prior_samples": True},
    "keep+best": {"keep_prior_samples": True, "selection": "best"},
    "wide": {"std_max": 0.3},
    "wide+keep+best": {"std_max": 0.3, "keep_prior_samples": True, "selection": "best"},
    "wide+keep+best+circle": {
        "std_max": 0.3,
        "keep_prior_samples": True,
        "selection": "best",
        "heading_on_circle": True,
    },
}


def run(
    out: Path,
    variants: dict[str, dict],
    *,
    seed: int,
    episodes: int,
    windows: int,
    seeds: list[int],
    planners: tuple[str, ...],
    progress: bool,
    policy_variance: str | None = None,
) -> dict:
    config = PlanCastConfig.from_run(out)
    variance = policy_variance or config.budget.policy_variance
    layout = layout_of(config)
    store_root = tuning_store(
        out, seed=seed, episodes=episodes, progress=progress, like=layout.store
    )
    features = tuning_features(
        store_root,
        layout.features(config.encoder_name),
        progress=progress,
        name=config.encoder_name,
    )
    generator = torch.Generator().manual_seed(0)
    predictor, normalizer, policy = load_models(
        layout,
        device="cpu",
        generator=generator,
        variance=variance,
        guidance=config.budget.policy_guidance,
    )
    store = EpisodeStore(store_root)
    horizon = MPPIConfig().horizon
    picked = torch.cat(
        [
            instructed_eval_windows(
                store,
                split=split,
                context=predictor.config.window,
                horizon=horizon,
                count=windows,
                seed=0,
            )
            for split in ("train", "val")
        ]
    )[:windows]
    batch = build_open_loop_batch(
        store,
        features,
        picked,
        context=predictor.config.window,
        horizon=horizon,
        wm_normalizer=normalizer,
    )
    env = JEPAWorldModelEnv(predictor=predictor)
    methods = {}
    base, _ = build_methods(
        wm_env=env,
        policy=policy,
        wm_normalizer=normalizer,
        generator=generator,
        names=("Octo", "Octo-WM"),
    )
    methods.update(base)
    for name, overrides in variants.items():
        built, _ = build_methods(
            wm_env=env,
            policy=policy,
            wm_normalizer=normalizer,
            generator=generator,
            mppi=MPPIConfig(**overrides),
            names=planners,
        )
        for method, module in built.items():
            methods[f"{method} [{name}]"] = module
    result = run_open_loop(
        methods,
        batch,
        wm_normalizer=normalizer,
        generator=generator,
        seeds=seeds,
        progress=progress,
    )
    summary = result.summary(generator=torch.Generator().manual_seed(0))
    paired = paired_differences(
        result.errors, reference="Octo", generator=torch.Generator().manual_seed(0)
    )
    return {
        "tuning_seed": seed,
        "windows": int(len(picked)),
        "seeds": seeds,
        "variants": variants,
        "policy_variance": variance,
        "ate_xy_final": {m: s["ate_xy_final"]["mean"] for m, s in summary.items()},
        "minus_octo": {m: p["ate_xy_final"] for m, p in paired.items()},
    }


def main(argv: list[str] | None = None) -> int:
    with ExitStack() as held:  # the run folder's lock, held to the end (folder_lock)
        return _main(argv, held)


def _main(argv: list[str] | None, held: ExitStack) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_tuning_arguments(p, episodes=256)
    p.add_argument("--windows", type=int, default=128, help="tuning windows")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument(
        "--variant",
        nargs=2,
        action="append",
        metavar=("NAME", "JSON"),
        help="an MPPIConfig override set, e.g. --variant wide '{\"std_max\": 0.5}' (repeatable)",
    )
    scored = p.add_mutually_exclusive_group()
    scored.add_argument(
        "--default-mppi", action="store_true", help="also score Default MPPI per variant"
    )
    scored.add_argument(
        "--default-mppi-only",
        action="store_true",
        help="score Default MPPI alone per variant (not PiJEPA)",
    )
    p.add_argument(
        "--policy-variance",
        choices=VARIANCES,
        default=None,
        help="the policy's DDPM sampling variance (default: the run's budget.policy_variance)",
    )
    a = p.parse_args(argv)
    out = check_tuning_run(p, a)
    hold_for_script(p, out, held)  # a run still being written is not read
    if a.windows < 1:
        p.error(f"--windows: expected >= 1, found {a.windows}")
    if len(set(a.seeds)) != len(a.seeds):  # a seed twice would count its windows twice
        p.error(f"--seeds: expected distinct seeds, found {a.seeds}")
    try:
        variants = {name: json.loads(text) for name, text in a.variant} if a.variant else None
        for overrides in (variants or {}).values():
            MPPIConfig(**overrides)  # validate before any work
    except (json.JSONDecodeError, TypeError, ValueError) as e:
        p.error(f"--variant: expected NAME and a JSON object of MPPIConfig fields ({e})")
    tuning_run_config(p, a)
    planners = ("PiJEPA", "MPPI") if a.default_mppi else ("PiJEPA",)  # scored per variant
    if a.default_mppi_only:
        planners = ("MPPI",)
    torch.set_num_threads(a.threads)
    result = run(
        out,
        variants or DEFAULT_VARIANTS,
        seed=a.tuning_seed,
        episodes=a.episodes,
        windows=a.windows,
        seeds=a.seeds,
        planners=planners,
        progress=a.progress,
        policy_variance=a.policy_variance,
    )
    print(
        f"tuning worlds: seed {result['tuning_seed']}, {result['windows']} windows x "
        f"{len(a.seeds)} seeds; the policy samples with the {result['policy_variance']!r} variance"
    )
    print("| Method | ATE XY Final (m) | - Octo, paired 95% | windows better than Octo |")
    print("|---|---|---|---|")
    for name, value in result["ate_xy_final"].items():
        d = result["minus_octo"].get(name)
        diff = f"{d['mean']:+.4f} [{d['low']:+.4f}, {d['high']:+.4f}]" if d else ""
        wins = f"{1 - d['wins']:.2f}" if d else ""
        print(f"| {name} | {value:.4f} | {diff} | {wins} |")
    atomic_write_json(out / "tuning" / f"seed-{a.tuning_seed}" / "tuning.json", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
