import dataclasses

import numpy as np
import pytest

from pijepa_trl.navworld import Landmark, Renderer, RendererConfig, make_world


@pytest.fixture(scope="module")
def world():
    return make_world(1)


def _free_pose(world, yaw=0.3):
    r, c = world.free_cells()[len(world.free_cells()) // 2]
    return np.array([c + 0.5, r + 0.5, yaw])


@pytest.mark.parametrize("lead", [(), (1,), (5,), (2, 3)])
def test_shapes_and_dtype(world, lead):
    r = Renderer(config=RendererConfig(resolution=32))
    poses = np.broadcast_to(_free_pose(world), (*lead, 3))
    out = r.render(world, poses)
    assert out.shape == (*lead, 32, 32, 3) and out.dtype == np.uint8


@pytest.mark.parametrize("res", [64, 128])
def test_resolutions_and_determinism(world, res):
    r = Renderer(config=RendererConfig(resolution=res))
    p = np.stack([_free_pose(world, y) for y in (0.0, 1.0, 2.0)])
    a, b = r.render(world, p), r.render(world, p)
    assert a.shape == (3, res, res, 3)
    assert np.array_equal(a, b)
    assert a.std() > 10  # textured, not a flat colour
    assert not np.array_equal(a[0], a[1])  # heading changes the view


def test_batch_equals_single(world):
    r = Renderer(config=RendererConfig(resolution=32))
    p = np.stack([_free_pose(world, y) for y in np.linspace(-3, 3, 7)])
    batch = r.render(world, p)
    single = np.stack([r.render(world, q) for q in p])
    assert np.array_equal(batch, single)


def test_landmark_is_drawn_in_its_colour(world):
    pose = np.array([0.0, 0.0, 0.0])
    # a world with one red pillar 1.5 m in front of a pose in free space
    start = _free_pose(world, 0.0)
    for yaw in np.linspace(-np.pi, np.pi, 16, endpoint=False):
        if world.ray_distance(start[None, :2], yaw)[0] > 2.5:
            pose = np.array([start[0], start[1], yaw])
            break
    lm = Landmark(
        x=pose[0] + 1.5 * np.cos(yaw), y=pose[1] + 1.5 * np.sin(yaw), shape="pillar", colour="red"
    )
    with_lm = dataclasses.replace(world, landmarks=(lm,))
    without = dataclasses.replace(world, landmarks=())
    r = Renderer(config=RendererConfig(resolution=64))
    a, b = r.render(with_lm, pose), r.render(without, pose)
    centre = a[20:44, 30:34].astype(int)
    assert (a != b).any()
    assert (centre[..., 0] > centre[..., 1] + 60).mean() > 0.9  # red


def test_fov_changes_view_and_bad_config(world):
    p = _free_pose(world)
    a = Renderer(config=RendererConfig(resolution=32, fov_deg=60)).render(world, p)
    b = Renderer(config=RendererConfig(resolution=32, fov_deg=110)).render(world, p)
    assert not np.array_equal(a, b)
    with pytest.raises(ValueError, match="resolution"):
        RendererConfig(resolution=65)
    with pytest.raises(ValueError, match="fov_deg"):
        RendererConfig(fov_deg=200)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        Renderer().render(world, np.zeros((2, 2)))


def test_supersample_is_the_box_filtered_finer_render(world):
    p = np.stack([_free_pose(world, y) for y in (0.0, 1.3)])
    coarse = Renderer(config=RendererConfig(resolution=32, supersample=2)).render(world, p)
    fine = Renderer(config=RendererConfig(resolution=64)).render(world, p).astype(np.float64)
    box = np.floor(fine.reshape(2, 32, 2, 32, 2, 3).mean(axis=(2, 4)) + 0.5)
    assert coarse.shape == (2, 32, 32, 3) and coarse.dtype == np.uint8
    # the finer render's pixels are rounded to uint8 before the mean, the supersampled rays are not
    assert np.abs(coarse - box).max() <= 1


def test_supersampling_makes_small_moves_change_the_image_smoothly(world):
    """With one ray per pixel a 5 mm step flips whole texels; averaging rays over the pixel
    makes the change proportional to the covered area, so it shrinks."""
    rng = np.random.default_rng(0)
    cells = world.free_cells()
    base = []
    for i in rng.choice(len(cells), 12, replace=False):
        r, c = cells[i]
        base.append([c + 0.5, r + 0.5, rng.uniform(-np.pi, np.pi)])
    base = np.asarray(base)
    moved = base.copy()
    moved[:, :2] += 0.005 * np.stack((np.cos(base[:, 2]), np.sin(base[:, 2])), 1)

    def change(supersample):
        r = Renderer(config=RendererConfig(resolution=64, supersample=supersample))
        a, b = r.render(world, base).astype(float), r.render(world, moved).astype(float)
        return np.mean((a - b) ** 2)

    assert change(2) < 0.6 * change(1)


def test_supersample_validation_and_recorded_camera():
    from pijepa_trl.navworld.renderer import renderer_of

    for bad in (0, 5, 1.5):
        with pytest.raises(ValueError, match="supersample"):
            RendererConfig(supersample=bad)
    meta = {"resolution": 32, "fov_deg": 90.0}
    assert renderer_of(meta).config.supersample == 1  # stores written before the option
    assert renderer_of({**meta, "supersample": 2}).config.supersample == 2
