"""The paper's results table (Tables 1-2 layout) as Markdown and CSV."""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Mapping, Sequence

from pijepa_trl.io import atomic_write_text
from pijepa_trl.metrics import ERROR_KEYS
from pijepa_trl.planners import MPPIConfig

#: Column groups of the paper's table: (title, unit, [(column, key), ...]).
TABLE_GROUPS = (
    ("ATE XY", "m", (("RMSE", "ate_xy_rmse"), ("Mean", "ate_xy_mean"), ("Final", "ate_xy_final"))),
    (
        "ATE Hdg",
        "deg",
        (("RMSE", "ate_hdg_rmse"), ("Mean", "ate_hdg_mean"), ("Final", "ate_hdg_final")),
    ),
    ("RPE XY", "m", (("RMSE", "rpe_xy_rmse"), ("Mean", "rpe_xy_mean"))),
    ("RPE Hdg", "deg", (("RMSE", "rpe_hdg_rmse"), ("Mean", "rpe_hdg_mean"))),
)

#: Latency columns, milliseconds per plan.
LATENCY_KEYS = ("latency_encode_ms", "latency_policy_ms", "latency_mppi_ms", "latency_total_ms")

Summary = Mapping[str, Mapping[str, float]]  # key -> {"mean", "low", "high", "n"}


def best_methods(results: Mapping[str, Summary]) -> dict[str, str]:
    """For each error key, the method with the lowest mean (all metrics are lower-is-better)."""
    return {
        key: min(results, key=lambda m: results[m][key]["mean"])
        for key in ERROR_KEYS
        if all(key in r for r in results.values())
    }


def markdown_table(
    results: Mapping[str, Summary],
    *,
    intervals: bool = True,
    digits: Mapping[str, int] | None = None,
) -> str:
    """Markdown table with one row per method; the best of each column in bold.

    Args:
        results: ``{method: aggregate(errors)}`` as returned by :func:`pijepa_trl.metrics.aggregate`.
        intervals: append the 95% interval ``[low, high]`` below each mean.
        digits: decimals per unit (default 2 for metres and degrees).
    """
    digits = {"m": 2, "deg": 2, **(digits or {})}
    best = best_methods(results)
    head1 = ["Method"]
    head2 = [""]
    for title, unit, cols in TABLE_GROUPS:
        for i, (col, _) in enumerate(cols):
            head1.append(f"{title} ({unit})" if i == 0 else "")
            head2.append(col)
    lines = ["| " + " | ".join(head1) + " |", "|" + "---|" * len(head1)]
    lines.append("| " + " | ".join(head2) + " |")
    for method, summary in results.items():
        cells = [method]
        for _, unit, cols in TABLE_GROUPS:
            for _, key in cols:
                s = summary[key]
                d = digits[unit]
                text = f"{s['mean']:.{d}f}"
                if best.get(key) == method:
                    text = f"**{text}**"
                if intervals:
                    text += f" [{s['low']:.{d}f}, {s['high']:.{d}f}]"
                cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def csv_rows(
    results: Mapping[str, Summary], latency: Mapping[str, Mapping[str, float]] | None = None
) -> list[dict[str, float | str]]:
    """One row per method: ``method``, each error key (mean), ``<key>_low``/``_high``, latencies."""
    rows = []
    for method, summary in results.items():
        row: dict[str, float | str] = {"method": method}
        for key in ERROR_KEYS:
            row[key] = summary[key]["mean"]
        for key in ERROR_KEYS:
            row[f"{key}_low"] = summary[key]["low"]
            row[f"{key}_high"] = summary[key]["high"]
        row["n_windows"] = summary[ERROR_KEYS[0]]["n"]
        if latency is not None:
            for key in LATENCY_KEYS:
                row[key] = latency.get(method, {}).get(key, float("nan"))
        rows.append(row)
    return rows


def write_csv(path: str | os.PathLike, rows: Sequence[Mapping[str, object]]) -> None:
    """Write dict rows to ``path`` as CSV, atomically: the columns are every row's keys in
    the order first seen, blank in the rows without them (e.g. a diagnostic only some
    methods have)."""
    if not rows:
        raise ValueError("write_csv: expected at least one row, found none")
    buf = io.StringIO()
    columns = list(dict.fromkeys(k for row in rows for k in row))
    writer = csv.DictWriter(buf, fieldnames=columns, restval="")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    atomic_write_text(path, buf.getvalue())


