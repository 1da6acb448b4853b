"""Trajectory figures like the paper's Figure 3."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from pijepa_trl.evaluation.between_runs import DIAGNOSTICS, margin_rows, p_text
from pijepa_trl.evaluation.tables import ACTION_USE_LABELS, action_use_rows
from pijepa_trl.io import atomic_path

#: Colours of the paper's Figure 3.
METHOD_COLOURS = {
    "Ground truth": "black",
    "MPPI": "tab:red",
    "Octo": "tab:blue",
    "Octo-WM": "tab:orange",
    "PiJEPA": "tab:green",
}


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend (imported late: only figures need it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | os.PathLike) -> None:
    """Write ``fig`` to ``path`` as a PNG, atomically, and free it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    _pyplot().close(fig)


def plot_trajectories(
    path: str | os.PathLike,
    gt_poses: torch.Tensor,
    method_poses: Mapping[str, torch.Tensor],
    *,
    titles: Sequence[str] | None = None,
    columns: int = 4,
) -> None:
    """One panel per window: ground truth in black, each method in its colour, stars at the end.

    Args:
        path: PNG file to write (atomically).
        gt_poses: (W, H, 3) ground-truth poses 1..H in the start frame.
        method_poses: ``{method: (W, H, 3)}`` predicted poses in the same frame.
        titles: one title per window (e.g. the instruction).
        columns: panels per row.
    """
    plt = _pyplot()

    n = gt_poses.shape[0]
    rows = (n + columns - 1) // columns
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 3.2 * rows), squeeze=False)
    curves = {"Ground truth": gt_poses, **method_poses}
    for w in range(rows * columns):
        ax = axes[w // columns][w % columns]
        if w >= n:
            ax.axis("off")
            continue
        for name, poses in curves.items():
            # Plot with x forward pointing up, y (left) pointing left, as seen from above.
            xy = np.concatenate([np.zeros((1, 2)), poses[w, :, :2].detach().cpu().numpy()], 0)
            colour = METHOD_COLOURS.get(name)
            width = 2.2 if name == "Ground truth" else 1.5
            ax.plot(-xy[:, 1], xy[:, 0], color=colour, lw=width, label=name)
            ax.plot(-xy[-1, 1], xy[-1, 0], marker="*", ms=10, color=colour)
        ax.plot(0, 0, marker="o", color="grey", ms=5)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        if titles is not None:
            ax.set_title(titles[w], fontsize=8, wrap=True)
        ax.tick_params(labelsize=7)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.supxlabel("lateral (m, left <- -> right)", fontsize=9)
    fig.supylabel("forward (m)", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def plot_token_errors(path: str | os.PathLike, tokens: Mapping) -> None:
    """Where in the frame the world model errs (``token_errors``): its MSE and its ratio
    to copying the last frame, per token, as heatmaps over the token grid (bars per
    token when the tokens have no square grid). Written atomically to ``path`` (PNG).
    """
    plt = _pyplot()
    from matplotlib.ticker import MaxNLocator

    panels = (
        ("world model MSE", np.asarray(tokens["rollout_mse"]), "viridis"),
        ("ratio to copying the last frame", np.asarray(tokens["ratio_to_copy"]), "magma"),
    )
    grid = tokens.get("grid")
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.8))
    for ax, (title, values, cmap) in zip(axes, panels):
        if grid:
            rows, cols = grid  # cells centred on 1..rows, 1..cols, as the table counts them
            extent = (0.5, cols + 0.5, rows + 0.5, 0.5)
            image = ax.imshow(values.reshape(grid), cmap=cmap, extent=extent)
            fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_xlabel("token column")
            ax.set_ylabel("token row (top of the frame first)")
        else:
            ax.bar(np.arange(1, len(values) + 1), values)
            ax.set_xlabel("token")
        ax.set_title(title, fontsize=9)
    fig.suptitle(f"Validation rollouts, step {tokens['step']}", fontsize=10)
    fig.tight_layout()
    _save(fig, path)


#: Colour and line style of :func:`plot_action_use`'s curves, by ``ACTION_USE_LABELS`` key.
ACTION_USE_STYLES = {
    "true": ("tab:green", "-"),
    "swapped": ("tab:red", "-"),
    "mean_action": ("tab:orange", "--"),
    "train": ("tab:blue", ":"),
}


