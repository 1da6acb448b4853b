"""Poses <-> actions, and the policy-to-world-model frame transform T.

Conventions (used everywhere in pijepa_trl):

* A pose is ``(x, y, yaw)``: metres in a fixed world frame, yaw in radians,
  counter-clockwise from the world x axis.
* An action is ``(dx, dy, sin dpsi, cos dpsi)``: one step's displacement and
  its heading change ``dpsi = wrap(yaw[t+1] - yaw[t])``.
* ``frame="local"``: the displacement of step t is written in the body frame
  of pose t (x forward, y left). These are the world model's actions.
* ``frame="start"``: every step's displacement is written in the body frame
  of the first pose of the chunk. This is the policy's chunk convention in
  the CAST / Octo pipeline.

``start_to_local`` is the paper's transform T (eq. coord_transform):
accumulate headings ``phi_t = sum_{tau < t} atan2(sin, cos)`` and rotate each
displacement by ``-phi_t``. ``local_to_start`` is its inverse.

All functions are batched over any leading dimensions and keep the dtype and
device of their input.
"""

from __future__ import annotations

import math
from typing import Literal

import torch

from pijepa_trl.checks import check_finite, check_last_dim, check_min_ndim, check_unit_circle

Frame = Literal["local", "start"]
FRAMES = ("local", "start")

#: Default tolerance on ``|| (sin, cos) || - 1`` before an action is rejected.
CIRCLE_TOL = 0.25


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap angles (radians) to ``[-pi, pi)``.

    Example:
        >>> wrap_angle(torch.tensor([3 * math.pi / 2, -math.pi, 0.5], dtype=torch.float64)).tolist()
        [-1.5707963267948966, -3.141592653589793, 0.5]
    """
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def rotate(xy: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate 2-D vectors ``xy`` (..., 2) counter-clockwise by ``angle`` (...)."""
    c, s = torch.cos(angle), torch.sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack((c * x - s * y, s * x + c * y), dim=-1)


def _check_poses(poses: torch.Tensor, name: str = "poses") -> None:
    check_last_dim(poses, 3, name, "(..., T+1, 3) as (x, y, yaw)")
    check_min_ndim(poses, 2, name, "(..., T+1, 3)")
    if poses.shape[-2] < 2:
        raise ValueError(f"{name}: expected at least 2 poses along dim -2, found {poses.shape[-2]}")
    check_finite(poses, name)


def _check_actions(actions: torch.Tensor, circle_tol: float | None, name: str = "actions") -> None:
    check_last_dim(actions, 4, name, "(..., T, 4) as (dx, dy, sin dpsi, cos dpsi)")
    check_min_ndim(actions, 2, name, "(..., T, 4)")
    check_finite(actions, name)
    check_unit_circle(actions[..., 2], actions[..., 3], name, circle_tol)


def _check_frame(frame: str) -> None:
    if frame not in FRAMES:
        raise ValueError(f"frame: expected one of {FRAMES}, found {frame!r}")


def _headings_before_each_step(dpsi: torch.Tensor) -> torch.Tensor:
    """(..., T) heading changes -> (..., T) heading at the start of each step, from 0."""
    return torch.cumsum(dpsi, dim=-1) - dpsi


def poses_to_actions(poses: torch.Tensor, frame: Frame = "local") -> torch.Tensor:
    """Per-step actions from a pose sequence.

    Args:
        poses: (..., T+1, 3) poses ``(x, y, yaw)``.
        frame: ``"local"`` (world model) or ``"start"`` (policy chunk).

    Returns:
        (..., T, 4) actions ``(dx, dy, sin dpsi, cos dpsi)``.

    Example:
        >>> poses = torch.tensor(
        ...     [[0.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2], [1.0, 1.0, math.pi / 2]], dtype=torch.float64
        ... )
        >>> poses_to_actions(poses, "local").round(decimals=4).tolist()
        [[1.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 1.0]]
        >>> poses_to_actions(poses, "start").round(decimals=4).tolist()
        [[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 1.0]]
    """
    _check_poses(poses)
    _check_frame(frame)
    step_xy = poses[..., 1:, :2] - poses[..., :-1, :2]  # (..., T, 2) world frame
    dpsi = wrap_angle(poses[..., 1:, 2] - poses[..., :-1, 2])  # (..., T)
    if frame == "local":
        ref_yaw = poses[..., :-1, 2]  # (..., T) heading at each step
    else:
        ref_yaw = poses[..., :1, 2].expand_as(dpsi)  # (..., T) heading of the first pose
    disp = rotate(step_xy, -ref_yaw)
    return torch.cat((disp, torch.sin(dpsi)[..., None], torch.cos(dpsi)[..., None]), dim=-1)