def latency_table(latency: Mapping[str, Mapping[str, float]]) -> str:
    """Markdown table of per-method latency (ms per plan: encoding, policy, MPPI, total)."""
    lines = [
        "| Method | Encode (ms) | Policy (ms) | MPPI (ms) | Total (ms) |",
        "|---|---|---|---|---|",
    ]
    for method, lat in latency.items():
        cells = [f"{lat.get(k, float('nan')):.1f}" for k in LATENCY_KEYS]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def paired_table(paired: Mapping[str, Mapping[str, Mapping[str, float]]], reference: str) -> str:
    """Markdown: each method minus ``reference`` per error, 95% paired interval, windows won."""
    keys = list(next(iter(paired.values())))
    head = " | ".join(f"{k} diff [95%] | {reference} better" for k in keys)
    lines = [f"| Method | {head} |", "|---" * (1 + 2 * len(keys)) + "|"]
    for method, per_key in paired.items():
        cells = []
        for k in keys:
            d = per_key[k]
            cells += [f"{d['mean']:+.4f} [{d['low']:+.4f}, {d['high']:+.4f}]", f"{d['wins']:.0%}"]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def world_model_table(quality: Mapping) -> str:
    """Markdown: the world model's and copying's rollout MSE per step, and their ratio."""
    rows = zip(
        quality["steps"], quality["rollout_mse"], quality["copy_mse"], quality["ratio_to_copy"]
    )
    lines = ["| step | world model | copy last frame | ratio |", "|---|---|---|---|"]
    lines += [f"| {h} | {m:.4f} | {c:.4f} | {r:.2f} |" for h, m, c, r in rows]
    return "\n".join(lines) + "\n"


#: Row labels of :func:`world_model_actions_table` (and the figure's legend), by
#: ``action_use`` rollout, and ``"train"`` for the training windows.
ACTION_USE_LABELS = {
    "true": "validation windows, true actions",
    "swapped": "validation windows, another window's actions",
    "mean_action": "validation windows, the mean action",
    "train": "training windows (seen worlds), true actions",
}


def action_use_rows(actions: Mapping) -> dict[str, list[float]]:
    """``world_model_actions``' ratio-to-copy lists by :data:`ACTION_USE_LABELS` key,
    the training windows' last when recorded."""
    rows = dict(actions["ratio_to_copy"])
    if actions.get("train_ratio_to_copy"):
        rows["train"] = actions["train_ratio_to_copy"]
    return rows


def world_model_actions_table(actions: Mapping) -> str:
    """Markdown: the world model's rollout MSE / copying per step with true, another
    window's and the mean actions (``action_use``), and on training windows.

    Example:
        >>> a = {"steps": [1, 2], "ratio_to_copy": {"true": [0.8, 0.5], "swapped": [1.1, 1.0],
        ...      "mean_action": [0.9, 0.8]}, "train_ratio_to_copy": [0.7, 0.4]}
        >>> print(world_model_actions_table(a))
        | rollout | step 1 | step 2 |
        |---|---|---|
        | validation windows, true actions | 0.80 | 0.50 |
        | validation windows, another window's actions | 1.10 | 1.00 |
        | validation windows, the mean action | 0.90 | 0.80 |
        | training windows (seen worlds), true actions | 0.70 | 0.40 |
        <BLANKLINE>
    """
    steps = actions["steps"]
    rows = [(ACTION_USE_LABELS[k], v) for k, v in action_use_rows(actions).items()]
    lines = [
        "| rollout | " + " | ".join(f"step {h}" for h in steps) + " |",
        "|---" * (len(steps) + 1) + "|",
    ]
    lines += [
        f"| {label} | " + " | ".join(f"{r:.2f}" for r in ratios) + " |" for label, ratios in rows
    ]
    return "\n".join(lines) + "\n"


#: Largest token grid :func:`world_model_token_table` prints cell by cell (larger: by row).
TOKEN_GRID_CELLS = 8


