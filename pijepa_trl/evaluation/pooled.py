"""Pool the main job's results over several runs, e.g. NavWorld worlds of several generator seeds.

One run's paired intervals say how sure a margin is on *its* worlds; a claim
about the method needs it on worlds it was not tuned on. Given the output
folders of several runs (``pijepa plan --seed S --out runs/sS``), this module
reads their per-case files (:mod:`pijepa_trl.evaluation.cases`) and reports,
for the reference method (PiJEPA) against every other one:

* per run, the paired differences exactly as that run's ``results.md`` gives
  them (same bootstrap, same resampling seed);
* pooled, the mean over runs of each run's mean (every run weighs the same,
  whatever its number of windows or tasks), with a stratified paired bootstrap:
  each resample redraws the windows (tasks) of every run from that run alone,
  the same draws for every method. Worlds are then fixed, not sampled: the
  interval is about these runs' worlds, and the spread between runs is shown
  beside it.

Open loop: the chosen error (default ATE XY Final), averaged over a window's
planning seeds, and its relative difference ``(ref - method) / method``.
Closed loop: the success rate and the final distance.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import torch

from pijepa_trl.configuration import CONFIG_NAME, field_defaults, flatten_json
from pijepa_trl.evaluation.between_runs import (
    between_runs,
    between_runs_markdown,
    run_diagnostics,
)
from pijepa_trl.evaluation.cases import (
    CLOSED_LOOP_CASES,
    OPEN_LOOP_CASES,
    read_closed_loop_cases,
    read_open_loop_cases,
)
from pijepa_trl.evaluation.closed_loop import (
    ClosedLoopResult,
    failure_summary,
    failure_table,
    join_outcomes,
    paired_closed_loop,
)
from pijepa_trl.evaluation.open_loop import paired_differences
from pijepa_trl.metrics import ERROR_KEYS, percentile_interval

REFERENCE = "PiJEPA"


@dataclass
class RunCases:
    """One run's per-case results."""

    name: str
    seed: int | None
    open_loop: dict[str, dict[str, torch.Tensor]]
    """``{method: {error key: (N, S)}}`` windows x planning seeds."""
    closed_loop: dict[str, ClosedLoopResult]
    """``{method: result}``; empty when the run had no closed loop."""
    settings: dict | None = None
    """The run's ``config.json`` (None when it has none)."""
    diagnostics: dict[str, float] = field(default_factory=dict)
    """Its own figures a margin may follow (:func:`~pijepa_trl.evaluation.between_runs.run_diagnostics`)."""

    @property
    def windows(self) -> int:
        return next(iter(self.open_loop.values()))[ERROR_KEYS[0]].shape[0]

    @property
    def tasks(self) -> int:
        return next(iter(self.closed_loop.values())).success.numel() if self.closed_loop else 0


def read_run_config(folder: str | Path) -> dict | None:
    """A run's ``config.json`` (None when it has none or it is not a JSON object)."""
    try:
        config = json.loads((Path(folder) / CONFIG_NAME).read_text())
    except (OSError, ValueError):
        return None
    return config if isinstance(config, dict) else None


def _run_seed(config: dict | None) -> int | None:
    """The command's ``--seed`` (the main job's or ``pijepa evaluate``'s; None if none)."""
    if not config:
        return None
    section = next(iter(config.values()))
    seed = section.get("seed") if isinstance(section, dict) else None
    return seed if isinstance(seed, int) else None


# Settings that differ between runs of one experiment by nature: the seed (the world's and
# the trainers' it sets), where a run reads and writes, and how it runs. Paths are not
# compared: the same weights or store may lie at another path on another machine.
_PER_RUN = frozenset(
    {
        "seed",
        "out",
        "data",
        "features",
        "policy_features",
        "world_model",
        "policy",
        "threads",
        "device",
        "parallel_training",
        "parallel_evaluation",
        "progress",
    }
)
_PER_TRAINER = frozenset(
    {
        "seed",
        "out_dir",
        "exp_name",
        "device",
        "progress",
        "resume",
        "logger",
        "log_every",
        "ckpt_every",
    }
)


