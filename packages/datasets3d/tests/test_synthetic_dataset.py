"""The synthetic world written as KITTI: layout, determinism, and labels that tell the truth."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from apro3d.box_ops import corners, points_in_boxes_mask
from apro3d.datasets3d.kitti.calibration import Calibration
from apro3d.datasets3d.kitti.dataset import KittiDataset
from apro3d.datasets3d.synthetic.__main__ import main
from apro3d.datasets3d.synthetic.dataset import IMAGE_SHAPE, generate_dataset, generate_frame, render_scene
from apro3d.datasets3d.synthetic.labelling import occlusion_level
from apro3d.datasets3d.synthetic.lidar import LidarConfig
from apro3d.datasets3d.synthetic.scene import Scene, SceneObject

COARSE = LidarConfig(azimuth_step_deg=0.8)


def _digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    return generate_dataset(tmp_path_factory.mktemp("syn") / "kitti", 4, seed=3, val_frames=1,
                            lidar_config=COARSE)


def test_layout(synthetic_root):
    r = synthetic_root
    for sub in ("velodyne", "label_2", "calib", "planes"):
        assert sorted(p.stem for p in (r / "training" / sub).iterdir()) == [f"{i:06d}" for i in range(4)]
    assert (r / "ImageSets" / "train.txt").read_text().split() == ["000000", "000001", "000002"]
    assert (r / "ImageSets" / "val.txt").read_text().split() == ["000003"]
    assert (r / "ImageSets" / "trainval.txt").read_text().split() == [f"{i:06d}" for i in range(4)]
    assert (r / "image_shapes.json").is_file() and (r / "synthetic.json").is_file()
    assert not list(r.rglob("*.tmp"))  # written whole, no leftovers


def test_deterministic_and_independent_of_frame_count(synthetic_root, tmp_path):
    again = generate_dataset(tmp_path / "again", 4, seed=3, val_frames=1, lidar_config=COARSE)
    assert _digest(again) == _digest(synthetic_root)
    fewer = generate_dataset(tmp_path / "fewer", 2, seed=3, lidar_config=COARSE)
    for sub in ("velodyne", "label_2"):
        for i in range(2):
            name = f"{i:06d}" + (".bin" if sub == "velodyne" else ".txt")
            assert (fewer / "training" / sub / name).read_bytes() == \
                (synthetic_root / "training" / sub / name).read_bytes()
    other = generate_dataset(tmp_path / "other", 1, seed=4, lidar_config=COARSE)
    assert (other / "training/velodyne/000000.bin").read_bytes() != \
        (synthetic_root / "training/velodyne/000000.bin").read_bytes()


def test_reads_back_with_the_kitti_reader(synthetic_root):
    ds = KittiDataset(synthetic_root, split="train", classes=("Car", "Pedestrian", "Cyclist", "Misc"))
    assert len(ds) == 3
    n_boxes = 0
    for frame_id in ds.frame_ids:
        f = ds.read_frame(frame_id)
        assert f.image_shape == IMAGE_SHAPE
        assert isinstance(f.calib, Calibration)
        # every labelled object has LiDAR returns inside its box (rounding of the label to 2 decimals
        # and the range noise move surface points by a few cm: allow 5 cm)
        inside = np.asarray(points_in_boxes_mask(f.points, f.boxes, extra=0.05))
        assert np.all(inside.sum(axis=0) > 0), frame_id
        n_boxes += f.num_boxes
        assert set(f.names) <= {"Car", "Pedestrian", "Cyclist", "Misc"}
    assert n_boxes >= 10


def test_road_plane_file_holds_the_ground(synthetic_root):
    ds = KittiDataset(synthetic_root, split="val")
    f = ds.read_frame("000003")
    plane = f.meta["road_plane"]
    assert plane[1] < 0 and np.linalg.norm(plane[:3]) == pytest.approx(1.0, abs=1e-6)
    g = generate_frame(3, 3, lidar_config=COARSE)
    np.testing.assert_array_equal(g.points, f.points)
    ground = f.calib.lidar_to_rect(g.points[g.hit_id == -1].astype(np.float64))
    residual = ground @ plane[:3] + plane[3]
    assert len(ground) > 1000 and np.percentile(np.abs(residual), 99) < 0.05  # range noise only
    objects = f.calib.lidar_to_rect(g.points[g.hit_id >= 0].astype(np.float64))
    assert np.median(np.abs(objects @ plane[:3] + plane[3])) > 0.3


def test_labels_agree_with_the_generator():
    f = generate_frame(3, 1, lidar_config=COARSE)
    lab = f.labels
    care = lab.labels.type != "DontCare"
    assert care.sum() >= 3
    # DontCare: exactly the labelled-class objects in view whose sweep has no return (or that straddle
    # the image plane); the others have points
    assert np.all(lab.num_points[care] > 0)
    # the points the generator attributes to an object lie inside its label box (with noise margin)
    for row in np.nonzero(care)[0]:
        pts = f.points[f.hit_id == lab.object_index[row]]
        inside = np.asarray(points_in_boxes_mask(pts, lab.boxes[row:row + 1].astype(np.float32), extra=0.1))
        assert inside.mean() > 0.99
    # 2D boxes lie within the image and inside the projection of the 3D box corners
    h, w = IMAGE_SHAPE
    bb = lab.labels.bbox
    assert np.all((bb[:, 0] >= 0) & (bb[:, 1] >= 0) & (bb[:, 2] <= w - 1) & (bb[:, 3] <= h - 1))
    for row in np.nonzero(care)[0]:
        c = np.asarray(corners(lab.boxes[row:row + 1]))[0]
        uv, depth = f.calib.lidar_to_image(c)
        assert np.all(depth > 0)
        lo, hi = uv.min(0), uv.max(0)
        assert bb[row, 0] >= min(lo[0], w - 1) - 1e-6 and bb[row, 2] <= max(hi[0], 0) + 1e-6
        assert bb[row, 1] >= min(lo[1], h - 1) - 1e-6 and bb[row, 3] <= max(hi[1], 0) + 1e-6
    np.testing.assert_array_equal(lab.labels.occluded[care], occlusion_level(lab.visible_fraction[care]))


def _car(x, y, heading=0.0, seed=1):
    return SceneObject("car", np.array([x, y, 0.75, 4.0, 1.7, 1.5, heading]), 0.5, seed)


def _wall(x, y, length, height):
    return SceneObject("wall", np.array([x, y, height / 2, 0.3, length, height, 0.0]), 0.3, 2)


def _render(objects):
    scene = Scene(tuple(objects), np.zeros(3), 0.2, 1.73)
    return render_scene(scene, np.random.default_rng(0), LidarConfig(azimuth_step_deg=0.4))


def test_occlusion_truncation_and_dont_care_from_visibility():
    alone = _render([_car(15.0, 0.0)]).labels
    assert list(alone.labels.type) == ["Car"] and alone.labels.occluded[0] == 0
    assert alone.labels.truncated[0] == 0.0

    low_wall = _render([_car(15.0, 0.0), _wall(11.0, 0.0, 6.0, 0.9)]).labels
    assert low_wall.labels.occluded[0] >= 1 and low_wall.visible_fraction[0] < 0.8

    hidden = _render([_car(15.0, 0.0), _wall(11.0, 0.0, 8.0, 4.0)]).labels
    assert list(hidden.labels.type) == ["DontCare"] and hidden.num_points[0] == 0

    edge = _render([_car(6.0, -5.5, heading=0.3)]).labels  # half out of the image on the right
    assert edge.labels.type[0] == "Car" and 0.1 < edge.labels.truncated[0] < 1.0

    behind = _render([_car(-15.0, 0.0)]).labels  # not in the camera: not labelled at all
    assert len(behind.labels) == 0


def test_cli_writes_a_dataset(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["--out", str(out), "--frames", "2", "--seed", "5", "--split-val", "1",
                 "--azimuth-step", "1.5"]) == 0
    assert "wrote 2 frames" in capsys.readouterr().out
    assert (out / "ImageSets/val.txt").read_text().split() == ["000001"]
    with pytest.raises(SystemExit):  # existing dataset without --overwrite: a clear CLI error
        main(["--out", str(out), "--frames", "1"])
    assert "already exists" in capsys.readouterr().err
    assert main(["--out", str(out), "--frames", "1", "--overwrite", "--azimuth-step", "1.5"]) == 0
    assert [p.name for p in (out / "training/velodyne").iterdir()] == ["000000.bin"]
    assert (out / "ImageSets/trainval.txt").read_text().split() == ["000000"]


@pytest.mark.parametrize("kwargs, match", [
    ({"frames": 0}, "frames"),
    ({"frames": 2, "val_frames": 3}, "val_frames"),
    ({"frames": 2, "seed": -1}, "seed"),
])
def test_generate_dataset_errors(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        generate_dataset(tmp_path / "x", **kwargs)