def plot_action_use(path: str | os.PathLike, actions: Mapping) -> None:
    """What the world model acts on (``world_model_actions``): its rollout MSE over copying
    the last frame per step, with the true, another window's and the mean actions, and on
    training windows; copying is the line at 1. Written atomically to ``path`` (PNG)."""
    plt = _pyplot()

    fig, ax = plt.subplots(figsize=(5.6, 3.8))
    for name, ratios in action_use_rows(actions).items():
        colour, style = ACTION_USE_STYLES[name]
        label = ACTION_USE_LABELS[name]
        ax.plot(actions["steps"], ratios, style, color=colour, marker="o", ms=3, label=label)
    ax.axhline(1.0, color="black", lw=0.8, ls="--")
    ax.set_xlabel("rollout step")
    ax.set_ylabel("latent MSE / copying the last frame")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title("What the world model acts on", fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def plot_closest_approaches(path: str | os.PathLike, results: Mapping[str, object]) -> None:
    """How the closed loop's tasks missed: one panel per method, each task's closest
    approach to the goal (m) against its heading error there (deg), successes as dots and
    failures as crosses, the env's success radius and heading tolerance drawn as lines.
    ``results``: ``{method: ClosedLoopResult}`` with closest approaches. Written atomically.
    """
    plt = _pyplot()

    names = [n for n, r in results.items() if r.closest_distance is not None]
    if not names:
        raise ValueError("results: expected closest approaches for at least one method, found none")
    fig, axes = plt.subplots(
        1, len(names), figsize=(3.6 * len(names), 3.4), sharex=True, sharey=True, squeeze=False
    )
    for ax, name in zip(axes[0], names):
        r = results[name]
        ok = r.success.numpy()
        dist, head = r.closest_distance.numpy(), r.closest_heading_deg.numpy()
        colour = METHOD_COLOURS.get(name, "tab:gray")
        ax.scatter(dist[ok], head[ok], s=10, color=colour, alpha=0.35, label="succeeded")
        ax.scatter(dist[~ok], head[~ok], s=22, color=colour, marker="x", label="failed")
        if r.success_radius is not None:
            ax.axvline(r.success_radius, color="black", lw=0.8, ls="--")
        if r.success_heading_deg is not None:
            ax.axhline(r.success_heading_deg, color="black", lw=0.8, ls="--")
        ax.set_title(f"{name}: {int((~r.success).sum())} of {len(ok)} failed", fontsize=9)
        ax.set_xlabel("closest approach to the goal (m)")
        ax.legend(fontsize=7, loc="best")
    axes[0][0].set_ylabel("heading error there (deg)")
    fig.tight_layout()
    _save(fig, path)


def can_draw_paths(results: Mapping[str, object]) -> bool:
    """Whether every result of ``results`` (``{method: ClosedLoopResult}``) holds what
    :func:`plot_closed_loop_paths` draws, and some task failed."""
    return (
        bool(results)
        and all(
            r.paths is not None and r.references is not None and r.world_seeds is not None
            for r in results.values()
        )
        and not all(bool(r.success.all()) for r in results.values())
    )


def closed_loop_figure_tasks(results: Mapping[str, object], focus: str, panels: int) -> list[int]:
    """The tasks :func:`plot_closed_loop_paths` draws: those ``focus`` failed, then those
    another method failed and ``focus`` did not, in task order, at most ``panels``."""
    failed = {name: (~r.success).nonzero().flatten().tolist() for name, r in results.items()}
    others = sorted({t for name, ts in failed.items() if name != focus for t in ts})
    mine = failed.get(focus, [])
    return (mine + [t for t in others if t not in mine])[:panels]


def plot_closed_loop_paths(
    path: str | os.PathLike,
    results: Mapping[str, object],
    *,
    focus: str = "PiJEPA",
    panels: int = 8,
    columns: int = 4,
    margin: float = 1.0,
) -> list[int]:
    """Where the closed loop's tasks went wrong, seen from above: one panel per task (the
    tasks ``focus`` failed first, then those another method failed; see
    :func:`closed_loop_figure_tasks`), the world's walls in grey, the expert's path to the
    goal in black, each method's driven path in its colour with its heading at each step,
    the success radius around the goal in red. ``results``: ``{method: ClosedLoopResult}``
    over the same tasks, with paths, references and world seeds. Written atomically.

    Returns the task indices drawn.
    """
    from pijepa_trl.navworld import make_world

    plt = _pyplot()
    if not can_draw_paths(results):
        raise ValueError(
            "results: expected paths, references and world seeds for every method, and a "
            "failed task"
        )
    first = next(iter(results.values()))
    tasks = closed_loop_figure_tasks(results, focus, panels)
    rows = (len(tasks) + columns - 1) // columns
    fig, axes = plt.subplots(rows, columns, figsize=(3.3 * columns, 3.3 * rows), squeeze=False)
    radius = first.success_radius
    for ax, task in zip(axes.flat, tasks):
        reference = first.references[task].numpy()  # (H + 1, 3)
        drawn = [(name, r.paths[task].numpy()) for name, r in results.items()]
        points = np.concatenate([reference[:, :2]] + [p[:, :2] for _, p in drawn])
        points = points[np.isfinite(points).all(-1)]
        lo, hi = points.min(0) - margin, points.max(0) + margin
        grid = make_world(int(first.world_seeds[task])).grid  # (rows, cols): 1 m cells
        ax.imshow(
            grid > 0,
            cmap="Greys",
            vmin=0,
            vmax=2,
            origin="lower",
            extent=(0, grid.shape[1], 0, grid.shape[0]),
            interpolation="nearest",
        )
        ax.plot(*reference[:, :2].T, color="black", marker=".", lw=1.2, label="expert")
        for name, poses in drawn:
            colour = METHOD_COLOURS.get(name, "tab:gray")
            ok = bool(results[name].success[task])
            ax.plot(
                *poses[:, :2].T,
                color=colour,
                marker=".",
                ms=3,
                lw=1.2,
                label=f"{name} ({'reached' if ok else 'failed'})",
            )
            ax.quiver(
                *poses[:, :2].T,
                np.cos(poses[:, 2]),
                np.sin(poses[:, 2]),
                color=colour,
                angles="xy",
                scale_units="xy",
                scale=6,
                width=0.006,
            )
        if radius is not None:
            ax.add_patch(plt.Circle(reference[-1, :2], radius, fill=False, color="tab:red"))
        behaviour = first.behaviour[task] if first.behaviour else ""
        ax.set_title(f"task {task}: {behaviour}", fontsize=8)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6, loc="best")
    for ax in list(axes.flat)[len(tasks) :]:
        ax.axis("off")
    fig.suptitle("Closed loop, seen from above (m): failed tasks", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return tasks


def plot_pooled(path: str | os.PathLike, result: Mapping) -> None:
    """Forest plot: each run's and the pooled difference with its interval, one panel per table."""
    plt = _pyplot()

    from pijepa_trl.evaluation.pooled import run_label

    ref = result["reference"]
    panels = [("open_loop", f"open loop: {ref} - method, {result['metric']} (m)")]
    if result.get("closed_loop"):
        panels.append(("closed_loop", f"closed loop: {ref} - method, success rate"))
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 0.5 * result["runs"] + 2))
    axes = [axes] if len(panels) == 1 else list(axes)
    for ax, (kind, title) in zip(axes, panels, strict=True):
        table = result[kind]
        rows = [*table["per_run"], {"run": "pooled", "seed": None, **table["pooled"]}]
        methods = list(table["pooled"]["diffs"])
        for j, m in enumerate(methods):
            ys, xs, lo, hi = [], [], [], []
            for i, row in enumerate(rows):
                d = row["diffs"][m]
                mean, low, high = (
                    (d["mean"], d["low"], d["high"])
                    if kind == "open_loop"
                    else (d["success_diff"], d["success_diff_low"], d["success_diff_high"])
                )
                ys.append(i + 0.15 * (j - (len(methods) - 1) / 2))
                xs.append(mean)
                lo.append(mean - low)
                hi.append(high - mean)
            ax.errorbar(
                xs, ys, xerr=[lo, hi], fmt="o", capsize=3, label=m, color=METHOD_COLOURS.get(m)
            )
        ax.axvline(0.0, color="grey", lw=1)
        ax.set_yticks(range(len(rows)), [run_label(r) for r in rows])
        ax.invert_yaxis()
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_between_runs(path: str | os.PathLike, result: Mapping, figure: str) -> bool:
    """Each run's margins against one of its own figures (``figure``, e.g. the world
    model's ratio to copying), one panel per margin, with each run's 95% interval and
    the Pearson r of ``pijepa pool``'s "Between runs". False (nothing drawn) when no
    margin was correlated with ``figure``."""
    section = result.get("between_runs") or {}
    correlations = (section.get("correlations") or {}).get(figure)
    if not correlations:
        return False
    plt = _pyplot()
    keys = list(correlations)
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.6), squeeze=False)
    margins = margin_rows(result)
    for ax, key in zip(axes[0], keys, strict=True):
        label, rows = margins[key]
        held = [(diag[figure], d) for d, diag in rows if figure in diag]
        xs = [x for x, _ in held]
        ys = [d["mean"] for _, d in held]
        err = [[d["mean"] - d["low"] for _, d in held], [d["high"] - d["mean"] for _, d in held]]
        ax.errorbar(xs, ys, yerr=err, fmt="o", capsize=2, color="tab:green", ms=4)
        ax.axhline(0.0, color="grey", lw=1)
        c = correlations[key]
        ax.set_title(f"{label}\nr = {c['r']:+.2f} ({p_text(c['p'])}, {c['runs']} runs)", fontsize=8)
        ax.set_xlabel(DIAGNOSTICS[figure], fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    _save(fig, path)
    return True