def _is_per_run(parts: tuple[str, ...], leaf) -> bool:
    """Whether the config key ``parts`` (section first) may differ between pooled runs."""
    key = parts[-1]
    if key == "weights" or key.endswith("_weights"):  # weight files: paths
        return not isinstance(leaf, dict)
    if len(parts) == 2 and key in _PER_RUN:  # the command's own fields
        return not isinstance(leaf, dict)  # (plan's world_model and policy are sections)
    return len(parts) > 2 and parts[-2] == "trainer" and key in _PER_TRAINER


def settings_differences(configs: Sequence[dict | None], names: Sequence[str]) -> list[str]:
    """How each run's settings differ from the first run's, the per-run ones left out.

    Pooling over worlds means one method measured on several worlds: runs whose
    planner, budget or training differ (a smoke run beside a full one, another
    ``--mppi``) pool into a number no single setting produced. Returns one line
    per difference, ``"run: key first -> this"`` (``"run: no config.json"`` when a
    run has none, ``"run: command"`` when another command made it); empty when
    every run shares its settings but the seed, paths and resources.
    """
    flat = [None if c is None else flatten_json(c, _is_per_run) for c in configs]
    if flat[0] is None:
        return [f"{names[0]}: no {CONFIG_NAME}"]
    differ = []
    for name, config, other in zip(names[1:], configs[1:], flat[1:], strict=True):
        if other is None:
            differ.append(f"{name}: no {CONFIG_NAME}")
            continue
        if sorted(config) != sorted(configs[0]):
            differ.append(f"{name}: command {'/'.join(configs[0])} -> {'/'.join(config)}")
            continue
        for key in sorted(set(flat[0]) | set(other)):
            first, this = flat[0].get(key, _ABSENT), other.get(key, _ABSENT)
            if first != this and not _added_at_its_default(key, first, this):
                differ.append(f"{name}: {key} {first!r} -> {this!r}")
    return differ


_ABSENT = "<absent>"


def _added_at_its_default(key: str, first, this) -> bool:
    """A field one run's config lacks was added to the code after that run; it matches the
    other run's value when that is the field's declared default, which is the behaviour the
    older run had (as :func:`~pijepa_trl.configuration.config_diff` rules for reuse)."""
    if _ABSENT not in (first, this):
        return False
    present = this if first == _ABSENT else first
    defaults = _command_defaults()
    return key in defaults and defaults[key] == present


@cache
def _command_defaults() -> dict:
    """The declared defaults of the commands whose runs are pooled (``plan``, ``evaluate``)."""
    # imported here: the commands' config module imports this one (check_pool_reference)
    from pijepa_trl.evaluation.config import EvaluateConfig, PlanCastConfig

    return {
        **field_defaults(PlanCastConfig, "plan."),
        **field_defaults(EvaluateConfig, "evaluate."),
    }


def _success_radii(folder: Path) -> dict[str, float]:
    """Each method's closed-loop success radius from the run's ``summary.json`` (the CSV
    does not repeat it; empty for runs from before it was reported)."""
    try:
        failures = json.loads((folder / "summary.json").read_text()).get("closed_loop_failures")
    except (OSError, ValueError, AttributeError):
        return {}
    if not isinstance(failures, dict):
        return {}
    return {
        m: float(f["success_radius"])
        for m, f in failures.items()
        if isinstance(f, dict) and isinstance(f.get("success_radius"), int | float)
    }


def load_run(folder: str | Path) -> RunCases:
    """Read a main-job output folder (its ``open_loop_windows.csv``, and
    ``closed_loop_tasks.csv`` when it ran the closed loop)."""
    folder = Path(folder)
    errors, _ = read_open_loop_cases(folder / OPEN_LOOP_CASES)
    closed = {}
    if (folder / CLOSED_LOOP_CASES).is_file():
        closed = read_closed_loop_cases(folder / CLOSED_LOOP_CASES)
        for method, radius in _success_radii(folder).items():
            if method in closed:
                closed[method].success_radius = radius
    config = read_run_config(folder)
    return RunCases(
        name=folder.name,
        seed=_run_seed(config),
        open_loop=errors,
        closed_loop=closed,
        settings=config,
        diagnostics=run_diagnostics(folder),
    )


