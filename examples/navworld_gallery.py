"""A look at NavWorld: egocentric views and top-down maps with the expert's paths.

Writes, under ``--out``:

* ``world_<i>.png``: one row per start pose: the top-down map (walls, landmarks,
  the shared prefix in grey and each instruction's expert path in its own colour),
  then for every instruction the robot's view where the instruction starts and
  where its path ends;
* ``views.png``: a grid of views from many worlds.

Usage::

    python examples/navworld_gallery.py --out runs/gallery [--worlds 2] [--resolution 128]
"""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pijepa_trl.configuration import check_not_data_folder  # noqa: E402
from pijepa_trl.io import atomic_path  # noqa: E402
from pijepa_trl.navworld import GeneratorConfig, Renderer, RendererConfig, make_world  # noqa: E402
from pijepa_trl.navworld.generator import plan_world, world_seed  # noqa: E402
from pijepa_trl.navworld.landmarks import COLOURS  # noqa: E402
from pijepa_trl.navworld.textures import floor_textures, wall_textures  # noqa: E402

MARKERS = {"pillar": "o", "box": "s", "cone": "^", "ball": "o", "door": "D", "sign": "P"}
PATH_COLOURS = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown"]


def top_down(world) -> np.ndarray:
    """(rows, cols, 3) float image of the map: wall and floor texture colours."""
    wall_rgb = wall_textures().reshape(len(wall_textures()), -1, 3).mean(1) / 255
    floor_rgb = floor_textures().reshape(len(floor_textures()), -1, 3).mean(1) / 255
    img = floor_rgb[world.floor] * 0.5 + 0.5  # pale floors
    img[world.grid != 0] = wall_rgb[world.grid[world.grid != 0]] * 0.6
    return img


def draw_map(ax, world, plans) -> None:
    rows, cols = world.shape
    ax.imshow(top_down(world), origin="lower", extent=(0, cols, 0, rows), interpolation="nearest")
    for lm in world.landmarks:
        ax.scatter(
            lm.x,
            lm.y,
            marker=MARKERS[lm.shape],
            s=70 if lm.shape != "pillar" else 40,
            c=[np.array(COLOURS[lm.colour]) / 255],
            edgecolors="black",
            linewidths=0.8,
            zorder=3,
        )
        ax.annotate(lm.name, (lm.x, lm.y), xytext=(3, 3), textcoords="offset points", fontsize=5)
    p0 = plans[0].metadata["instruction_start"]
    prefix = plans[0].poses[: p0 + 1]
    ax.plot(prefix[:, 0], prefix[:, 1], color="grey", lw=2, zorder=4)
    for k, plan in enumerate(plans):
        seg = plan.poses[p0:]
        colour = PATH_COLOURS[k % len(PATH_COLOURS)]
        ax.plot(seg[:, 0], seg[:, 1], color=colour, lw=1.8, zorder=5, label=plan.instructions[0])
        ax.scatter(seg[-1, 0], seg[-1, 1], color=colour, s=12, zorder=6)
        lm = plan.metadata.get("landmark")
        if lm:
            ax.plot(
                [seg[0, 0], lm["x"]], [seg[0, 1], lm["y"]], color=colour, lw=0.6, ls=":", zorder=4
            )
    start = plans[0].poses[p0]
    ax.arrow(
        start[0],
        start[1],
        0.5 * np.cos(start[2]),
        0.5 * np.sin(start[2]),
        width=0.06,
        color="black",
        zorder=7,
    )
    # zoom on the action
    pts = np.concatenate([p.poses[:, :2] for p in plans])
    lo, hi = pts.min(0) - 2.0, pts.max(0) + 2.0
    ax.set_xlim(max(lo[0], 0), min(hi[0], cols))
    ax.set_ylim(max(lo[1], 0), min(hi[1], rows))
    ax.legend(fontsize=5, loc="upper center", bbox_to_anchor=(0.5, -0.01), framealpha=0.9)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"world {world.seed} ({world.kind})", fontsize=6)


def world_figure(world, plans_by_group, renderer, path: Path) -> None:
    n_rows = len(plans_by_group)
    n_eps = max(len(g) for g in plans_by_group)
    fig, axes = plt.subplots(
        n_rows, 1 + 2 * n_eps, figsize=(2.0 * (1 + 2 * n_eps), 2.2 * n_rows), squeeze=False
    )
    for r, plans in enumerate(plans_by_group):
        draw_map(axes[r, 0], world, plans)
        p0 = plans[0].metadata["instruction_start"]
        for k in range(n_eps):
            for j in range(2):
                ax = axes[r, 1 + 2 * k + j]
                ax.axis("off")
                if k >= len(plans):
                    continue
                plan = plans[k]
                t = p0 if j == 0 else len(plan.poses) - 1
                ax.imshow(renderer.render(world, plan.poses[t]))
                colour = PATH_COLOURS[k % len(PATH_COLOURS)]
                title = f"end: {plan.instructions[0]}" if j == 1 else f"start (t={t})"
                ax.set_title("\n".join(textwrap.wrap(title, 24)), fontsize=6, color=colour)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=130, format="png")
    plt.close(fig)


def views_figure(seed: int, renderer, path: Path, n: int = 24) -> None:
    rng = np.random.default_rng(seed)
    cols = 6
    fig, axes = plt.subplots(n // cols, cols, figsize=(1.6 * cols, 1.6 * (n // cols)))
    for i, ax in enumerate(axes.ravel()):
        world = make_world(world_seed(seed, "train", 1000 + i))
        cells = world.free_cells()
        for _ in range(50):
            r, c = cells[int(rng.integers(len(cells)))]
            pose = np.array([c + 0.5, r + 0.5, rng.uniform(-np.pi, np.pi)])
            # prefer views with some depth: a wall at least 2 m ahead
            if world.ray_distance(pose[None, :2], pose[2])[0] > 2.0:
                break
        ax.imshow(renderer.render(world, pose))
        ax.set_title(f"w{world.seed} {world.kind}", fontsize=6)
        ax.axis("off")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", required=True, help="output folder for the PNGs")
    parser.add_argument("--worlds", type=int, default=2, help="number of worlds (one PNG each)")
    parser.add_argument("--groups", type=int, default=3, help="start poses per world")
    parser.add_argument("--resolution", type=int, default=128, help="view resolution")
    parser.add_argument(
        "--views", type=int, default=24, help="views in views.png (multiple of 6; 0 skips)"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.worlds < 1 or args.groups < 1:
        parser.error("--worlds and --groups must be >= 1")
    out = Path(args.out)
    try:  # PNGs beside a store's episodes or a cache's latents would mix with that data
        check_not_data_folder(out, what="--out")
    except ValueError as e:
        parser.error(str(e))
    out.mkdir(parents=True, exist_ok=True)
    config = GeneratorConfig(
        seed=args.seed, resolution=args.resolution, group_size=3, groups_per_world=args.groups
    )
    renderer = Renderer(config=RendererConfig(resolution=args.resolution))
    written = []
    for i in range(args.worlds):
        world = make_world(world_seed(args.seed, "train", i), config.world)
        plans = plan_world(
            world, split="train", world_index=i, n_episodes=config.episodes_per_world, config=config
        )
        groups: dict[str, list] = {}
        for plan in plans:
            groups.setdefault(plan.metadata["group"], []).append(plan)
        path = out / f"world_{i}.png"
        world_figure(world, list(groups.values()), renderer, path)
        written.append(path)
    if args.views:
        views_figure(args.seed, renderer, out / "views.png", n=max(6, args.views - args.views % 6))
        written.append(out / "views.png")
    for p in written:
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
