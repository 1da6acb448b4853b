import numpy as np
import pytest

from pijepa_trl.navworld import COLOURS, SHAPES, Landmark, WorldConfig, make_world
from pijepa_trl.navworld.raycast import cast_rays


@pytest.mark.parametrize("seed", [0, 1, 5, 12])
def test_same_seed_same_world(seed):
    a, b = make_world(seed), make_world(seed)
    assert a == b
    assert a != make_world(seed + 2)


@pytest.mark.parametrize("seed", range(8))
def test_world_is_walled_with_unique_landmarks(seed):
    w = make_world(seed)
    g = w.grid
    assert g[0].all() and g[-1].all() and g[:, 0].all() and g[:, -1].all()
    names = [lm.name for lm in w.landmarks]
    assert len(names) == len(set(names)) >= 6
    # at least 6 distinct shapes over few worlds, and every landmark in free space
    for lm in w.landmarks:
        assert g[int(lm.y), int(lm.x)] == 0
    assert w.kind in ("rooms", "yard")


def test_catalogue_has_six_kinds_each():
    assert len(SHAPES) >= 6 and len(COLOURS) >= 6
    shapes = {lm.shape for s in range(6) for lm in make_world(s).landmarks}
    assert len(shapes) >= 6


def test_bad_config_and_landmark_errors():
    with pytest.raises(ValueError, match="size"):
        WorldConfig(size=(3, 4))
    with pytest.raises(ValueError, match="shape"):
        Landmark(x=0, y=0, shape="dragon", colour="red")
    with pytest.raises(ValueError, match="seed"):
        make_world(-1)


def test_fast_free_check_is_conservative():
    w = make_world(4)
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, min(w.shape), size=(3000, 2))
    fast, exact = w.is_free(pts, 0.2), w.is_free_exact(pts, 0.2)
    assert not (fast & ~exact).any()  # fast True implies exact True
    assert fast.mean() > 0.8 * exact.mean()


def test_rays_scalar_and_vector_paths_agree():
    w = make_world(3)
    rng = np.random.default_rng(1)
    free = w.free_cells()
    o = free[rng.integers(len(free), size=40)][:, ::-1] + 0.5
    d = rng.normal(size=(40, 2))
    many = cast_rays(w.grid, o.astype(float), d)
    few = [cast_rays(w.grid, o[i : i + 1].astype(float), d[i : i + 1]) for i in range(40)]
    np.testing.assert_allclose(many.distance, [f.distance[0] for f in few])
    assert (many.cell == np.concatenate([f.cell for f in few])).all()