def check_pool_settings(metric: str, n_resamples: int) -> None:
    """``ValueError`` unless ``metric`` is a trajectory error and ``n_resamples`` >= 100."""
    if metric not in ERROR_KEYS:
        raise ValueError(f"metric: expected one of {list(ERROR_KEYS)}, found {metric!r}")
    if n_resamples < 100:
        raise ValueError(f"resamples: expected >= 100, found {n_resamples}")


def check_pool_reference(folders: Sequence[str | Path], reference: str) -> None:
    """``ValueError`` unless every run holds the same open-loop methods, ``reference``
    among them (each run's ``open_loop_windows.csv``: read before any work)."""
    _check_methods([load_run(f) for f in folders], reference)


def _check_methods(runs: Sequence[RunCases], reference: str) -> list[str]:
    """The open-loop methods every run shares, reference last; errors if they differ."""
    if not runs:
        raise ValueError("runs: expected at least one run, found none")
    first = list(runs[0].open_loop)
    for run in runs[1:]:
        if sorted(run.open_loop) != sorted(first):
            raise ValueError(
                f"runs {runs[0].name!r} and {run.name!r}: expected the same methods, found "
                f"{sorted(first)} and {sorted(run.open_loop)}"
            )
    if reference not in first:
        raise ValueError(f"reference: expected one of {sorted(first)}, found {reference!r}")
    return [m for m in first if m != reference] + [reference]


def _stratified_means(
    values: Sequence[Mapping[str, torch.Tensor]],
    *,
    n_resamples: int,
    generator: torch.Generator,
) -> dict[str, torch.Tensor]:
    """Equal-weight mean over runs of each method's per-case values, redrawn within each run.

    ``values``: per run ``{method: (N_r,)}``. Returns ``{method: (n_resamples,)}``; the
    same draws serve every method of a run, so differences stay paired.
    """
    totals: dict[str, torch.Tensor] = {}
    for per_method in values:
        n = next(iter(per_method.values())).numel()
        idx = torch.randint(0, n, (n_resamples, n), generator=generator)
        for method, v in per_method.items():
            means = v.double()[idx].mean(dim=1)  # (n_resamples,)
            totals[method] = totals.get(method, 0) + means
    return {m: t / len(values) for m, t in totals.items()}


def pool_runs(
    runs: Sequence[RunCases],
    *,
    reference: str = REFERENCE,
    metric: str = "ate_xy_final",
    n_resamples: int = 2000,
    generator: torch.Generator | None = None,
) -> dict:
    """Per-run and pooled paired differences, ``reference`` minus each method.

    Open loop on ``metric`` (< 0: the reference errs less), closed loop on the
    success rate (> 0: it succeeds more often) and the final distance. Each pooled
    difference also counts ``runs_excluding_zero``: the runs whose own interval lies
    on the reference's side of 0 (below it in the open loop, above it in the closed
    loop). With two runs or more, ``between_runs`` holds the margins' spread between
    runs and their correlation with each run's own figures
    (:func:`~pijepa_trl.evaluation.between_runs.between_runs`). Returns a JSON-ready
    dict; :func:`pooled_markdown` renders it.
    """
    check_pool_settings(metric, n_resamples)
    methods = _check_methods(runs, reference)
    others = methods[:-1]
    generator = generator or torch.Generator().manual_seed(0)

    open_rows, open_values = [], []
    for run in runs:
        per_window = {m: run.open_loop[m][metric].mean(dim=1) for m in methods}  # (N,) each
        open_values.append(per_window)
        # as the run's results.md: method - reference, its own bootstrap seed
        paired = paired_differences(
            run.open_loop,
            reference=reference,
            error_keys=(metric,),
            generator=torch.Generator().manual_seed(0),
        )
        open_rows.append(
            {
                "run": run.name,
                "seed": run.seed,
                "windows": run.windows,
                "diagnostics": dict(run.diagnostics),
                "means": {m: float(per_window[m].mean()) for m in methods},
                "diffs": {
                    m: {
                        "mean": -paired[m][metric]["mean"],
                        "low": -paired[m][metric]["high"],
                        "high": -paired[m][metric]["low"],
                        "relative": -paired[m][metric]["mean"] / float(per_window[m].mean()),
                    }
                    for m in others
                },
            }
        )
    boot = _stratified_means(open_values, n_resamples=n_resamples, generator=generator)
    pooled_means = {m: sum(r["means"][m] for r in open_rows) / len(runs) for m in methods}
    open_pooled = {"means": pooled_means, "diffs": {}}
    for m in others:
        diff = boot[reference] - boot[m]  # (n_resamples,)
        low, high = percentile_interval(diff)
        rel_low, rel_high = percentile_interval(diff / boot[m])
        mean = pooled_means[reference] - pooled_means[m]
        open_pooled["diffs"][m] = {
            "mean": mean,
            "low": low,
            "high": high,
            "relative": mean / pooled_means[m],
            "relative_low": rel_low,
            "relative_high": rel_high,
            "runs_excluding_zero": sum(r["diffs"][m]["high"] < 0 for r in open_rows),
        }

    result = {
        "reference": reference,
        "metric": metric,
        "runs": len(runs),
        "n_resamples": n_resamples,
        "settings_differ": settings_differences([r.settings for r in runs], [r.name for r in runs]),
        "open_loop": {"per_run": open_rows, "pooled": open_pooled},
    }
    closed_runs = [r for r in runs if r.closed_loop]
    if closed_runs:
        result["closed_loop"] = _pool_closed_loop(
            closed_runs, reference=reference, n_resamples=n_resamples, generator=generator
        )
    if len(runs) > 1:  # drawn after every bootstrap: the pooled intervals do not move
        result["between_runs"] = between_runs(result, generator=generator)
    return result


