"""Scene sampling and meshes: exact fit to the labelled boxes, no overlaps, layout, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from apro3d.box_ops import iou_bev
from apro3d.datasets3d.synthetic.meshes import MESH_KINDS, build_mesh
from apro3d.datasets3d.synthetic.scene import SceneConfig, sample_scene


@settings(max_examples=40, deadline=None)
@given(kind=st.sampled_from(sorted(MESH_KINDS)),
       size=st.tuples(st.floats(0.2, 8.0), st.floats(0.2, 3.0), st.floats(0.3, 6.0)),
       seed=st.integers(0, 2**31 - 1))
def test_mesh_bounds_are_exactly_the_box(kind, size, seed):
    m = build_mesh(kind, size, np.random.default_rng(seed))
    dx, dy, dz = size
    np.testing.assert_allclose(m.bounds, [[-dx / 2, -dy / 2, 0.0], [dx / 2, dy / 2, dz]], atol=1e-9)
    assert len(m.faces) > 0


def test_build_mesh_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="kind"):
        build_mesh("tank", (1, 1, 1), rng)
    with pytest.raises(ValueError, match="size"):
        build_mesh("car", (4, -1, 1), rng)


@pytest.fixture(scope="module")
def scenes():
    return [sample_scene(np.random.default_rng(s)) for s in range(12)]


def test_objects_never_overlap(scenes):
    for scene in scenes:
        boxes = np.array([o.box for o in scene.objects])
        iou = iou_bev(boxes, boxes)
        np.fill_diagonal(iou, 0.0)
        assert iou.max() == 0.0
        # nothing stands on the ego vehicle
        assert np.all(np.hypot(boxes[:, 0], boxes[:, 1]) > 1.0)


def test_objects_rest_on_the_ground(scenes):
    for scene in scenes:
        for o in scene.objects:
            x, y, z, dx, dy, dz, h = o.box
            c, s = np.cos(h), np.sin(h)
            corners = np.array([[dx, dy], [dx, -dy], [-dx, -dy], [-dx, dy]]) / 2 @ np.array([[c, s], [-s, c]])
            ground = scene.ground_height(x + corners[:, 0], y + corners[:, 1])
            assert z - dz / 2 == pytest.approx(ground.max(), abs=1e-9)


def test_layout_matches_the_detector_range(scenes):
    cfg = SceneConfig()
    x0, y0, x1, y1 = cfg.focus_region
    users = [o for s in scenes for o in s.objects if o.kind in ("car", "pedestrian", "cyclist")]
    inside = [x0 <= o.box[0] <= x1 and y0 <= o.box[1] <= y1 for o in users]
    assert np.mean(inside) > 0.7
    cars = [sum(o.kind == "car" for o in s.objects) for s in scenes]
    assert min(cars) >= 3 and max(cars) <= cfg.cars[1]
    kinds = {o.kind for s in scenes for o in s.objects}
    assert {"car", "pedestrian", "wall", "pole"} <= kinds
    sizes = np.array([o.box[3:6] for o in users if o.kind == "car"])
    assert 3.5 < sizes[:, 0].mean() < 4.3 and 1.4 < sizes[:, 2].mean() < 1.7


def test_same_generator_same_scene():
    a = sample_scene(np.random.default_rng(7))
    b = sample_scene(np.random.default_rng(7))
    c = sample_scene(np.random.default_rng(8))
    assert [o.kind for o in a.objects] == [o.kind for o in b.objects]
    np.testing.assert_array_equal(np.array([o.box for o in a.objects]), np.array([o.box for o in b.objects]))
    np.testing.assert_array_equal(a.triangles().v0, b.triangles().v0)
    assert len(a.objects) != len(c.objects) or not np.array_equal(
        np.array([o.box for o in a.objects]), np.array([o.box for o in c.objects]))


@pytest.mark.parametrize("kwargs, match", [
    ({"cars": (5, 2)}, "cars"),
    ({"focus_region": (10.0, 0.0, 0.0, 5.0)}, "focus_region"),
    ({"outside_fraction": 1.5}, "outside_fraction"),
    ({"max_slope": 0.5}, "max_slope"),
])
def test_scene_config_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SceneConfig(**kwargs)
