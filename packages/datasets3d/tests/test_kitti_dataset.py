"""KittiDataset on the real KITTI frames of tests/data: counts, boxes with points, the official FOV crop, errors."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest

from apro3d.box_ops import points_in_boxes_mask
from apro3d.datasets3d.kitti import Calibration, KittiDataset
from apro3d.datasets3d.kitti.dataset import kitti_difficulty, read_png_shape, read_road_plane, read_velodyne

ALL = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc")

# From tests/data/README.md: points inside each labelled 3D box, counted on the frame's
# velodyne_reduced (ImageSets/sample.txt) and, for ImageSets/full_scan.txt, on the full scan.
POINTS_IN_BOXES = {
    "000000": [377], "000001": [71, 9, 18], "000002": [1349, 67], "000003": [674], "000004": [78, 26],
    "000005": [70], "000006": [9, 64, 321, 26], "000007": [182, 20, 5, 25],
    "000008": [1325, 1900, 881, 659, 55, 162], "000009": [215, 4, 1],
    "000010": [304, 1013, 23, 340, 48, 242, 50, 33, 20],
    "000134": [570, 160, 81, 92, 36, 31, 40, 48, 46, 155, 54, 91, 64, 11, 3],
    "007347": [84, 27, 20, 4, 12],
}
POINTS_IN_BOXES_FULL_SCAN = {"000006": [9, 64, 321, 26], "000008": [6035, 1900, 1041, 659, 55, 162]}
FOV_POINTS = {"000006": 19473, "000008": 17238}


@pytest.fixture(scope="module")
def sample(kitti_samples):
    return KittiDataset(kitti_samples, split="sample", classes=ALL, velodyne="velodyne_reduced")


@pytest.fixture(scope="module")
def full_scan(kitti_samples):
    return KittiDataset(kitti_samples, split="full_scan", classes=ALL)


def test_split_and_counts(sample, full_scan, kitti_samples, tmp_path):
    assert len(sample) == 13
    assert sample.frame_ids == sorted(POINTS_IN_BOXES)
    assert full_scan.frame_ids == sorted(POINTS_IN_BOXES_FULL_SCAN)
    assert len(KittiDataset(kitti_samples, split="labelled.txt")) == 19
    # the "test" split reads testing/ and has no labels
    (tmp_path / "ImageSets").mkdir()
    (tmp_path / "ImageSets" / "test.txt").write_text("000003\n")
    for sub in ("velodyne", "calib"):
        (tmp_path / "testing" / sub).mkdir(parents=True)
    shutil.copy(kitti_samples / "training/velodyne_reduced/000003.bin", tmp_path / "testing/velodyne")
    shutil.copy(kitti_samples / "training/calib/000003.txt", tmp_path / "testing/calib")
    test = KittiDataset(tmp_path, split="test", image_shapes={"000003": (375, 1242)})
    assert test.folder.name == "testing" and len(test) == 1
    f = test.read_frame("000003")
    assert f.num_boxes == 0 and len(f.points) == 18911


def test_every_labelled_box_holds_exactly_the_published_points(sample, full_scan):
    for ds, facts in ((sample, POINTS_IN_BOXES), (full_scan, POINTS_IN_BOXES_FULL_SCAN)):
        for frame_id, counts in facts.items():
            f = ds.read_frame(frame_id)
            assert f.points.dtype == np.float32 and f.points.shape[1] == 4
            assert f.boxes.shape == (len(counts), 7)
            inside = np.asarray(points_in_boxes_mask(f.points, f.boxes)).sum(axis=0)
            assert inside.tolist() == counts, frame_id


def test_fov_crop_keeps_exactly_the_official_reduced_points(sample, full_scan, kitti_samples):
    for i, frame_id in enumerate(full_scan.frame_ids):
        cropped = full_scan[i].points
        assert len(full_scan.read_frame(frame_id).points) > 5 * len(cropped)  # a 360-degree scan
        assert len(cropped) == FOV_POINTS[frame_id]
        np.testing.assert_array_equal(cropped, read_velodyne(kitti_samples / "training/velodyne_reduced"
                                                             / f"{frame_id}.bin"))
    for i, frame_id in enumerate(sample.frame_ids):  # a crop already cropped stays as it is
        np.testing.assert_array_equal(sample[i].points, sample.read_frame(frame_id).points)


def test_frame_contents_of_000010(sample, kitti_samples):
    f = sample.read_frame("000010")
    assert list(f.names) == ["Car", "Car", "Pedestrian", "Car", "Car", "Car", "Car", "Car", "Car"]
    assert f.meta["dontcare_bbox"].shape == (4, 4)
    assert f.image_shape == (375, 1242)
    assert isinstance(f.calib, Calibration)
    # first line: "Car 0.80 0 -2.09 1013.39 182.46 1241.00 374.00 1.57 1.65 3.35 4.43 1.65 5.20 -1.42"
    np.testing.assert_allclose(f.annotations["bbox"][0], [1013.39, 182.46, 1241.00, 374.00], rtol=1e-6)
    assert f.annotations["truncated"][0] == pytest.approx(0.8) and f.annotations["occluded"][0] == 0
    np.testing.assert_allclose(f.boxes[0, 3:6], [3.35, 1.65, 1.57], rtol=1e-6)  # dx=l, dy=w, dz=h
    assert f.boxes[0, 6] == pytest.approx(1.42 - np.pi / 2, abs=1e-6)
    # camera (x right, z forward) 4.43 m right, 5.20 m ahead → LiDAR x ≈ 5.5 ahead, y ≈ -4.4 (right)
    assert 5.0 < f.boxes[0, 0] < 6.0 and -4.8 < f.boxes[0, 1] < -4.0
    # difficulty by hand: truncation 0.80 is beyond hard; line 2 (h 108.97 px, occ 0, trunc 0) easy;
    # the pedestrian (h 61.6 px, occ 2) hard
    assert f.difficulty.tolist()[:3] == [-1, 0, 2]


@pytest.mark.parametrize("h, occ, trunc, level", [
    (40.0, 0, 0.15, 0), (39.99, 0, 0.0, 1), (25.0, 1, 0.3, 1), (25.0, 2, 0.3, 2), (24.99, 0, 0.0, -1),
    (100.0, 0, 0.31, 2), (100.0, 2, 0.5, 2), (100.0, 3, 0.0, -1), (100.0, 0, 0.51, -1),
])
def test_difficulty_thresholds(h, occ, trunc, level):
    bbox = np.array([[0.0, 10.0, 5.0, 10.0 + h]])
    assert kitti_difficulty(bbox, np.array([occ]), np.array([trunc])).tolist() == [level]


def test_training_view_filters_classes_and_labels(kitti_samples):
    ds = KittiDataset(kitti_samples, split="sample", classes=("Car", "Cyclist"), velodyne="velodyne_reduced")
    f = ds[ds.frame_ids.index("000001")]  # Truck, Car, Cyclist
    assert list(f.names) == ["Car", "Cyclist"]
    assert f.annotations["label"].tolist() == [0, 1]
    assert ds[-1].frame_id == ds.frame_ids[-1]
    with pytest.raises(IndexError, match="index"):
        ds[len(ds)]


def test_point_cloud_range_crop(kitti_samples):
    pcr = (0.0, -10.0, -3.0, 30.0, 10.0, 1.0)
    ds = KittiDataset(kitti_samples, split="full_scan", point_cloud_range=pcr, fov_only=False)
    full = KittiDataset(kitti_samples, split="full_scan", fov_only=False)
    f, g = ds[1], full[1]
    assert g.frame_id == "000008" and np.any(g.points[:, 0] < 0)  # the whole scan, behind the car too
    p = g.points
    keep = ((p[:, 0] >= 0) & (p[:, 0] < 30) & (p[:, 1] >= -10) & (p[:, 1] < 10)
            & (p[:, 2] >= -3) & (p[:, 2] < 1))
    np.testing.assert_array_equal(f.points, p[keep])
    c = g.boxes[:, :2]
    assert f.num_boxes == int(np.sum((c[:, 0] >= 0) & (c[:, 0] < 30) & (np.abs(c[:, 1]) < 10)))
    with pytest.raises(ValueError, match="point_cloud_range"):
        KittiDataset(kitti_samples, split="sample", point_cloud_range=(0, 0, 0, -1, 1, 1))


def test_reduced_only_frames_via_velodyne_reduced(kitti_samples):
    ds = KittiDataset(kitti_samples, split="sample", velodyne="velodyne_reduced", classes=ALL)
    f = ds.read_frame("000134")
    counts = np.asarray(points_in_boxes_mask(f.points, f.boxes)).sum(axis=0)
    assert counts.tolist() == [570, 160, 81, 92, 36, 31, 40, 48, 46, 155, 54, 91, 64, 11, 3]
    with pytest.raises(FileNotFoundError, match="velodyne/000134.bin"):
        KittiDataset(kitti_samples, split="sample").read_frame("000134")


def _copy_frame(kitti_samples, tmp_path, frame_id="000003"):
    """A one-frame KITTI root; the frame's FOV crop stands in as its velodyne scan."""
    root = tmp_path / "kitti"
    for sub in ("velodyne", "label_2", "calib"):
        (root / "training" / sub).mkdir(parents=True)
    shutil.copy(kitti_samples / "training/velodyne_reduced" / f"{frame_id}.bin", root / "training/velodyne")
    for sub in ("label_2", "calib"):
        shutil.copy(kitti_samples / "training" / sub / f"{frame_id}.txt", root / "training" / sub)
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text(frame_id + "\n")
    return root