def _pool_closed_loop(
    runs: Sequence[RunCases], *, reference: str, n_resamples: int, generator: torch.Generator
) -> dict:
    names = [m for m in runs[0].closed_loop if m != reference] + [reference]
    rows, success_values, distance_values = [], [], []
    for run in runs:
        if sorted(run.closed_loop) != sorted(names):
            raise ValueError(
                f"run {run.name!r}: expected the closed-loop methods {sorted(names)}, found "
                f"{sorted(run.closed_loop)}"
            )
        sizes = {m: r.success.numel() for m, r in run.closed_loop.items()}
        if len(set(sizes.values())) != 1:
            raise ValueError(
                f"run {run.name!r}: expected every closed-loop method on the same tasks, "
                f"found {sizes} tasks"
            )
        success_values.append({m: run.closed_loop[m].success.float() for m in names})
        distance_values.append({m: run.closed_loop[m].final_distance for m in names})
        paired = paired_closed_loop(
            run.closed_loop, reference=reference, generator=torch.Generator().manual_seed(0)
        )
        rows.append(
            {
                "run": run.name,
                "seed": run.seed,
                "tasks": run.tasks,
                "diagnostics": dict(run.diagnostics),
                "success_rate": {m: float(success_values[-1][m].mean()) for m in names},
                "diffs": {m: paired[m] for m in names if m != reference},
            }
        )
    success = _stratified_means(success_values, n_resamples=n_resamples, generator=generator)
    distance = _stratified_means(distance_values, n_resamples=n_resamples, generator=generator)
    rates = {m: sum(r["success_rate"][m] for r in rows) / len(rows) for m in names}
    pooled = {"success_rate": rates, "diffs": {}}
    for m in names[:-1]:
        s_low, s_high = percentile_interval(success[reference] - success[m])
        d_low, d_high = percentile_interval(distance[reference] - distance[m])
        pooled["diffs"][m] = {
            "success_diff": rates[reference] - rates[m],
            "success_diff_low": s_low,
            "success_diff_high": s_high,
            "final_distance_diff": sum(r["diffs"][m]["final_distance_diff"] for r in rows)
            / len(rows),
            "final_distance_diff_low": d_low,
            "final_distance_diff_high": d_high,
            "tasks": sum(r["tasks"] for r in rows),
            "runs_excluding_zero": sum(r["diffs"][m]["success_diff_low"] > 0 for r in rows),
        }
    out = {"per_run": rows, "pooled": pooled}
    failures = {m: _pooled_failures([run.closed_loop[m] for run in runs]) for m in names}
    if any(failures.values()):
        out["failures"] = failures
    return out


def _pooled_failures(results: Sequence[ClosedLoopResult]) -> dict | None:
    """:func:`failure_summary` of every run's tasks together, if all runs have the same radius."""
    if len({r.success_radius for r in results}) != 1:
        return None
    return failure_summary(join_outcomes(list(results)))


