"""Robot motion: unicycle kinematics and collision-safe moves (stop or slide, never through walls).

Example:
    >>> import numpy as np
    >>> from pijepa_trl.navworld.world import make_world
    >>> unicycle_step(np.array([1.0, 1.0, 0.0]), 0.25, 0.0).round(3).tolist()
    [1.25, 1.0, 0.0]
    >>> w = make_world(0)
    >>> p, hit = move(w, np.array([1.5, 1.5, np.pi]), (5.0, 0.0, 0.0))  # drive into the west wall
    >>> bool(hit), bool(w.is_free(p[None, :2])[0])
    (True, True)
"""

from __future__ import annotations

import math

import numpy as np

from pijepa_trl.navworld.world import World

#: CAST-like step length (m).
METRES_PER_STEP = 0.25
#: Robot footprint radius (m).
ROBOT_RADIUS = 0.2
#: Longest straight sub-move checked for collisions (m), well under a cell.
_SUBSTEP = 0.05


def wrap(angle: float | np.ndarray) -> float | np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def unicycle_step(pose: np.ndarray, v: float, omega: float) -> np.ndarray:
    """One unicycle step: advance ``v`` metres along an arc turning by ``omega`` radians."""
    x, y, yaw = pose
    mid = yaw + omega / 2
    return np.array([x + v * math.cos(mid), y + v * math.sin(mid), float(wrap(yaw + omega))])


def local_action(pose: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    """The (dx, dy, dpsi) of the step from ``pose`` to ``nxt`` in the body frame of ``pose``."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    ddx, ddy = nxt[0] - pose[0], nxt[1] - pose[1]
    return np.array([c * ddx + s * ddy, -s * ddx + c * ddy, float(wrap(nxt[2] - pose[2]))])


def move(
    world: World,
    pose: np.ndarray,
    action: tuple[float, float, float] | np.ndarray,
    *,
    radius: float = ROBOT_RADIUS,
    slide: bool = True,
) -> tuple[np.ndarray, bool]:
    """Apply a body-frame move ``(dx, dy, dpsi)`` with collisions.

    The displacement is split into sub-moves of at most 5 cm; a sub-move that
    would touch a wall or landmark is replaced by its x-only or y-only part
    (sliding along the obstacle) or dropped. The heading change always applies.

    Returns:
        The new pose (3,) and whether a collision happened.
    """
    pose = np.asarray(pose, np.float64)
    dx, dy, dpsi = (float(v) for v in action)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    wx, wy = c * dx - s * dy, s * dx + c * dy  # world-frame displacement
    n = max(1, math.ceil(math.hypot(wx, wy) / _SUBSTEP))
    sx, sy = wx / n, wy / n
    x, y = pose[0], pose[1]
    collided = False
    for _ in range(n):
        options = [(x + sx, y + sy)]
        if slide:
            options += [(x + sx, y), (x, y + sy)]
        pts = np.array(options)
        ok = world.is_free(pts, radius)
        if ok[0]:
            x, y = options[0]
            continue
        collided = True
        if slide and ok[1:].any():
            x, y = options[1 + int(np.argmax(ok[1:]))]
        else:
            break
    return np.array([x, y, float(wrap(pose[2] + dpsi))]), collided
