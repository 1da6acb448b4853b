import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pijepa_trl.geometry import (
    FRAMES,
    actions_to_poses,
    local_to_start,
    poses_to_actions,
    start_to_local,
    wrap_angle,
)

coord = st.floats(-50, 50, allow_nan=False, allow_infinity=False)
yaw = st.floats(-20, 20, allow_nan=False, allow_infinity=False)


@st.composite
def pose_sequences(draw):
    """(B, T+1, 3) float64 pose sequences with arbitrary (unwrapped) yaws."""
    batch = draw(st.integers(1, 3))
    steps = draw(st.integers(1, 6))
    vals = draw(
        st.lists(
            st.tuples(coord, coord, yaw), min_size=batch * (steps + 1), max_size=batch * (steps + 1)
        )
    )
    return torch.tensor(vals, dtype=torch.float64).reshape(batch, steps + 1, 3)


def assert_same_poses(a, b, atol=1e-5):
    torch.testing.assert_close(a[..., :2], b[..., :2], atol=atol, rtol=0)
    assert wrap_angle(a[..., 2] - b[..., 2]).abs().max() < atol


@settings(max_examples=60, deadline=None)
@given(poses=pose_sequences(), frame=st.sampled_from(FRAMES))
def test_poses_actions_poses_is_identity(poses, frame):
    actions = poses_to_actions(poses, frame)
    assert actions.shape == (*poses.shape[:-2], poses.shape[-2] - 1, 4)
    assert_same_poses(actions_to_poses(actions, frame, start=poses[..., 0, :]), poses)


@settings(max_examples=60, deadline=None)
@given(poses=pose_sequences())
def test_transform_T_maps_start_frame_to_local_frame_and_back(poses):
    start = poses_to_actions(poses, "start")
    local = poses_to_actions(poses, "local")
    torch.testing.assert_close(start_to_local(start), local, atol=1e-9, rtol=0)
    torch.testing.assert_close(local_to_start(start_to_local(start)), start, atol=1e-9, rtol=0)


def test_roundtrip_in_float32_at_cast_scale():
    g = torch.Generator().manual_seed(0)
    steps = torch.cat(
        [
            torch.zeros(64, 1, 3),
            torch.randn(64, 8, 3, generator=g) * torch.tensor([0.25, 0.25, 0.3]),
        ],
        1,
    )
    poses = torch.cumsum(steps, dim=1)  # (64, 9, 3) smooth drives of ~0.25 m per step
    for frame in FRAMES:
        back = actions_to_poses(poses_to_actions(poses, frame), frame, start=poses[:, 0])
        assert_same_poses(back, poses)


def test_T_on_a_hand_computed_example():
    # Start frame chunk: step 0 moves 1 m forward and turns +90 deg; step 1 moves
    # along the start frame's +y (which is the robot's forward after the turn),
    # turning -45 deg; step 2 moves diagonally (+x, +y) in the start frame.
    s, c = math.sin, math.cos
    chunk = torch.tensor(
        [
            [1.0, 0.0, 1.0, 0.0],
            [0.0, 2.0, s(-math.pi / 4), c(-math.pi / 4)],
            [1.0, 1.0, 0.0, 1.0],
        ],
        dtype=torch.float64,
    )
    # Headings before each step: 0, 90, 45 degrees.
    # step 0: unchanged; step 1: rotate (0, 2) by -90 deg -> (2, 0);
    # step 2: rotate (1, 1) by -45 deg -> (sqrt 2, 0).
    expected = torch.tensor(
        [
            [1.0, 0.0, 1.0, 0.0],
            [2.0, 0.0, s(-math.pi / 4), c(-math.pi / 4)],
            [math.sqrt(2), 0.0, 0.0, 1.0],
        ],
        dtype=torch.float64,
    )
    torch.testing.assert_close(start_to_local(chunk), expected, atol=1e-12, rtol=0)


def test_local_actions_of_a_square_loop():
    # Drive a 1 m square counter-clockwise: every local action is "1 m forward, turn +90".
    poses = torch.tensor(
        [[0, 0, 0], [1, 0, math.pi / 2], [1, 1, math.pi], [0, 1, -math.pi / 2], [0, 0, 0]],
        dtype=torch.float64,
    )
    local = poses_to_actions(poses, "local")
    expected = torch.tensor([[1.0, 0.0, 1.0, 0.0]] * 4, dtype=torch.float64)
    torch.testing.assert_close(local, expected, atol=1e-12, rtol=0)


