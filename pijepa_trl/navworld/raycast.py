"""Vectorised DDA ray casting over an occupancy grid (all rays at once).

The grid is indexed ``grid[row, col]`` with ``row = floor(y)`` and
``col = floor(x)`` (one cell = one metre); a non-zero cell is a wall. The
world's border must be walls, so every ray hits something.

Example:
    >>> import numpy as np
    >>> grid = np.ones((5, 5), np.int16); grid[1:4, 1:4] = 0
    >>> hit = cast_rays(grid, np.array([[1.5, 2.5]]), np.array([[1.0, 0.0]]))
    >>> float(hit.distance[0]), int(hit.cell[0, 1])
    (2.5, 4)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_BIG = 1e30


@dataclass(frozen=True)
class RayHits:
    """Where each ray first meets a wall.

    Attributes:
        distance: (N,) distance along the ray, in units of the ray direction's length
            (with a camera ray ``forward + camx * right`` this is the perpendicular depth).
        side: (N,) 0 if the ray crossed a vertical grid line (x = const), 1 if horizontal.
        cell: (N, 2) (row, col) of the wall cell hit.
        u: (N,) position along the wall face in [0, 1) (for texturing).
    """

    distance: np.ndarray
    side: np.ndarray
    cell: np.ndarray
    u: np.ndarray


def cast_rays(grid: np.ndarray, origins: np.ndarray, directions: np.ndarray) -> RayHits:
    """Cast rays from ``origins`` (N, 2) along ``directions`` (N, 2) (x, y; need not be unit).

    Returns a :class:`RayHits`. Origins inside a wall report distance 0.
    """
    if origins.ndim != 2 or origins.shape[-1] != 2 or directions.shape != origins.shape:
        raise ValueError(
            f"expected origins and directions of one shape (N, 2), found {origins.shape} and {directions.shape}"
        )
    n = origins.shape[0]
    rows, cols = grid.shape
    if not (grid[0].all() and grid[-1].all() and grid[:, 0].all() and grid[:, -1].all()):
        raise ValueError("grid: expected walls (non-zero cells) all around its border")
    if n <= 4:
        return _cast_few(grid, origins, directions)
    px, py = origins[:, 0].astype(np.float64), origins[:, 1].astype(np.float64)
    dx, dy = directions[:, 0].astype(np.float64), directions[:, 1].astype(np.float64)
    map_x = np.clip(np.floor(px).astype(np.int64), 0, cols - 1)
    map_y = np.clip(np.floor(py).astype(np.int64), 0, rows - 1)
    with np.errstate(divide="ignore"):
        delta_x = np.where(dx == 0, _BIG, np.abs(1.0 / np.where(dx == 0, 1.0, dx)))
        delta_y = np.where(dy == 0, _BIG, np.abs(1.0 / np.where(dy == 0, 1.0, dy)))
    step_x = np.where(dx < 0, -1, 1)
    step_y = np.where(dy < 0, -1, 1)
    side_x = np.where(dx < 0, (px - map_x) * delta_x, (map_x + 1.0 - px) * delta_x)
    side_y = np.where(dy < 0, (py - map_y) * delta_y, (map_y + 1.0 - py) * delta_y)

    flat = grid.reshape(-1)
    distance = np.zeros(n)
    side = np.zeros(n, np.int8)
    cell = np.stack((map_y, map_x), axis=1)
    # Rays starting inside a wall are done at distance 0.
    active = np.nonzero(flat[map_y * cols + map_x] == 0)[0]
    mx, my, sx, sy = map_x[active], map_y[active], side_x[active], side_y[active]
    ddx, ddy, stx, sty = delta_x[active], delta_y[active], step_x[active], step_y[active]
    for _ in range(rows + cols + 2):
        if active.size == 0:
            break
        go_x = sx < sy
        mx = np.where(go_x, mx + stx, mx)
        my = np.where(go_x, my, my + sty)
        dist = np.where(go_x, sx, sy)
        sx = np.where(go_x, sx + ddx, sx)
        sy = np.where(go_x, sy, sy + ddy)
        hit = flat[my * cols + mx] != 0
        if hit.any():
            idx = active[hit]
            distance[idx] = dist[hit]
            side[idx] = np.where(go_x[hit], 0, 1)
            cell[idx, 0], cell[idx, 1] = my[hit], mx[hit]
            keep = ~hit
            active, mx, my, sx, sy = active[keep], mx[keep], my[keep], sx[keep], sy[keep]
            ddx, ddy, stx, sty = ddx[keep], ddy[keep], stx[keep], sty[keep]
    along = np.where(side == 0, py + distance * dy, px + distance * dx)
    return RayHits(distance=distance, side=side, cell=cell, u=along - np.floor(along))


def _cast_few(grid: np.ndarray, origins: np.ndarray, directions: np.ndarray) -> RayHits:
    """The same DDA in plain Python floats: much faster than numpy for a handful of rays."""
    rows, cols = grid.shape
    out = []
    for (px, py), (dx, dy) in zip(origins.tolist(), directions.tolist()):
        mx = min(max(int(math.floor(px)), 0), cols - 1)
        my = min(max(int(math.floor(py)), 0), rows - 1)
        ddx = abs(1.0 / dx) if dx != 0 else _BIG
        ddy = abs(1.0 / dy) if dy != 0 else _BIG
        stx, sty = (-1, 1)[dx >= 0], (-1, 1)[dy >= 0]
        sx = (px - mx) * ddx if dx < 0 else (mx + 1.0 - px) * ddx
        sy = (py - my) * ddy if dy < 0 else (my + 1.0 - py) * ddy
        dist, side = 0.0, 0
        while grid[my, mx] == 0:
            if sx < sy:
                mx, dist, sx, side = mx + stx, sx, sx + ddx, 0
            else:
                my, dist, sy, side = my + sty, sy, sy + ddy, 1
        out.append((dist, side, my, mx, py + dist * dy if side == 0 else px + dist * dx))
    arr = np.array(out, np.float64).reshape(-1, 5)
    along = arr[:, 4]
    return RayHits(
        distance=arr[:, 0],
        side=arr[:, 1].astype(np.int8),
        cell=arr[:, 2:4].astype(np.int64),
        u=along - np.floor(along),
    )