def test_image_shape_sources(kitti_samples, tmp_path):
    from PIL import Image

    root = _copy_frame(kitti_samples, tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        f = KittiDataset(root).read_frame("000003")
    assert f.image_shape == (375, 1242) and any("default image shape" in str(w.message) for w in caught)
    ds = KittiDataset(root, image_shapes={"000003": (370, 1224)})
    assert ds.read_frame("000003").image_shape == (370, 1224)
    (root / "shapes.json").write_text(json.dumps({"training/000003": {"width_height": [1238, 374]}}))
    from_json = KittiDataset(root, image_shapes=root / "shapes.json")
    assert from_json.read_frame("000003").image_shape == (374, 1238)
    (root / "training/image_2").mkdir()
    Image.new("RGB", (1240, 376)).save(root / "training/image_2/000003.png")
    assert read_png_shape(root / "training/image_2/000003.png") == (376, 1240)
    assert KittiDataset(root).read_frame("000003").image_shape == (376, 1240)
    (root / "bad.png").write_bytes(b"not a png at all, certainly")
    with pytest.raises(ValueError, match="bad.png"):
        read_png_shape(root / "bad.png")


def test_corrupt_files_name_file_and_line(kitti_samples, tmp_path):
    root = _copy_frame(kitti_samples, tmp_path)
    ds = KittiDataset(root)
    bin_path = root / "training/velodyne/000003.bin"
    bin_path.write_bytes(bin_path.read_bytes()[:-6])
    with pytest.raises(ValueError, match=r"000003\.bin.*multiple of 16 bytes"):
        ds.read_frame("000003")
    shutil.copy(kitti_samples / "training/velodyne_reduced/000003.bin", bin_path)

    label = root / "training/label_2/000003.txt"
    lines = label.read_text().splitlines()
    label.write_text("\n".join([lines[0], lines[1] + " 7 8"] + lines[2:]) + "\n")
    with pytest.raises(ValueError, match=r"000003\.txt, line 2: expected 15 or 16 fields"):
        ds.read_frame("000003")
    label.write_text(lines[0].replace("1.57", "-1.57", 1) + "\n")  # a negative height
    with pytest.raises(ValueError, match=r"000003\.txt, line 1: Car: expected positive dimensions"):
        ds.read_frame("000003")
    shutil.copy(kitti_samples / "training/label_2/000003.txt", label)

    calib = root / "training/calib/000003.txt"
    calib.write_text("\n".join(x for x in calib.read_text().splitlines() if not x.startswith("Tr_velo")))
    with pytest.raises(ValueError, match=r"000003\.txt: missing Tr_velo_to_cam"):
        ds.read_frame("000003")


def test_road_plane(kitti_samples, tmp_path):
    root = _copy_frame(kitti_samples, tmp_path)
    shapes = {"000003": (375, 1242)}
    assert "road_plane" not in KittiDataset(root, image_shapes=shapes).read_frame("000003").meta
    (root / "training/planes").mkdir()
    plane = root / "training/planes/000003.txt"
    plane.write_text("# Plane\nWidth 4\nHeight 1\n-7.051e-03 -9.997e-01 -2.076e-02 1.680e+00\n")
    f = KittiDataset(root, image_shapes=shapes).read_frame("000003")
    np.testing.assert_allclose(f.meta["road_plane"], [-7.051e-03, -9.997e-01, -2.076e-02, 1.680])
    plane.write_text("# Plane\nWidth 4\nHeight 1\n-7.051e-03 -9.997e-01 1.680e+00\n")
    with pytest.raises(ValueError, match=r"000003\.txt, line 4: expected 4"):
        read_road_plane(plane)


def test_argument_errors(kitti_samples, tmp_path):
    with pytest.raises(ValueError, match="root"):
        KittiDataset(tmp_path / "nowhere")
    with pytest.raises(ValueError, match=r"split: .*available: full_scan, labelled, sample"):
        KittiDataset(kitti_samples, split="train")
    with pytest.raises(ValueError, match="classes"):
        KittiDataset(kitti_samples, split="sample", classes=("Car", "DontCare"))
    with pytest.raises(ValueError, match="velodyne"):
        KittiDataset(kitti_samples, split="sample", velodyne="lidar")
    with pytest.raises(ValueError, match="image_shapes"):
        KittiDataset(kitti_samples, split="sample", image_shapes=tmp_path / "missing.json")
    (tmp_path / "ImageSets").mkdir()
    (tmp_path / "ImageSets" / "train.txt").write_text("000001\nfoo bar\n")
    with pytest.raises(ValueError, match=r"train\.txt, line 2"):
        KittiDataset(tmp_path)


def _warnings_of(call):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = call()
    return result, [str(w.message) for w in caught if "image shape" not in str(w.message)]


def test_nan_points_and_an_empty_scan_warn_with_the_file_name(kitti_samples, tmp_path):
    """Before: NaN coordinates went into the model without a word, an empty scan likewise."""
    root = _copy_frame(kitti_samples, tmp_path)
    bin_path = root / "training/velodyne/000003.bin"
    points = read_velodyne(bin_path)
    clean, messages = _warnings_of(lambda: KittiDataset(root).read_frame("000003"))
    assert messages == [] and len(clean.points) == len(points)
    bad = points.copy()
    bad[[5, 9], 2] = np.nan
    bad[11, 0] = np.inf
    bad.tofile(bin_path)
    frame, messages = _warnings_of(lambda: KittiDataset(root).read_frame("000003"))
    assert messages == [f"{bin_path}: 3 of {len(points)} points have NaN or inf values; they are dropped"]
    np.testing.assert_array_equal(frame.points, np.delete(points, [5, 9, 11], axis=0))
    bin_path.write_bytes(b"")
    frame, messages = _warnings_of(lambda: KittiDataset(root)[0])
    assert len(frame.points) == 0 and len(messages) == 1
    assert messages[0].startswith(f"{bin_path}: empty scan")


def test_unknown_classes_are_counted_and_reported_once(kitti_samples, tmp_path):
    """Before: a label of an unknown type (a typo, another dataset's class) vanished silently."""
    root = _copy_frame(kitti_samples, tmp_path)
    shutil.copy(kitti_samples / "training/velodyne_reduced/000003.bin", root / "training/velodyne/000010.bin")
    shutil.copy(kitti_samples / "training/calib/000003.txt", root / "training/calib/000010.txt")
    label = root / "training/label_2/000003.txt"
    car = label.read_text().splitlines()[0]
    assert car.startswith("Car ")
    label.write_text("\n".join([car, "car" + car[3:], "Bus" + car[3:], "car" + car[3:]]) + "\n")
    (root / "training/label_2/000010.txt").write_text("Bus" + car[3:] + "\n" + car + "\n")
    (root / "ImageSets" / "train.txt").write_text("000003\n000010\n")
    ds = KittiDataset(root, classes=("Car",))
    _, first = _warnings_of(lambda: ds[0])
    assert len(first) == 1 and first[0].startswith(f"{label}: objects of unknown class 'Bus' (1), 'car' (2)")
    frame, second = _warnings_of(lambda: (ds[1], ds[0], ds[1])[0])
    assert second == []  # reported once
    assert dict(ds.unknown_classes) == {"car": 2, "Bus": 2}  # each file counted once, however often read
    assert list(frame.names) == ["Car"]
    # KITTI's own types and the trained classes are known
    both = KittiDataset(root, classes=("Car", "Bus"))
    _warnings_of(lambda: (both[0], both[1]))
    assert dict(both.unknown_classes) == {"car": 2}