def test_start_frame_is_relative_to_the_first_pose():
    # The same motion seen from a rotated, translated first pose gives the same actions.
    poses = torch.tensor([[0, 0, 0], [1, 0, 0.3], [1.5, 0.4, 0.5]], dtype=torch.float64)
    theta = 1.1
    rot = torch.tensor(
        [[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]],
        dtype=torch.float64,
    )
    moved = poses.clone()
    moved[:, :2] = poses[:, :2] @ rot.T + torch.tensor([3.0, -2.0], dtype=torch.float64)
    moved[:, 2] = poses[:, 2] + theta
    for frame in FRAMES:
        torch.testing.assert_close(poses_to_actions(moved, frame), poses_to_actions(poses, frame))


def test_angles_across_pi():
    # Turning from +179 deg to -179 deg is a +2 deg turn, not -358.
    poses = torch.tensor(
        [[0, 0, math.radians(179)], [0, 0, math.radians(-179)]], dtype=torch.float64
    )
    a = poses_to_actions(poses, "local")
    assert math.degrees(math.atan2(a[0, 2], a[0, 3])) == pytest.approx(2.0)
    back = actions_to_poses(a, "local", start=poses[0])
    assert math.degrees(back[1, 2]) == pytest.approx(-179.0)


@pytest.mark.parametrize("shape", [(), (3,), (2, 3)])
def test_batched_over_any_leading_dims(shape):
    g = torch.Generator().manual_seed(1)
    poses = torch.randn(*shape, 6, 3, generator=g, dtype=torch.float64)
    for frame in FRAMES:
        a = poses_to_actions(poses, frame)
        assert a.shape == (*shape, 5, 4)
        flat = poses_to_actions(poses.reshape(-1, 6, 3), frame).reshape(a.shape)
        torch.testing.assert_close(a, flat)
        assert actions_to_poses(a, frame).shape == (*shape, 6, 3)


def test_default_start_is_origin():
    a = torch.tensor([[0.5, 0.0, 0.0, 1.0]])
    assert actions_to_poses(a, "local")[0].tolist() == [0.0, 0.0, 0.0]


def test_wrap_angle_range():
    x = torch.linspace(-20, 20, 1001, dtype=torch.float64)
    w = wrap_angle(x)
    assert (w >= -math.pi).all() and (w < math.pi).all()
    torch.testing.assert_close(torch.sin(w), torch.sin(x))
    torch.testing.assert_close(torch.cos(w), torch.cos(x))


@pytest.mark.parametrize(
    "fn, bad, match",
    [
        (
            lambda x: poses_to_actions(x, "local"),
            torch.tensor([[0.0, 0.0, float("nan")], [1.0, 0, 0]]),
            "NaN",
        ),
        (lambda x: poses_to_actions(x, "local"), torch.zeros(4, 2), "last dimension 3"),
        (lambda x: poses_to_actions(x, "local"), torch.zeros(1, 3), "at least 2 poses"),
        (
            lambda x: actions_to_poses(x, "local"),
            torch.tensor([[0.0, 0.0, 0.0, float("inf")]]),
            "NaN",
        ),
        (lambda x: actions_to_poses(x, "local"), torch.zeros(3, 3), "last dimension 4"),
        (lambda x: start_to_local(x), torch.tensor([[0.1, 0.0, 0.0, 3.0]]), "unit circle"),
        (lambda x: local_to_start(x), torch.tensor([[0.1, 0.0, 0.0, 0.0]]), "unit circle"),
        (lambda x: poses_to_actions(x, "world"), torch.zeros(2, 3), "frame"),
    ],
)
def test_bad_input_raises_a_clear_error(fn, bad, match):
    with pytest.raises(ValueError, match=match):
        fn(bad)


def test_circle_check_can_be_disabled():
    a = torch.tensor([[0.1, 0.0, 0.0, 3.0]])
    assert torch.isfinite(start_to_local(a, circle_tol=None)).all()
