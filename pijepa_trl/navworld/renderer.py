"""Egocentric CPU renderer: vectorised raycasting of walls, floor/ceiling casting, landmark sprites.

All columns of all robots are cast at once (DDA over the world grid); floor
and ceiling are texture-mapped per pixel; landmarks are upright sprites drawn
at their true size and depth-tested against the walls; every pixel is shaded
by its distance. Pure numpy, batched over robots.

Example:
    >>> import numpy as np
    >>> from pijepa_trl.navworld.world import make_world
    >>> r = Renderer(config=RendererConfig(resolution=32))
    >>> frames = r.render(make_world(0), np.array([[3.5, 3.5, 0.0], [4.5, 5.5, 1.0]]))
    >>> frames.shape, frames.dtype
    ((2, 32, 32, 3), dtype('uint8'))
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from pijepa_trl.navworld.landmarks import sprite_table
from pijepa_trl.navworld.raycast import cast_rays
from pijepa_trl.navworld.textures import TEXELS, ceiling_texture, floor_textures, wall_textures
from pijepa_trl.navworld.world import World

#: Image sides the renderer (and the generator) accepts.
SUPPORTED_RESOLUTIONS = (32, 48, 64, 96, 128, 160, 224, 256)
_CHUNK_PIXELS = 64 * 64 * 64


@dataclass
class RendererConfig:
    """Camera and shading options."""

    resolution: int = 64
    """Image side in pixels (square images); one of SUPPORTED_RESOLUTIONS."""
    fov_deg: float = 90.0
    """Horizontal field of view in degrees."""
    camera_height: float = 0.5
    """Camera height above the floor (m)."""
    fog_distance: float = 9.0
    """Distance (m) at which shading reaches its darkest."""
    min_light: float = 0.3
    """Brightness left at ``fog_distance`` and beyond."""
    supersample: int = 1
    """Rays per pixel side: the frame is rendered at ``resolution * supersample`` and each
    pixel is the mean of its ``supersample**2`` rays, as a real sensor integrates the light
    over a pixel. With 1 ray per pixel every texture edge snaps from one pixel to the next,
    so a move of a few millimetres flips pixels and the image is a rough function of pose."""

    def __post_init__(self) -> None:
        if self.resolution not in SUPPORTED_RESOLUTIONS:
            raise ValueError(
                f"resolution: expected one of {SUPPORTED_RESOLUTIONS}, found {self.resolution!r}"
            )
        if not 20.0 <= self.fov_deg <= 170.0:
            raise ValueError(f"fov_deg: expected in [20, 170] degrees, found {self.fov_deg}")
        if not 0.05 <= self.camera_height <= 1.5:
            raise ValueError(
                f"camera_height: expected in [0.05, 1.5] m, found {self.camera_height}"
            )
        if self.fog_distance <= 0:
            raise ValueError(f"fog_distance: expected > 0, found {self.fog_distance}")
        if not 0.0 <= self.min_light <= 1.0:
            raise ValueError(f"min_light: expected in [0, 1], found {self.min_light}")
        if not isinstance(self.supersample, int) or not 1 <= self.supersample <= 4:
            raise ValueError(f"supersample: expected an int in [1, 4], found {self.supersample!r}")


class Renderer:
    """Renders (B, H, W, 3) uint8 egocentric views of one world from B poses.

    Args:
        config: camera options.
    """

    def __init__(self, *, config: RendererConfig | None = None):
        self.config = config or RendererConfig()
        self.height = self.width = self.config.resolution
        res = self._rays = self.config.resolution * self.config.supersample  # rays per side
        half_fov = math.radians(self.config.fov_deg) / 2
        self.focal = (res / 2) / math.tan(half_fov)  # pixels
        # Screen column -> lateral offset of the camera ray at depth 1 (right positive).
        self.col_offset = ((np.arange(res) + 0.5) - res / 2) / self.focal  # (W,)
        self.row_offset = ((np.arange(res) + 0.5) - res / 2) / self.focal  # (H,) down positive
        # One texel atlas for everything, so that a frame is a single gather of indices.
        walls = wall_textures().reshape(-1, 3)
        floors = floor_textures().reshape(-1, 3)
        ceiling = ceiling_texture().reshape(-1, 3)
        sky_t = np.clip((res / 2 - np.arange(res) - 0.5) / (res / 2), 0, 1)[:, None]  # (H, 1)
        sky = (1 - sky_t) * np.array([200, 220, 240]) + sky_t * np.array([90, 150, 225])  # (H, 3)
        self._floor_offset = len(walls)
        self._ceiling_offset = self._floor_offset + len(floors)
        self._sky_offset = self._ceiling_offset + len(ceiling)
        self._palette_offset = self._sky_offset + res
        self._atlas = np.concatenate((walls, floors, ceiling, sky.astype(np.uint8)), axis=0)

    def render(self, world: World, poses: np.ndarray) -> np.ndarray:
        """Views of ``world`` from ``poses``.

        Args:
            world: the world.
            poses: (..., 3) robot poses (x, y, yaw).

        Returns:
            (..., H, W, 3) uint8 frames.
        """
        poses = np.asarray(poses, np.float64)
        if poses.shape[-1:] != (3,):
            raise ValueError(f"poses: expected (..., 3) as (x, y, yaw), found shape {poses.shape}")
        if not np.isfinite(poses).all():
            raise ValueError("poses: found NaN or inf")
        lead = poses.shape[:-1]
        flat = poses.reshape(-1, 3)  # (B, 3)
        if flat.shape[0] == 0:
            return np.zeros((*lead, self.height, self.width, 3), np.uint8)
        # Chunks of ~256k rays keep the temporaries in cache (faster for big batches).
        chunk = max(1, _CHUNK_PIXELS // (self._rays * self._rays))
        img = np.concatenate(
            [self._render_flat(world, flat[i : i + chunk]) for i in range(0, len(flat), chunk)]
        )
        return img.reshape(*lead, self.height, self.width, 3)

    def _render_flat(self, world: World, poses: np.ndarray) -> np.ndarray:
        cfg = self.config
        b, h, w = poses.shape[0], self._rays, self._rays
        half = h // 2
        cam_h, wall_h = cfg.camera_height, world.wall_height
        cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        fwd = np.stack((cos, sin), 1)  # (B, 2)
        right = np.stack((sin, -cos), 1)  # (B, 2)
        rays = fwd[:, None, :] + self.col_offset[None, :, None] * right[:, None, :]  # (B, W, 2)
        origins = np.repeat(poses[:, None, :2], w, axis=1)  # (B, W, 2)

        # --- walls: one DDA ray per column
        hits = cast_rays(world.grid, origins.reshape(-1, 2), rays.reshape(-1, 2))
        depth_col = np.maximum(hits.distance.reshape(b, w), 1e-3).astype(np.float32)  # (B, W)
        tex_id = world.grid[hits.cell[:, 0], hits.cell[:, 1]].reshape(b, w).astype(np.int32)
        tex_u = np.minimum((hits.u.reshape(b, w) * TEXELS).astype(np.int32), TEXELS - 1)
        col_base = tex_id * (TEXELS * TEXELS) + tex_u  # (B, W) atlas index of texel row 0
        side_light = np.where(hits.side.reshape(b, w) == 1, 0.78, 1.0).astype(np.float32)  # (B, W)

        # Height (m) seen at each pixel row if the surface were at depth d: z = cam_h - row_offset * d
        row = self.row_offset.astype(np.float32)  # (H,)
        z_wall = cam_h - row[None, :, None] * depth_col[:, None, :]  # (B, H, W)
        is_wall = (z_wall >= 0) & (z_wall < wall_h)
        tex_v = ((wall_h - z_wall) % np.float32(1.0) * TEXELS).astype(np.int32)
        np.clip(tex_v, 0, TEXELS - 1, out=tex_v)
        wall_idx = col_base[:, None, :] + tex_v * TEXELS  # (B, H, W)

        # --- floor (rows below the horizon) and ceiling / sky (rows above)
        rays32 = rays.astype(np.float32)
        pos32 = poses[:, :2].astype(np.float32)
        d_floor = (cam_h / row[half:]).astype(np.float32)  # (H/2,) forward depth of each floor row
        rows_n, cols_n = world.grid.shape
        fx = pos32[:, None, None, 0] + d_floor[None, :, None] * rays32[:, None, :, 0]  # (B, H/2, W)
        fy = pos32[:, None, None, 1] + d_floor[None, :, None] * rays32[:, None, :, 1]
        cx, cy = np.floor(fx), np.floor(fy)
        fu = ((fx - cx) * TEXELS).astype(np.int32)
        fv = ((fy - cy) * TEXELS).astype(np.int32)
        cxi = np.clip(cx.astype(np.int32), 0, cols_n - 1)
        cyi = np.clip(cy.astype(np.int32), 0, rows_n - 1)
        ftex = world.floor[cyi, cxi].astype(np.int32)
        floor_idx = self._floor_offset + (ftex * TEXELS + fv) * TEXELS + fu  # (B, H/2, W)
        depth_floor = np.broadcast_to(d_floor[None, :, None], (b, h - half, w))

        if world.outdoor:
            top_idx = np.broadcast_to(
                (self._sky_offset + np.arange(half, dtype=np.int32))[None, :, None], (b, half, w)
            )
            depth_top = np.full((b, half, w), np.inf, np.float32)
        else:
            d_ceil = ((wall_h - cam_h) / -row[:half]).astype(np.float32)  # (H/2,)
            qx = pos32[:, None, None, 0] + d_ceil[None, :, None] * rays32[:, None, :, 0]
            qy = pos32[:, None, None, 1] + d_ceil[None, :, None] * rays32[:, None, :, 1]
            cu = ((qx - np.floor(qx)) * TEXELS).astype(np.int32)
            cv = ((qy - np.floor(qy)) * TEXELS).astype(np.int32)
            top_idx = self._ceiling_offset + cv * TEXELS + cu  # (B, H/2, W)
            depth_top = np.broadcast_to(d_ceil[None, :, None], (b, half, w))

        idx = np.concatenate((top_idx, floor_idx), axis=1)  # (B, H, W)
        depth = np.concatenate((depth_top, depth_floor), axis=1)  # (B, H, W)
        idx = np.where(is_wall, wall_idx, idx)
        depth = np.where(is_wall, depth_col[:, None, :], depth)
        light = np.where(is_wall, side_light[:, None, :], np.float32(1.0))  # (B, H, W)

        atlas = self._atlas
        if world.landmarks:
            tab = sprite_table(world.landmarks)
            atlas = np.concatenate((atlas, tab["colour"].reshape(-1, 3).astype(np.uint8)), axis=0)
            self._draw_sprites(world, tab, poses, fwd, right, depth_col, idx, depth, light)

        fog = np.clip(1.0 - depth / np.float32(cfg.fog_distance), 0.0, 1.0)
        fog = cfg.min_light + (1 - cfg.min_light) * fog
        if world.outdoor:
            fog = np.where(np.isinf(depth), np.float32(1.0), 0.5 + 0.5 * fog)
        light *= fog
        out = atlas[idx].astype(np.float32)  # (B, H, W, 3), one ray per entry
        out *= light[..., None]
        np.clip(out, 0, 255, out=out)
        s = cfg.supersample
        if s > 1:  # box filter: each pixel is the mean of its s x s rays
            out = out.reshape(b, h // s, s, w // s, s, 3).mean(axis=(2, 4)) + np.float32(0.5)
        return out.astype(np.uint8)

    def _draw_sprites(self, world, tab, poses, fwd, right, depth_col, idx, depth, light) -> None:
        """Paint landmark sprites into ``idx``/``depth``/``light`` (B, H, W), in place."""
        cam_h = self.config.camera_height
        b, h, w = idx.shape
        n_l, n_p = tab["z0"].shape
        lm_xy = np.array([[lm.x, lm.y] for lm in world.landmarks])  # (L, 2)
        rel = lm_xy[None, :, :] - poses[:, None, :2]  # (B, L, 2)
        s_depth = np.einsum("blk,bk->bl", rel, fwd).astype(np.float32)  # (B, L)
        s_lat = np.einsum("blk,bk->bl", rel, right).astype(np.float32)  # (B, L)
        max_w = np.maximum(tab["w0"], tab["w1"]).max(axis=1)  # (L,)
        d = np.maximum(s_depth, 0.1)
        # Lateral offset (m) of each column's ray from the sprite centre, at the sprite depth.
        a = np.abs(
            self.col_offset[None, None, :].astype(np.float32) * d[..., None] - s_lat[..., None]
        )
        cols_hit = (a < max_w[None, :, None]) & (d[..., None] < depth_col[:, None, :])  # (B, L, W)
        cols_hit &= (s_depth > 0.1)[..., None]
        vis = cols_hit.any(axis=2)  # (B, L)
        if not vis.any():
            return
        bk, lk = np.nonzero(vis)  # visible (robot, landmark) pairs, K of them
        rank = (np.cumsum(vis, axis=1) - 1)[bk, lk]  # (K,) slot among the robot's visible sprites
        dk = d[bk, lk]  # (K,)
        ak = a[bk, lk]  # (K, W)
        z = cam_h - self.row_offset[None, :].astype(np.float32) * dk[:, None]  # (K, H)
        z0, z1 = tab["z0"][lk][..., None], tab["z1"][lk][..., None]  # (K, P, 1)
        w0, w1 = tab["w0"][lk][..., None], tab["w1"][lk][..., None]
        t = (z[:, None, :] - z0) / np.maximum(z1 - z0, 1e-6)  # (K, P, H)
        half_w = w0 + (w1 - w0) * t
        ellipse = w0 * np.sqrt(np.clip(1 - (2 * t - 1) ** 2, 0, 1))
        half_w = np.where(tab["round"][lk][..., None], ellipse, half_w)
        half_w = np.where((t >= 0) & (t < 1), half_w, -1.0).astype(np.float32)  # (K, P, H)
        covered = ak[:, None, None, :] < half_w[..., None]  # (K, P, H, W)
        covered &= cols_hit[bk, lk][:, None, None, :]
        # Within a landmark the first part wins.
        part = np.full(covered.shape[:1] + covered.shape[2:], -1, np.int32)  # (K, H, W)
        for j in range(n_p - 1, -1, -1):
            part = np.where(covered[:, j], j, part)
        any_part = part >= 0
        np.maximum(part, 0, out=part)
        ki = np.arange(len(bk))[:, None, None]
        hw = half_w[ki, part, np.arange(h)[None, :, None]]  # (K, H, W)
        shade = 1.0 - 0.35 * np.clip(ak[:, None, :] / np.maximum(hw, 1e-3), 0, 1) ** 2
        sprite_idx = self._palette_offset + lk[:, None, None] * n_p + part  # (K, H, W)
        sprite_depth = np.where(any_part, dk[:, None, None], np.float32(np.inf))  # (K, H, W)
        # Nearest sprite wins: each pass takes at most one sprite per robot, so the
        # fancy-indexed updates never write one robot twice.
        for j in range(int(rank.max()) + 1):
            sel = rank == j
            rb = bk[sel]  # (K_j,) distinct robots
            nearer = sprite_depth[sel] < depth[rb]  # (K_j, H, W)
            idx[rb] = np.where(nearer, sprite_idx[sel], idx[rb])
            light[rb] = np.where(nearer, shade[sel].astype(np.float32), light[rb])
            depth[rb] = np.where(nearer, sprite_depth[sel], depth[rb])


def renderer_of(metadata: dict) -> Renderer:
    """The camera a NavWorld episode was recorded with, from its ``metadata`` (cached)."""
    # stores written before supersampling existed were rendered with one ray per pixel
    return _cached_renderer(
        int(metadata["resolution"]),
        float(metadata["fov_deg"]),
        int(metadata.get("supersample", 1)),
    )


@lru_cache(maxsize=8)
def _cached_renderer(resolution: int, fov_deg: float, supersample: int) -> Renderer:
    return Renderer(
        config=RendererConfig(resolution=resolution, fov_deg=fov_deg, supersample=supersample)
    )