def run_label(row: Mapping) -> str:
    """``name (seed S)`` of a per-run row."""
    return row["run"] + ("" if row["seed"] is None else f" (seed {row['seed']})")


def _table(
    size: str, values: Sequence[str], diffs: Sequence[str], rows: Sequence[tuple]
) -> list[str]:
    """A markdown table of runs: ``rows`` of (label, size, value cells, difference cells)."""
    header = ["Run", size, *values, *diffs]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, count, value_cells, diff_cells in rows:
        lines.append("| " + " | ".join([label, str(count), *value_cells, *diff_cells]) + " |")
    return lines


def _open_loop_cell(d: Mapping) -> str:
    """``mean [low, high], relative%``, and the relative interval where there is one."""
    cell = f"{d['mean']:+.3f} [{d['low']:+.3f}, {d['high']:+.3f}], {100 * d['relative']:+.0f}%"
    if "relative_low" in d:
        cell += f" [{100 * d['relative_low']:+.0f}, {100 * d['relative_high']:+.0f}]"
    return cell


def _success_cell(d: Mapping) -> str:
    return f"{d['success_diff']:+.3f} [{d['success_diff_low']:+.3f}, {d['success_diff_high']:+.3f}]"


def pooled_markdown(result: Mapping) -> str:
    """The pooled report: an open-loop and a closed-loop table, per run and pooled."""
    ref, metric, n = result["reference"], result["metric"], result["runs"]
    lines = [
        f"# {ref} over {n} run{'s' if n > 1 else ''}\n",
        f"Each run's rows are its own `results.md` figures ({ref} minus each method, paired "
        "95% bootstrap over its windows or tasks). The pooled row weighs every run the same; "
        "its interval redraws each run's windows (tasks) within that run "
        f"({result['n_resamples']} resamples).\n",
    ]
    differ = result.get("settings_differ")
    if differ:
        lines += [
            "**The runs' settings differ** beyond their seed, paths and resources (pooled with "
            "`--mixed-settings`):\n",
            *[f"- {d}" for d in differ],
            "",
        ]
    elif "settings_differ" in result:
        lines.append("Every run has the same settings but its seed, paths and resources.\n")
    sections = [
        (
            "open_loop",
            "windows",
            "means",
            _open_loop_cell,
            f"## Open loop: {metric} (m), {ref} minus each method (< 0: {ref} errs less)\n",
        ),
        (
            "closed_loop",
            "tasks",
            "success_rate",
            _success_cell,
            f"## Closed loop: success rate, {ref} minus each method (> 0: {ref} succeeds more)\n",
        ),
    ]
    for kind, size, value_key, cell, title in sections:
        table = result.get(kind)
        if not table:
            continue
        pooled = table["pooled"]
        names = list(pooled[value_key])
        others = [m for m in names if m != ref]

        def row(label: str, count: int, r: Mapping) -> tuple:
            values = [f"{r[value_key][m]:.3f}" for m in names]  # noqa: B023 - used at once
            return label, count, values, [cell(r["diffs"][m]) for m in others]  # noqa: B023

        rows = [row(run_label(r), r[size], r) for r in table["per_run"]]
        rows.append(row("**pooled**", sum(r[size] for r in table["per_run"]), pooled))
        lines += [title, *_table(size, names, [f"{ref} - {m} [95%]" for m in others], rows)]
        wins = ", ".join(
            f"{pooled['diffs'][m]['runs_excluding_zero']} of {len(table['per_run'])} against {m}"
            for m in others
        )
        side = "below" if kind == "open_loop" else "above"
        lines.append(f"\nRuns whose interval lies {side} 0: {wins}.\n")
    failures = (result.get("closed_loop") or {}).get("failures")
    if failures:
        lines += [
            "\n## Closed loop: how the failed tasks missed (every run's tasks together)\n",
            failure_table(failures),
        ]
    if result.get("between_runs"):
        rows = [
            {"label": run_label(r), "diagnostics": r.get("diagnostics", {})}
            for r in result["open_loop"]["per_run"]
        ]
        lines += ["", *between_runs_markdown(result["between_runs"], rows)]
    return "\n".join(lines) + "\n"
