"""Procedural textures for walls, floors and ceilings (made once, from a fixed seed).

Each texture covers one square metre with ``TEXELS x TEXELS`` texels. Walls
and floors refer to textures by index; index 0 of :func:`wall_textures` is
unused (0 marks free space in a world's grid).

Example:
    >>> wall_textures().shape[1:], floor_textures().dtype
    ((32, 32, 3), dtype('uint8'))
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

#: Texels per metre (and per texture side).
TEXELS = 32

#: Wall texture names, index i+1 in :func:`wall_textures` (0 is "no wall").
WALL_NAMES = (
    "red_brick",
    "grey_brick",
    "beige_panel",
    "blue_tile",
    "wood_plank",
    "green_plaster",
    "hedge",
    "fence",
    "stone",
)
#: Indoor wall textures (indices into :func:`wall_textures`).
INDOOR_WALLS = (1, 2, 3, 4, 5, 6)
#: Outdoor wall textures.
OUTDOOR_WALLS = (7, 8, 9)

#: Floor texture names, index i in :func:`floor_textures`.
FLOOR_NAMES = ("checker", "wood", "carpet", "terracotta", "concrete", "grass", "gravel")
INDOOR_FLOORS = (0, 1, 2, 3, 4)
OUTDOOR_FLOORS = (5, 6)


def _noise(rng: np.random.Generator, scale: float, smooth: int = 1) -> np.ndarray:
    n = rng.normal(0.0, scale, (TEXELS, TEXELS))
    for _ in range(smooth):
        n = (n + np.roll(n, 1, 0) + np.roll(n, 1, 1) + np.roll(n, (1, 1), (0, 1))) / 2.0
    return n[..., None]


def _bricks(rng, base, mortar, rows=4, cols=2) -> np.ndarray:
    t = np.ones((TEXELS, TEXELS, 3)) * np.array(base, float)
    bh, bw = TEXELS // rows, TEXELS // cols
    yy, xx = np.mgrid[0:TEXELS, 0:TEXELS]
    row = yy // bh
    xs = (xx + (row % 2) * (bw // 2)) % TEXELS
    brick_id = row * cols + xs // bw
    tint = rng.uniform(0.8, 1.15, brick_id.max() + 1)[brick_id][..., None]
    t = t * tint
    is_mortar = ((yy % bh) < 2) | ((xs % bw) < 2)
    t[is_mortar] = mortar
    return t + _noise(rng, 10)


def _panel(rng, base, seam, every=16) -> np.ndarray:
    t = np.ones((TEXELS, TEXELS, 3)) * np.array(base, float) + _noise(rng, 5, 2)
    xx = np.arange(TEXELS)
    t[:, (xx % every) < 1] = seam
    t[-3:, :] = np.array(seam) * 0.9  # skirting board
    return t


def _tiles(rng, a, b, n=4, grout=None) -> np.ndarray:
    yy, xx = np.mgrid[0:TEXELS, 0:TEXELS]
    s = TEXELS // n
    check = ((yy // s + xx // s) % 2).astype(bool)
    t = np.where(check[..., None], np.array(a, float), np.array(b, float))
    if grout is not None:
        t[(yy % s == 0) | (xx % s == 0)] = grout
    return t + _noise(rng, 6)


def _planks(rng, base, n=4, vertical=False) -> np.ndarray:
    yy, xx = np.mgrid[0:TEXELS, 0:TEXELS]
    along, across = (yy, xx) if vertical else (xx, yy)
    s = TEXELS // n
    plank = across // s
    tint = rng.uniform(0.8, 1.15, n + 1)[plank][..., None]
    grain = 8 * np.sin(along[..., None] * 0.7 + plank[..., None] * 2.0)
    t = np.array(base, float) * tint + grain + _noise(rng, 6)
    t[(across % s) == 0] = np.array(base) * 0.5
    return t


@lru_cache(maxsize=1)
def wall_textures() -> np.ndarray:
    """(1 + len(WALL_NAMES), TEXELS, TEXELS, 3) uint8; index 0 is unused."""
    rng = np.random.default_rng(1234)
    texs = [np.zeros((TEXELS, TEXELS, 3))]
    texs.append(_bricks(rng, (150, 60, 45), (190, 180, 170)))
    texs.append(_bricks(rng, (125, 125, 130), (70, 70, 75), rows=5, cols=3))
    texs.append(_panel(rng, (205, 190, 160), (120, 105, 85)))
    texs.append(_tiles(rng, (150, 185, 215), (170, 205, 230), n=8, grout=(230, 235, 240)))
    texs.append(_planks(rng, (140, 95, 55), n=6, vertical=True))
    texs.append(_panel(rng, (120, 160, 120), (70, 100, 70), every=32))
    # Outdoor: hedge (leafy noise), fence (vertical boards), stone wall.
    hedge = np.array((45, 110, 40), float) + _noise(rng, 30, 1) * np.array((0.6, 1.0, 0.5))
    texs.append(hedge)
    texs.append(_planks(rng, (170, 135, 90), n=5, vertical=True))
    texs.append(_bricks(rng, (150, 145, 130), (95, 90, 80), rows=3, cols=2) + _noise(rng, 15))
    return np.clip(np.stack(texs), 0, 255).astype(np.uint8)


@lru_cache(maxsize=1)
def floor_textures() -> np.ndarray:
    """(len(FLOOR_NAMES), TEXELS, TEXELS, 3) uint8."""
    rng = np.random.default_rng(4321)
    texs = [
        _tiles(rng, (200, 200, 195), (90, 90, 95), n=2),
        _planks(rng, (165, 120, 75), n=4),
        np.array((70, 80, 140), float) + _noise(rng, 12, 1),
        _tiles(rng, (185, 95, 60), (170, 85, 55), n=4, grout=(210, 200, 185)),
        np.array((150, 150, 145), float) + _noise(rng, 14, 2),
        np.array((70, 140, 55), float) + _noise(rng, 22, 1) * np.array((0.5, 1.0, 0.4)),
        np.array((165, 155, 135), float) + _noise(rng, 25, 0),
    ]
    return np.clip(np.stack(texs), 0, 255).astype(np.uint8)


@lru_cache(maxsize=1)
def ceiling_texture() -> np.ndarray:
    """(TEXELS, TEXELS, 3) uint8: ceiling panels with a light in the middle of each metre."""
    rng = np.random.default_rng(99)
    t = np.ones((TEXELS, TEXELS, 3)) * 215.0 + _noise(rng, 4, 2)
    yy, xx = np.mgrid[0:TEXELS, 0:TEXELS]
    t[(yy % 16 == 0) | (xx % 16 == 0)] = (150, 150, 155)
    light = (np.abs(yy - 16) < 5) & (np.abs(xx - 16) < 3)
    t[light] = (255, 255, 235)
    return np.clip(t, 0, 255).astype(np.uint8)
