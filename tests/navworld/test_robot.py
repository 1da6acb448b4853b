import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pijepa_trl.navworld import ROBOT_RADIUS, make_world, move, unicycle_step

WORLD = make_world(6)


def _crosses_wall(world, p0, p1) -> bool:
    pts = p0[:2] + np.linspace(0, 1, 200)[:, None] * (p1[:2] - p0[:2])
    return bool((world.grid[pts[:, 1].astype(int), pts[:, 0].astype(int)] != 0).any())


@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, 10_000),
    st.lists(
        st.tuples(st.floats(-1.5, 1.5), st.floats(-1.0, 1.0), st.floats(-3, 3)),
        min_size=1,
        max_size=12,
    ),
)
def test_moves_never_pass_through_walls(seed, actions):
    rng = np.random.default_rng(seed)
    cells = WORLD.free_cells()
    r, c = cells[rng.integers(len(cells))]
    pose = np.array([c + 0.5, r + 0.5, rng.uniform(-3, 3)])
    if not WORLD.is_free(pose[None, :2])[0]:
        return
    for a in actions:
        nxt, hit = move(WORLD, pose, a)
        assert WORLD.is_free_exact(nxt[None, :2], ROBOT_RADIUS)[0]
        if not hit:  # a straight move: its whole chord is clear of walls
            assert not _crosses_wall(WORLD, pose, nxt)
        # never more than the commanded displacement
        assert math.hypot(*(nxt[:2] - pose[:2])) <= math.hypot(a[0], a[1]) + 1e-9
        pose = nxt


def test_unicycle_turns_and_collision_flag():
    p = unicycle_step(np.zeros(3), 0.25, math.pi / 8)
    assert p[2] > 0 and p[1] > 0 and abs(math.hypot(p[0], p[1]) - 0.25) < 1e-9
    start = np.array([1.5, 1.5, math.pi])  # facing the west border wall
    end, hit = move(WORLD, start, (3.0, 0.0, 0.0))
    assert hit and end[0] > ROBOT_RADIUS
    end2, hit2 = move(WORLD, start, (0.0, 0.0, 0.5))
    assert not hit2 and np.allclose(end2[:2], start[:2])