def world_model_token_table(tokens: Mapping) -> str:
    """Markdown: where in the frame the world model errs (``token_errors`` of a rollout).

    A square grid of at most :data:`TOKEN_GRID_CELLS` per side is printed cell by cell
    (the world model's MSE, its ratio to copying in brackets), a larger one row by row
    (means over the row's tokens), and tokens without a grid as the range of ratios.

    Example:
        >>> t = {"step": 8, "grid": [2, 2], "rollout_mse": [0.1, 0.2, 0.3, 0.4],
        ...      "copy_mse": [0.2, 0.4, 0.3, 0.8], "ratio_to_copy": [0.5, 0.5, 1.0, 0.5]}
        >>> print(world_model_token_table(t))
        | token row | column 1 | column 2 |
        |---|---|---|
        | 1 (top) | 0.100 (0.50) | 0.200 (0.50) |
        | 2 (bottom) | 0.300 (1.00) | 0.400 (0.50) |
        <BLANKLINE>
    """
    model, copy, ratio = tokens["rollout_mse"], tokens["copy_mse"], tokens["ratio_to_copy"]
    grid = tokens.get("grid")
    if not grid:
        order = sorted(ratio)
        return (
            f"{len(ratio)} tokens (no square grid): ratio to copying from {order[0]:.2f} to "
            f"{order[-1]:.2f}, median {order[len(order) // 2]:.2f}.\n"
        )
    rows, cols = grid

    def label(r: int) -> str:
        return f"{r + 1} (top)" if r == 0 else f"{r + 1} (bottom)" if r == rows - 1 else str(r + 1)

    if rows <= TOKEN_GRID_CELLS and cols <= TOKEN_GRID_CELLS:
        head = "| token row | " + " | ".join(f"column {c + 1}" for c in range(cols)) + " |"
        lines = [head, "|---" * (cols + 1) + "|"]
        for r in range(rows):
            cells = [f"{model[r * cols + c]:.3f} ({ratio[r * cols + c]:.2f})" for c in range(cols)]
            lines.append(f"| {label(r)} | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"
    lines = ["| token row | world model | copy last frame | ratio |", "|---|---|---|---|"]
    for r in range(rows):
        m = sum(model[r * cols : (r + 1) * cols]) / cols
        c = sum(copy[r * cols : (r + 1) * cols]) / cols
        lines.append(f"| {label(r)} | {m:.4f} | {c:.4f} | {m / max(c, 1e-12):.2f} |")
    return "\n".join(lines) + "\n"


def policy_settings(diffusion_prediction: str, readout_regression: float) -> str:
    """Markdown: the policy's training objective, and where it departs from Octo's.

    Example:
        >>> policy_settings("v", 1.0)
        "Octo's objective (epsilon prediction, the diffusion loss alone), with these departures: `diffusion_prediction` 'v' (Octo: 'epsilon'), `readout_regression` 1.0 (Octo: none)."
    """
    changed = []
    if diffusion_prediction != "epsilon":
        changed.append(f"`diffusion_prediction` {diffusion_prediction!r} (Octo: 'epsilon')")
    if readout_regression > 0:
        changed.append(f"`readout_regression` {readout_regression} (Octo: none)")
    head = "Octo's objective (epsilon prediction, the diffusion loss alone)"
    return f"{head}, with these departures: {', '.join(changed)}." if changed else f"{head}."


def sampling_settings(variance: str, closed_loop_variance: str, guidance: float = 1.0) -> str:
    """Markdown: the DDPM variance the policy samples with, open and closed loop, against Octo's,
    and its classifier-free guidance weight where there is one.

    Example:
        >>> sampling_settings("posterior", "beta")
        "The policy samples with the posterior variance (Octo: beta) in the open loop and the instruction-following report, and with Octo's beta variance in the closed loop."
        >>> sampling_settings("beta", "beta", 2.0)
        "The policy samples with Octo's beta variance everywhere, with classifier-free guidance of weight 2 (Octo: none)."
    """
    guided = (
        f", with classifier-free guidance of weight {guidance:g} (Octo: none)"
        if guidance != 1.0
        else ""
    )

    def named(v: str) -> str:
        return "Octo's beta variance" if v == "beta" else f"the {v} variance (Octo: beta)"

    if variance == closed_loop_variance:
        return f"The policy samples with {named(variance)} everywhere{guided}."
    return (
        f"The policy samples with {named(variance)} in the open loop and the "
        f"instruction-following report, and with {named(closed_loop_variance)} in the closed "
        f"loop{guided}."
    )


def planner_settings(
    mppi: Mapping,
    closed_loop_mppi: Mapping,
    closed_loop_plan_cost: str,
    default_mppi: Mapping | None = None,
) -> str:
    """Markdown: the MPPI settings of a run and where they depart from the paper's.

    ``mppi``, ``closed_loop_mppi`` and ``default_mppi`` are the budget's overrides
    (``MPPIConfig`` fields); each departure is named with the paper's value.

    Example:
        >>> print(planner_settings({"std_max": 1.0}, {}, "terminal", {"noise_beta": 2.0}))  # doctest: +NORMALIZE_WHITESPACE
        The paper's MPPI (J=4, N=32, K=4, lambda=0.8, sigma in [0.01, 0.05], H=8), with these departures:
        <BLANKLINE>
        - open and closed loop: `std_max` 1.0 (paper: 0.05)
        - Default MPPI only: `noise_beta` 2.0 (paper: 0.0)
    """
    paper = MPPIConfig()

    def departures(overrides: Mapping) -> str:
        changed = [k for k, v in sorted(overrides.items()) if getattr(paper, k) != v]
        return ", ".join(f"`{k}` {overrides[k]} (paper: {getattr(paper, k)})" for k in changed)

    lines = []
    everywhere = departures(mppi)
    if everywhere:
        lines.append(f"- open and closed loop: {everywhere}")

    def beyond_mppi(overrides: Mapping) -> str:  # departures that ``mppi`` does not set already
        return departures({k: v for k, v in overrides.items() if mppi.get(k, None) != v})

    closed = beyond_mppi(closed_loop_mppi)
    cost = (
        ""
        if closed_loop_plan_cost == "terminal"
        else (
            f"candidates scored by the {closed_loop_plan_cost!r} plan cost (paper: the terminal one)"
        )
    )
    closed_parts = [p for p in (closed, cost) if p]
    if closed_parts:
        lines.append(f"- closed loop only: {'; '.join(closed_parts)}")
    default = beyond_mppi(default_mppi or {})
    if default:
        lines.append(f"- Default MPPI only: {default}")
    head = (
        f"The paper's MPPI (J={paper.iterations}, N={paper.num_samples}, K={paper.num_elites}, "
        f"lambda={paper.temperature}, sigma in [{paper.std_min}, {paper.std_max}], "
        f"H={paper.horizon})"
    )
    head += ", with these departures:\n\n" if lines else ", unchanged."
    return head + "\n".join(lines)