def actions_to_poses(
    actions: torch.Tensor,
    frame: Frame = "local",
    start: torch.Tensor | None = None,
    *,
    circle_tol: float | None = CIRCLE_TOL,
) -> torch.Tensor:
    """Integrate actions into poses: the exact inverse of :func:`poses_to_actions`.

    Args:
        actions: (..., T, 4) actions ``(dx, dy, sin dpsi, cos dpsi)``.
        frame: the frame the actions are written in.
        start: (..., 3) or (3,) start pose; ``(0, 0, 0)`` when omitted.
        circle_tol: reject (sin, cos) pairs whose norm is outside ``1 +- circle_tol``
            (``None`` accepts any, the angle is taken with atan2).

    Returns:
        (..., T+1, 3) poses, the first one being ``start``; yaw wrapped to ``[-pi, pi)``.

    Example:
        >>> a = torch.tensor([[1.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
        >>> actions_to_poses(a, "local").round(decimals=4).tolist()
        [[0.0, 0.0, 0.0], [1.0, 0.0, 1.5708], [1.0, 1.0, 1.5708]]
    """
    _check_actions(actions, circle_tol)
    _check_frame(frame)
    lead = actions.shape[:-2]
    if start is None:
        start = actions.new_zeros(3)
    else:
        check_last_dim(start, 3, "start", "(..., 3) as (x, y, yaw)")
        check_finite(start, "start")
        start = start.to(actions)
    start = start.expand(*lead, 3)
    dpsi = torch.atan2(actions[..., 2], actions[..., 3])  # (..., T)
    yaw_before = start[..., 2:3] + _headings_before_each_step(dpsi)  # (..., T)
    if frame == "local":
        world_step = rotate(actions[..., :2], yaw_before)
    else:
        world_step = rotate(actions[..., :2], start[..., 2:3].expand_as(dpsi))
    xy = start[..., None, :2] + torch.cumsum(world_step, dim=-2)  # (..., T, 2)
    yaw = yaw_before + dpsi  # (..., T)
    later = torch.cat((xy, wrap_angle(yaw)[..., None]), dim=-1)
    first = torch.cat((start[..., :2], wrap_angle(start[..., 2:3])), dim=-1)[..., None, :]
    return torch.cat((first, later), dim=-2)


def start_to_local(actions: torch.Tensor, *, circle_tol: float | None = CIRCLE_TOL) -> torch.Tensor:
    """The paper's transform T: policy (start-frame) chunk -> world-model (local) actions.

    ``phi_t = sum_{tau<t} atan2(sin dpsi_tau, cos dpsi_tau)`` and
    ``(dx, dy)_local = [[cos phi, sin phi], [-sin phi, cos phi]] (dx, dy)_start``;
    the (sin, cos) components are unchanged.

    Example:
        >>> chunk = torch.tensor([[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 1.0]], dtype=torch.float64)
        >>> start_to_local(chunk).round(decimals=4).tolist()
        [[1.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 1.0]]
    """
    _check_actions(actions, circle_tol)
    phi = _headings_before_each_step(torch.atan2(actions[..., 2], actions[..., 3]))
    return torch.cat((rotate(actions[..., :2], -phi), actions[..., 2:]), dim=-1)


def local_to_start(actions: torch.Tensor, *, circle_tol: float | None = CIRCLE_TOL) -> torch.Tensor:
    """Inverse of :func:`start_to_local`: world-model (local) actions -> policy chunk."""
    _check_actions(actions, circle_tol)
    phi = _headings_before_each_step(torch.atan2(actions[..., 2], actions[..., 3]))
    return torch.cat((rotate(actions[..., :2], phi), actions[..., 2:]), dim=-1)


def relative_poses(poses: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """Express poses (..., T, 3) in the body frame of ``origin`` (..., 3)."""
    check_last_dim(poses, 3, "poses", "(..., T, 3)")
    check_last_dim(origin, 3, "origin", "(..., 3)")
    xy = rotate(
        poses[..., :2] - origin[..., None, :2], -origin[..., None, 2].expand_as(poses[..., 0])
    )
    yaw = wrap_angle(poses[..., 2] - origin[..., None, 2])
    return torch.cat((xy, yaw[..., None]), dim=-1)
