"""Scripted expert: one controller per behaviour, collision-checked, and start-pose sampling.

An expert *segment* is ``segment_steps`` unicycle steps of one behaviour from
a start pose. It is preceded by a short *prefix* (the robot driving up to the
start pose) so that a world model can see a few context frames before the
instructed motion begins. A segment is only returned if it is collision free
and passes :func:`~pijepa_trl.navworld.checker.follows_instruction` on the
whole segment and on every window of ``check_window`` steps.

Example:
    >>> import numpy as np
    >>> from pijepa_trl.navworld.world import make_world
    >>> w, rng = make_world(2), np.random.default_rng(0)
    >>> seg = run_behaviour(w, np.array([2.5, 2.5, 0.0]), "stop", rng=rng)
    >>> seg.poses.shape, seg.behaviour
    ((17, 3), 'stop')
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pijepa_trl.navworld.checker import LANDMARK_STOP_DISTANCE, follows_instruction
from pijepa_trl.navworld.instructions import BEHAVIOURS
from pijepa_trl.navworld.landmarks import Landmark
from pijepa_trl.navworld.robot import METRES_PER_STEP, ROBOT_RADIUS, unicycle_step, wrap
from pijepa_trl.navworld.world import World

_DEG = math.pi / 180


@dataclass
class ExpertConfig:
    """Expert behaviour options."""

    segment_steps: int = 16
    """Steps of the instructed behaviour (>= 8)."""
    prefix_steps: int = 3
    """Steps driven before the instruction starts (context frames for a world model)."""
    metres_per_step: float = METRES_PER_STEP
    """Nominal step length (m); turns and approaches go slower."""
    check_window: int = 8
    """Every window of this many steps must also follow the instruction (0 disables)."""
    fov_deg: float = 90.0
    """Camera field of view: a landmark must be inside it to be a target."""

    def __post_init__(self) -> None:
        if self.segment_steps < 8:
            raise ValueError(f"segment_steps: expected >= 8, found {self.segment_steps}")
        if self.prefix_steps < 0:
            raise ValueError(f"prefix_steps: expected >= 0, found {self.prefix_steps}")
        if not 0.05 <= self.metres_per_step <= 0.5:
            raise ValueError(
                f"metres_per_step: expected in [0.05, 0.5], found {self.metres_per_step}"
            )
        if not 0 <= self.check_window <= self.segment_steps:
            raise ValueError(
                f"check_window: expected in [0, {self.segment_steps}], found {self.check_window}"
            )


@dataclass
class Segment:
    """An expert segment: ``poses`` (S+1, 3) from the start pose, for ``behaviour``."""

    behaviour: str
    poses: np.ndarray
    landmark: Landmark | None = None


def _controller(
    world: World, behaviour: str, rng: np.random.Generator, cfg: ExpertConfig, landmark
):
    """A function pose -> (v, omega) for one run of ``behaviour``, with its random constants."""
    n, step = cfg.segment_steps, cfg.metres_per_step
    if behaviour == "forward":
        v = step * rng.uniform(0.9, 1.08)
        return lambda pose: (v, rng.normal(0.0, 0.01))
    if behaviour in ("turn_left", "turn_right", "adjust_left", "adjust_right"):
        sign = 1.0 if behaviour.endswith("left") else -1.0
        if behaviour.startswith("turn"):
            total, v = rng.uniform(75, 105) * _DEG, step * rng.uniform(0.5, 0.72)
        else:
            total, v = rng.uniform(20, 35) * _DEG, step * rng.uniform(0.85, 1.05)
        rate = sign * total / n
        return lambda pose: (v, rate + rng.normal(0.0, 0.004))
    if behaviour == "stop":
        return lambda pose: (abs(rng.normal(0.0, 0.003)), rng.normal(0.0, 0.003))
    if behaviour == "towards_landmark":
        stop = landmark.radius + LANDMARK_STOP_DISTANCE

        def towards(pose):
            dist = math.hypot(landmark.x - pose[0], landmark.y - pose[1])
            bearing = float(wrap(math.atan2(landmark.y - pose[1], landmark.x - pose[0]) - pose[2]))
            omega = float(np.clip(0.6 * bearing, -0.25, 0.25))
            v = step * max(math.cos(bearing), 0.0) * min(1.0, max(dist - stop, 0.0) / step)
            return v, omega

        return towards
    if behaviour in ("follow_wall_left", "follow_wall_right"):
        side = 1.0 if behaviour == "follow_wall_left" else -1.0
        state: dict = {}

        def follow(pose):
            xy = pose[None, :2]
            d_side = float(world.ray_distance(xy, pose[2] + side * math.pi / 2)[0])
            d_diag = float(world.ray_distance(xy, pose[2] + side * math.pi / 4)[0]) / math.sqrt(2)
            d_front = float(world.ray_distance(xy, pose[2])[0])
            if "d0" not in state:
                state["d0"] = float(np.clip(d_side, 0.45, 0.85))
            err = min(d_side, d_diag, state["d0"] + 0.5) - state["d0"]
            omega = side * float(np.clip(0.9 * err, -0.25, 0.25))
            v = step * 0.9
            if d_front < 1.0:
                omega, v = -side * 0.35, step * 0.5
            return v, omega

        return follow
    raise ValueError(f"behaviour: expected one of {BEHAVIOURS}, found {behaviour!r}")


def run_behaviour(
    world: World,
    start: np.ndarray,
    behaviour: str,
    *,
    rng: np.random.Generator,
    config: ExpertConfig | None = None,
    landmark: Landmark | None = None,
) -> Segment | None:
    """Drive ``behaviour`` from ``start`` (3,); None if it collides or fails its instruction."""
    cfg = config or ExpertConfig()
    if behaviour == "towards_landmark" and landmark is None:
        raise ValueError("behaviour 'towards_landmark' needs a landmark")
    control = _controller(world, behaviour, rng, cfg, landmark)
    poses = [np.asarray(start, np.float64)]
    for _ in range(cfg.segment_steps):
        v, omega = control(poses[-1])
        nxt = unicycle_step(poses[-1], v, omega)
        if not world.segment_free(poses[-1], nxt, ROBOT_RADIUS):
            return None
        poses.append(nxt)
    poses = np.stack(poses)
    meta = {"behaviour": behaviour, "landmark": landmark.to_dict() if landmark else None}
    if not follows_instruction(meta, poses[0], poses[1:], world):
        return None
    k = cfg.check_window
    if k and k < cfg.segment_steps:
        for t in range(cfg.segment_steps - k + 1):
            if not follows_instruction(meta, poses[t], poses[t + 1 : t + k + 1], world):
                return None
    return Segment(behaviour=behaviour, poses=poses, landmark=landmark)


def visible_landmarks(
    world: World, pose: np.ndarray, *, fov_deg: float = 90.0, margin_deg: float = 8.0
):
    """Landmarks inside the field of view (with a margin) and in line of sight, with distances."""
    out = []
    for lm in world.landmarks:
        dist = math.hypot(lm.x - pose[0], lm.y - pose[1])
        ang = math.atan2(lm.y - pose[1], lm.x - pose[0])
        bearing = float(wrap(ang - pose[2]))
        if abs(bearing) > (fov_deg / 2 - margin_deg) * _DEG:
            continue
        if float(world.ray_distance(pose[None, :2], ang)[0]) < dist:
            continue
        out.append((lm, dist))
    return out


def prefix_poses(
    world: World, start: np.ndarray, *, rng: np.random.Generator, config: ExpertConfig
):
    """(P+1, 3) poses of the robot driving up to ``start`` (last row == start), collision free."""
    p = config.prefix_steps
    for v_scale in (rng.uniform(0.6, 1.0), 0.3, 0.0):
        v = config.metres_per_step * v_scale
        omega = rng.normal(0.0, 0.05) if v > 0 else 0.0
        poses = [np.asarray(start, np.float64)]
        ok = True
        for _ in range(p):
            x, y, yaw = poses[-1]
            prev_yaw = yaw - omega
            mid = prev_yaw + omega / 2
            prev = np.array([x - v * math.cos(mid), y - v * math.sin(mid), float(wrap(prev_yaw))])
            if not world.segment_free(prev, poses[-1], ROBOT_RADIUS):
                ok = False
                break
            poses.append(prev)
        if ok:
            return np.stack(poses[::-1])
    return None


def sample_start(
    world: World, rng: np.random.Generator, *, config: ExpertConfig
) -> np.ndarray | None:
    """A start pose: beside a wall (for wall following), facing a landmark, or anywhere free."""
    kind = rng.choice(["wall", "landmark", "free"], p=[0.3, 0.4, 0.3])
    cells = world.free_cells()
    for _ in range(40):
        r, c = cells[int(rng.integers(len(cells)))]
        if kind == "wall":
            dirs = [
                (dr, dc)
                for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0))
                if world.grid[r + dr, c + dc]
            ]
            if not dirs:
                continue
            dr, dc = dirs[int(rng.integers(len(dirs)))]
            gap = rng.uniform(0.5, 0.75)
            # along the cell's wall face, at ``gap`` from it
            x = c + 0.5 + dc * (0.5 - gap) + (dr != 0) * rng.uniform(-0.4, 0.4)
            y = r + 0.5 + dr * (0.5 - gap) + (dc != 0) * rng.uniform(-0.4, 0.4)
            wall_dir = math.atan2(dr, dc)
            side = 1.0 if rng.random() < 0.5 else -1.0  # wall on the left (+) or right (-)
            yaw = wall_dir - side * math.pi / 2 + rng.normal(0, 0.08)
        elif kind == "landmark" and world.landmarks:
            lm = world.landmarks[int(rng.integers(len(world.landmarks)))]
            dist, ang = rng.uniform(2.2, 5.0), rng.uniform(-math.pi, math.pi)
            x, y = lm.x + dist * math.cos(ang), lm.y + dist * math.sin(ang)
            yaw = ang + math.pi + rng.normal(0, 0.3)
        else:
            x, y = c + rng.uniform(0.2, 0.8), r + rng.uniform(0.2, 0.8)
            yaw = rng.uniform(-math.pi, math.pi)
        pose = np.array([x, y, float(wrap(yaw))])
        if world.is_free(pose[None, :2], ROBOT_RADIUS + 0.1)[0]:
            return pose
    return None


def feasible_segments(
    world: World, start: np.ndarray, *, rng: np.random.Generator, config: ExpertConfig
) -> dict[str, Segment]:
    """Every behaviour the expert can do from ``start``, keyed by behaviour name."""
    out: dict[str, Segment] = {}
    for behaviour in BEHAVIOURS:
        landmark = None
        if behaviour == "towards_landmark":
            targets = [
                lm
                for lm, d in visible_landmarks(world, start, fov_deg=config.fov_deg)
                if 2.0 <= d <= 7.0
            ]
            if not targets:
                continue
            landmark = targets[int(rng.integers(len(targets)))]
        seg = run_behaviour(world, start, behaviour, rng=rng, config=config, landmark=landmark)
        if seg is not None:
            out[behaviour] = seg
    return out
