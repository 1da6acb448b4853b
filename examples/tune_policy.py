"""Compare policies' instruction following on a tuning split, never on the validation starts.

Reads a finished ``examples/plan_cast.py --out`` folder (its policy, encoder and
store's camera), generates NavWorld worlds of another generator seed
(``--tuning-seed``; neither the run's training nor its validation worlds; the
store is shared with ``examples/tune_planner.py``) and scores each policy's
sampled chunks on the counterfactual starts of that store's ``--split``, per
behaviour, with 95% intervals that resample whole episodes. Its train split
holds about nine times the starts of its validation split, which is what makes
the intervals of the wall behaviours narrow enough to choose with (docs/results.md,
"Why walls miss, and what did not fix it").

    python examples/tune_policy.py --out runs/plan_cast \\
        --policy guided=runs/guided/policy --guidance 1 2

Every policy must read the run's encoder (its latents are what gets encoded).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from contextlib import ExitStack
from pathlib import Path

import torch

from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.evaluation.pipeline import layout_of
from pijepa_trl.evaluation.tuning import (
    add_tuning_arguments,
    check_tuning_run,
    tuning_features,
    tuning_run_config,
    tuning_store,
)
from pijepa_trl.folder_lock import hold_for_script
from pijepa_trl.io import atomic_write_json
from pijepa_trl.policy.diffusion import VARIANCES
from pijepa_trl.policy.module import OctoPolicyModule
from pijepa_trl.policy.report import counterfactual_starts, instruction_following_report
from pijepa_trl.policy.train import load_policy


def load_variants(
    policies: dict[str, Path], *, variance: str, guidances: list[float]
) -> dict[str, OctoPolicyModule]:
    """``{"NAME, guidance w": module}``: each policy sampling at each guidance weight; a
    policy trained without instruction dropout has nothing to guide with, so it samples
    plainly (``"NAME"``)."""
    variants = {}
    for name, path in policies.items():
        base = load_policy(path, variance=variance)
        if base.policy.config.instruction_dropout <= 0:
            variants[name] = base
            continue
        for w in guidances:
            label = name if len(guidances) == 1 else f"{name}, guidance {w:g}"
            variants[label] = base.with_sampling(guidance=w)
    return variants


def score(
    variants: dict[str, OctoPolicyModule],
    store: EpisodeStore,
    features,
    *,
    split: str,
    seed: int = 0,
) -> dict[str, list[dict]]:
    """Each variant's instruction-following rows on the counterfactual starts of ``split``
    (the same starts, cases and noise seed for every variant)."""
    starts = counterfactual_starts(store, split)
    results = {}
    for label, policy in variants.items():
        rows = instruction_following_report(
            policy,
            store,
            features,
            split=split,
            episodes=starts,
            generator=torch.Generator().manual_seed(seed),
        )
        results[label] = [dataclasses.asdict(row) for row in rows]
    return results


def table(results: dict[str, list[dict]]) -> str:
    """Markdown: a row per behaviour, a column per variant (accuracy [95%])."""
    names = list(results)
    behaviours = [row["behaviour"] for row in next(iter(results.values()))]
    lines = [
        "| behaviour | episodes | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for i, behaviour in enumerate(behaviours):
        cells = [
            f"{r[i]['accuracy']:.3f} [{r[i]['accuracy_low']:.2f}, {r[i]['accuracy_high']:.2f}]"
            for r in results.values()
        ]
        episodes = next(iter(results.values()))[i]["episodes"]
        lines.append(f"| {behaviour} | {episodes} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _policy_arg(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=PATH, found {text!r}")
    return name, Path(path)


def main(argv: list[str] | None = None) -> int:
    with ExitStack() as held:  # the run folder's lock, held to the end (folder_lock)
        return _main(argv, held)


def _main(argv: list[str] | None, held: ExitStack) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_tuning_arguments(p, episodes=2048)
    p.add_argument(
        "--policy",
        type=_policy_arg,
        action="append",
        metavar="NAME=PATH",
        help="another policy checkpoint (file or training folder) to score beside the run's "
        "(repeatable)",
    )
    p.add_argument("--no-run-policy", dest="run_policy", action="store_false")
    p.add_argument("--split", choices=("train", "val"), default="train")
    p.add_argument(
        "--variance",
        choices=VARIANCES,
        default=None,
        help="the policy's DDPM sampling variance (default: the run's budget.policy_variance)",
    )
    p.add_argument(
        "--guidance",
        type=float,
        nargs="+",
        default=[1.0],
        help="classifier-free guidance weights, for the policies trained with instruction "
        "dropout (the others sample without)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the policy's sampling noise")
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    a = p.parse_args(argv)
    out = check_tuning_run(p, a)
    hold_for_script(p, out, held)  # a run still being written is not read
    if any(not math.isfinite(w) or w < 0 for w in a.guidance):
        p.error(f"--guidance: expected finite weights >= 0, found {a.guidance}")
    config = tuning_run_config(p, a)
    layout = layout_of(config)
    policies = {"run": layout.policy_checkpoint} if a.run_policy else {}
    policies.update(dict(a.policy or []))
    if not policies:
        p.error("no policy to score: give --policy NAME=PATH or keep the run's")
    missing = [str(path) for path in policies.values() if not Path(path).exists()]
    if missing:
        p.error(f"--policy: expected existing checkpoints, found none at {missing}")
    variance = a.variance or config.budget.policy_variance
    try:
        variants = load_variants(policies, variance=variance, guidances=a.guidance)
    except (ValueError, FileNotFoundError) as e:  # e.g. a folder without checkpoint.pt
        p.error(str(e))
    torch.set_num_threads(a.threads)
    root = tuning_store(
        out, seed=a.tuning_seed, episodes=a.episodes, progress=a.progress, like=layout.store
    )
    features = tuning_features(
        root, layout.features(config.encoder_name), progress=a.progress, name=config.encoder_name
    )
    store = EpisodeStore(root)
    try:
        results = score(variants, store, features, split=a.split, seed=a.seed)
    except ValueError as e:  # a policy of another encoder, a store without counterfactual pairs
        p.error(str(e))
    print(
        f"tuning worlds: seed {a.tuning_seed}, the {a.split} split's counterfactual starts; "
        f"sampled with the {variance!r} variance"
    )
    print(table(results))
    if a.json is not None:
        atomic_write_json(a.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
