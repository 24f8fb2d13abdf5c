"""Augmentation: global transforms keep points and boxes consistent; GT sampling pastes honestly."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from apro3d.box_ops import iou_bev, points_in_boxes, points_in_boxes_mask
from apro3d.box_ops.testing import DEGENERATE_CASES, reference_face_distance, reference_points_in_boxes_mask, scenes
from apro3d.box_ops.testing import boxes as box_strategy
from apro3d.datasets3d.augment import (
    Compose,
    GTDatabase,
    GTSampler,
    RandomFlipX,
    RandomRotation,
    RandomScaling,
    build_gt_database,
)
from apro3d.datasets3d.frame import Frame
from apro3d.datasets3d.kitti import KittiDataset

CLASSES = ("Car", "Pedestrian", "Cyclist")


# float32 frames far from the origin would round points across faces by more than the margin below
NEAR_CASES = [c for c in DEGENERATE_CASES if c not in ("outlier", "huge_offset")]


@st.composite
def frames(draw):
    boxes = box_strategy(count=(0, 6), size=(0.5, 5.0), centre=(-40.0, 40.0), z=(-2.0, 1.0),
                         heading=(-np.pi, np.pi), degenerate=NEAR_CASES)
    # points around and inside the boxes (on their faces too), plus background; intensity in [0, 1]
    points, boxes = draw(scenes(boxes=boxes, points=(50, 300), features=1, dtype=np.float32))
    m = len(boxes)
    names = np.array([CLASSES[i % 3] for i in range(m)])
    return Frame("f", points, boxes, names, annotations={"label": np.arange(m) % 3,
                                                         "bbox": np.zeros((m, 4), np.float32)})


def _assert_membership_kept(before: Frame, after: Frame):
    inside0, margin0 = (reference_points_in_boxes_mask(before.points, before.boxes),
                        reference_face_distance(before.points, before.boxes))
    inside1, margin1 = (reference_points_in_boxes_mask(after.points, after.boxes),
                        reference_face_distance(after.points, after.boxes))
    clear = (margin0 > 1e-3) & (margin1 > 1e-3)  # float32 rounding may move points on a face
    np.testing.assert_array_equal(inside0[clear], inside1[clear])
    assert inside0.any() or before.num_boxes == 0


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frame=frames(), angle=st.floats(-np.pi / 4, np.pi / 4), factor=st.floats(0.95, 1.05))
def test_global_transforms_keep_points_in_their_boxes(frame, angle, factor):
    for after in (RandomFlipX().apply(frame), RandomRotation().apply(frame, angle),
                  RandomScaling().apply(frame, factor)):
        _assert_membership_kept(frame, after)
        assert after.points.dtype == np.float32 and after.boxes.dtype == np.float32
        assert np.all(np.abs(after.boxes[:, 6]) <= np.pi + 1e-6)
        assert "bbox" not in after.annotations and after.annotations["label"].tolist() == \
            frame.annotations["label"].tolist()
        np.testing.assert_array_equal(after.points[:, 3], frame.points[:, 3])  # intensity untouched


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frame=frames(), seed=st.integers(0, 2**32 - 1))
def test_composed_random_pipeline_keeps_membership(frame, seed):
    pipeline = Compose([RandomFlipX(0.5), RandomRotation(), RandomScaling()])
    after = pipeline(frame, np.random.default_rng(seed))
    _assert_membership_kept(frame, after)
    again = pipeline(frame, np.random.default_rng(seed))
    np.testing.assert_array_equal(after.points, again.points)


def test_transforms_by_hand():
    f = Frame("f", np.array([[1.0, 2.0, 0.5, 0.3]], np.float32),
              np.array([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.5, 1.0, -2.0]], np.float32), np.array(["Car"]),
              annotations={"label": np.array([0])})
    flipped = RandomFlipX().apply(f)
    np.testing.assert_allclose(flipped.points[0], [1.0, -2.0, 0.5, 0.3])
    np.testing.assert_allclose(flipped.boxes[0], [1.0, -2.0, 0.0, 4.0, 2.0, 1.5, -0.5, 1.0, 2.0])
    rotated = RandomRotation().apply(f, np.pi / 2)
    np.testing.assert_allclose(rotated.points[0], [-2.0, 1.0, 0.5, 0.3], atol=1e-6)
    np.testing.assert_allclose(rotated.boxes[0], [-2.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.5 + np.pi / 2, 2.0, 1.0],
                               atol=1e-6)
    scaled = RandomScaling().apply(f, 1.04)
    np.testing.assert_allclose(scaled.boxes[0, :6], np.array([1.0, 2.0, 0.0, 4.0, 2.0, 1.5]) * 1.04,
                               rtol=1e-6)
    assert scaled.boxes[0, 6] == pytest.approx(0.5)
    assert scaled.meta["augmentations"] == ("scale(1.040000)",)
    # p = 0 never flips, p = 1 always does
    assert RandomFlipX(0.0)(f, np.random.default_rng(0)) is f
    assert RandomFlipX(1.0)(f, np.random.default_rng(0)).points[0, 1] == -2.0


@pytest.mark.parametrize("make, match", [
    (lambda: RandomFlipX(1.5), "p"),
    (lambda: RandomRotation((1.0, -1.0)), "limits"),
    (lambda: RandomScaling((0.0, 1.0)), "limits"),
    (lambda: Compose([1]), "transforms"),
])
def test_transform_argument_errors(make, match):
    with pytest.raises(ValueError, match=match):
        make()


# ---------------------------------------------------------------------------------- GT database
@pytest.fixture(scope="module")
def kitti(kitti_samples):
    return KittiDataset(kitti_samples, split="sample", classes=CLASSES, velodyne="velodyne_reduced")


@pytest.fixture(scope="module")
def database(kitti):
    return build_gt_database(kitti)


def test_database_holds_each_object_with_its_points(database, kitti):
    # tests/data/README.md lists per-box counts; Car/Pedestrian/Cyclist objects of 000008: six cars
    # (on its velodyne_reduced, which cuts the first and third where they leave the image)
    rows = np.nonzero(database.frame_ids == "000008")[0]
    assert database.num_points[rows].tolist() == [1325, 1900, 881, 659, 55, 162]
    assert set(database.names) == set(CLASSES)
    expected = sum(int(np.isin(kitti.read_frame(i).names, CLASSES).sum()) for i in kitti.frame_ids)
    assert len(database) == expected
    k = int(rows[0])
    pts = database.object_points(k)
    inside = np.asarray(points_in_boxes_mask(pts, database.boxes[k:k + 1]))
    assert inside.all()


def test_database_save_load_round_trip(database, tmp_path):
    path = tmp_path / "db.npz"
    database.save(path)
    again = GTDatabase.load(path)
    for name in ("names", "boxes", "difficulty", "frame_ids", "points", "offsets"):
        np.testing.assert_array_equal(getattr(again, name), getattr(database, name))
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(ValueError, match="bad.npz"):
        GTDatabase.load(tmp_path / "bad.npz")


def test_gt_sampling_properties(database, kitti):
    counts = {"Car": 15, "Pedestrian": 10, "Cyclist": 10}
    sampler = GTSampler(database, CLASSES, counts, min_points={"Car": 20, "Pedestrian": 10, "Cyclist": 10})
    for i in range(0, len(kitti), 3):
        frame = kitti[i]
        out = sampler(frame, np.random.default_rng(i))
        new = out.annotations["gt_sampled"]
        n0 = frame.num_boxes
        assert not new[:n0].any() and new[n0:].all()
        np.testing.assert_array_equal(out.boxes[:n0], frame.boxes)
        # no two boxes overlap in BEV once sampled ones are added (originals may overlap each other)
        iou = np.asarray(iou_bev(out.boxes, out.boxes))
        assert np.all(iou[n0:, :][:, np.r_[0:n0]] == 0)
        sub = iou[n0:, n0:]
        np.fill_diagonal(sub, 0)
        assert np.all(sub == 0)
        # at most the wanted count per class, never fewer objects than before
        for name, want in counts.items():
            assert np.sum(out.names == name) <= max(want, int(np.sum(frame.names == name)))
        assert out.annotations["label"].tolist() == [CLASSES.index(n) for n in out.names]
        # each sampled box holds exactly the database points of its object (scene points removed)
        sampled_boxes = out.boxes[n0:]
        owner = np.asarray(points_in_boxes(out.points, sampled_boxes))
        counts_in = np.bincount(owner[owner >= 0], minlength=len(sampled_boxes))
        db_counts = [int(database.num_points[np.nonzero((database.boxes == b).all(axis=1))[0][0]])
                     for b in sampled_boxes]
        assert counts_in.tolist() == db_counts
        assert min(db_counts, default=20) >= 10
        # every scene point outside the sampled boxes survives
        outside = np.asarray(points_in_boxes(frame.points, sampled_boxes)) < 0 if len(sampled_boxes) else \
            np.ones(len(frame.points), bool)
        assert len(out.points) == int(outside.sum()) + sum(db_counts)
    assert out.num_boxes > frame.num_boxes


def test_gt_sampling_is_reproducible_and_validates(database, kitti):
    sampler = GTSampler(database, CLASSES, {"Car": 10}, min_points=5)
    a = sampler(kitti[0], np.random.default_rng(5))
    b = sampler(kitti[0], np.random.default_rng(5))
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    with pytest.raises(ValueError, match="sample_counts"):
        GTSampler(database, CLASSES, {"Tram": 3})
    with pytest.raises(ValueError, match="min_points"):
        GTSampler(database, CLASSES, {"Car": 3}, min_points={"Cyclist": 3})
    with pytest.raises(ValueError, match="label"):
        sampler(kitti.read_frame("000000"), np.random.default_rng(0))


def _grid_database(n: int, difficulty) -> GTDatabase:
    """n 2 m cars on a 10 m grid (no two overlap), 10 points each, with the given difficulties."""
    xy = np.array([(10.0 * (i % 8) + 5.0, 10.0 * (i // 8) - 30.0) for i in range(n)])
    boxes = np.c_[xy, np.full(n, -1.0), np.full((n, 3), 2.0), np.zeros(n)].astype(np.float32)
    rng = np.random.default_rng(0)
    pts = np.concatenate([np.c_[b[:3] + rng.uniform(-0.9, 0.9, (10, 3)), np.ones((10, 1))] for b in boxes])
    return GTDatabase(names=np.array(["Car"] * n), boxes=boxes, difficulty=np.asarray(difficulty, np.int8),
                      frame_ids=np.array([f"{i:06d}" for i in range(n)]), points=pts.astype(np.float32),
                      offsets=np.arange(n + 1, dtype=np.int64) * 10)


def _scene_with_cars(k: int) -> Frame:
    """k cars far from every database box (y 60 m and beyond), and a few background points."""
    boxes = np.array([[5.0 + 10 * i, 60.0, -1.0, 2.0, 2.0, 2.0, 0.0] for i in range(k)], np.float32).reshape(k, 7)
    points = np.c_[np.random.default_rng(1).uniform(-5, 0, (50, 3)), np.ones(50)].astype(np.float32)
    return Frame("s", points, boxes, np.array(["Car"] * k), np.zeros(k, np.int8),
                 annotations={"label": np.zeros(k, np.int64)})


def test_gt_sampling_tops_up_or_samples_on_top():
    """limit_whole_scene (kitti_dataset.yaml) tops a 3-car frame up to 5 cars; without it
    (swh_kitti.yaml) 5 cars are pasted on top of the 3. No drawn box can collide here, so the
    counts are exact."""
    database = _grid_database(40, np.zeros(40))
    frame = _scene_with_cars(3)
    top_up = GTSampler(database, CLASSES, {"Car": 5}, min_points=5, limit_whole_scene=True)
    on_top = GTSampler(database, CLASSES, {"Car": 5}, min_points=5, limit_whole_scene=False)
    for seed in range(5):
        assert int(top_up(frame, np.random.default_rng(seed)).annotations["gt_sampled"].sum()) == 2
        assert int(on_top(frame, np.random.default_rng(seed)).annotations["gt_sampled"].sum()) == 5
    # a frame already holding more than the count: topping up adds none, on top still adds 5
    crowded = _scene_with_cars(7)
    assert top_up(crowded, np.random.default_rng(0)).num_boxes == 7
    assert on_top(crowded, np.random.default_rng(0)).num_boxes == 12


def test_gt_sampling_drops_the_listed_difficulties():
    """filter_by_difficulty [-1]: objects without a KITTI difficulty level never enter the pool."""
    difficulty = np.array([-1, 0, 1, 2] * 10)
    database = _grid_database(40, difficulty)
    sampler = GTSampler(database, CLASSES, {"Car": 30}, min_points=5, drop_difficulties=[-1])
    assert sampler.pools["Car"].tolist() == np.nonzero(difficulty != -1)[0].tolist()
    out = sampler(_scene_with_cars(0), np.random.default_rng(0))
    assert out.num_boxes == 30 and set(out.difficulty.tolist()) <= {0, 1, 2}
    keep_all = GTSampler(database, CLASSES, {"Car": 30}, min_points=5)
    assert keep_all.pools["Car"].size == 40
    with pytest.raises(ValueError, match="drop_difficulties"):
        GTSampler(database, CLASSES, {"Car": 3}, drop_difficulties=["hard"])
    with pytest.raises(ValueError, match="limit_whole_scene"):
        GTSampler(database, CLASSES, {"Car": 3}, limit_whole_scene="yes")
