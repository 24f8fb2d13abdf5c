"""KITTI camera <-> LiDAR frames, checked on the real frames of tests/data.

Oracles: the per-box point counts of tests/data/README.md (independent brute-force counts matching
the published OpenPCDet / mmdetection3d counts), the official velodyne_reduced crops (the points
projecting into image_2), and the KITTI devkit's definition of a label box's corners.
"""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from apro3d.box_ops import (
    camera_to_lidar,
    corners,
    lidar_points_to_rect,
    lidar_to_camera,
    limit_period,
    points_in_boxes_mask,
    project_to_image,
    rect_points_to_lidar,
)

# class:points_in_box over the full scan for every labelled object (DontCare left out), in label-file
# order; 000134 and 007347 have no full scan anywhere, theirs are counted on velodyne_reduced
FACTS = {
    "000000": "Pedestrian:377",
    "000001": "Truck:71, Car:9, Cyclist:18",
    "000002": "Misc:1349, Car:67",
    "000003": "Car:674",
    "000004": "Car:78, Car:26",
    "000005": "Pedestrian:70",
    "000006": "Car:9, Car:64, Car:321, Car:26",
    "000007": "Car:182, Car:20, Car:5, Cyclist:25",
    "000008": "Car:6035, Car:1900, Car:1041, Car:659, Car:55, Car:162",
    "000009": "Car:215, Car:4, Car:1",
    "000010": "Car:1619, Car:1013, Pedestrian:23, Car:340, Car:48, Car:242, Car:50, Car:33, Car:20",
    "000021": "Cyclist:1500, Car:833, Car:227, Van:972, Car:176, Car:112, Car:49, Car:26",
    "000076": "Pedestrian:621, Pedestrian:281, Pedestrian:143, Cyclist:378, Pedestrian:153, "
              "Pedestrian:121, Pedestrian:72, Pedestrian:86, Pedestrian:57",
    "000142": "Pedestrian:332, Cyclist:894, Car:3236, Car:837, Car:297, Car:38, Pedestrian:30, "
              "Pedestrian:22, Car:43, Pedestrian:18, Car:135, Car:1186, Car:442, Car:329",
    "000217": "Car:2585, Car:614, Car:45, Van:126, Car:18, Cyclist:697, Cyclist:599, Car:10",
    "004139": "Pedestrian:66, Pedestrian:27, Pedestrian:109, Pedestrian:10, Car:3, Car:85, Car:127, "
              "Car:64, Pedestrian:85, Pedestrian:26, Pedestrian:20, Pedestrian:86, Pedestrian:64, "
              "Pedestrian:370, Pedestrian:297, Cyclist:40, Pedestrian:44, Pedestrian:79, Car:23, "
              "Pedestrian:11, Pedestrian:14, Pedestrian:8",
    "004747": "Car:80, Car:93, Car:76, Car:7, Cyclist:70, Cyclist:19, Pedestrian:26, Pedestrian:75, "
              "Cyclist:126, Pedestrian:46, Pedestrian:45, Pedestrian:306, Pedestrian:199, "
              "Pedestrian:303, Pedestrian:523, Pedestrian:152, Pedestrian:486, Pedestrian:365, "
              "Pedestrian:257, Pedestrian:398",
    "000134": "Car:570, Cyclist:160, Cyclist:81, Pedestrian:92, Cyclist:36, Pedestrian:31, Cyclist:40, "
              "Pedestrian:48, Pedestrian:46, Cyclist:155, Pedestrian:54, Pedestrian:91, Pedestrian:64, "
              "Car:11, Car:3",
    "007347": "Car:84, Car:27, Cyclist:20, Pedestrian:4, Pedestrian:12",
}
# counted on velodyne_reduced where some of a box's points lie outside the image (the crop drops them);
# on every other frame of ImageSets/sample.txt the velodyne_reduced counts are those of FACTS
REDUCED_FACTS = {
    "000008": "Car:1325, Car:1900, Car:881, Car:659, Car:55, Car:162",
    "000010": "Car:304, Car:1013, Pedestrian:23, Car:340, Car:48, Car:242, Car:50, Car:33, Car:20",
}
# points of the full scan inside image_2's field of view
IN_FOV = {"000000": 20285, "000001": 18630, "000002": 20210, "000003": 18911, "000004": 19063,
          "000005": 19962, "000006": 19473, "000007": 19423, "000008": 17238, "000009": 19411,
          "000010": 16464, "000021": 19824, "000076": 20061, "000142": 16565, "000217": 19137,
          "004139": 20069, "004747": 20139}


def read_calib(path):
    values = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            key, rest = line.split(":", 1)
            values[key] = np.array(rest.split(), dtype=np.float64)
    return {"P2": values["P2"].reshape(3, 4), "R0_rect": values["R0_rect"].reshape(3, 3),
            "Tr_velo_to_cam": values["Tr_velo_to_cam"].reshape(3, 4)}


def read_labels(path):
    """(names, (N, 7) camera boxes [x, y, z, l, h, w, ry]) without DontCare."""
    names, boxes = [], []
    for line in path.read_text().splitlines():
        f = line.split()
        if not f or f[0] == "DontCare":
            continue
        h, w, l, x, y, z, ry = (float(v) for v in f[8:15])
        names.append(f[0])
        boxes.append([x, y, z, l, h, w, ry])
    return names, np.array(boxes, dtype=np.float64).reshape(-1, 7)


def read_scan(path):
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def frame_ids(kitti_samples, split):
    return (kitti_samples / "ImageSets" / f"{split}.txt").read_text().split()


@pytest.fixture(scope="module")
def calibs(kitti_samples):
    return {fid: read_calib(kitti_samples / "training" / "calib" / f"{fid}.txt") for fid in FACTS}


def counts_in_boxes(root, calib, frame, kind):
    names, cam = read_labels(root / "training" / "label_2" / f"{frame}.txt")
    points = read_scan(root / "training" / kind / f"{frame}.bin")
    counts = points_in_boxes_mask(points, camera_to_lidar(cam, calib)).sum(axis=0)
    return ", ".join(f"{n}:{c}" for n, c in zip(names, counts, strict=True))


def test_the_shipped_frames_are_the_listed_ones(kitti_samples):
    sample, full = frame_ids(kitti_samples, "sample"), frame_ids(kitti_samples, "full_scan")
    assert sample == ["000000", "000001", "000002", "000003", "000004", "000005", "000006", "000007",
                      "000008", "000009", "000010", "000134", "007347"]
    assert full == ["000006", "000008"]
    assert sorted(frame_ids(kitti_samples, "labelled")) == sorted(FACTS)


@pytest.mark.parametrize("frame", ["000000", "000001", "000002", "000003", "000004", "000005", "000006",
                                   "000007", "000008", "000009", "000010", "000134", "007347"])
def test_real_labels_contain_their_points(kitti_samples, calibs, frame):
    got = counts_in_boxes(kitti_samples, calibs[frame], frame, "velodyne_reduced")
    assert got == REDUCED_FACTS.get(frame, FACTS[frame])


@pytest.mark.parametrize("frame", ["000006", "000008"])
def test_real_labels_contain_their_points_full_scan(kitti_samples, calibs, frame):
    assert counts_in_boxes(kitti_samples, calibs[frame], frame, "velodyne") == FACTS[frame]


def test_frames_without_a_full_scan_here(kitti_root, kitti_samples, calibs):
    """The labelled frames whose full scans tests/data leaves out, against a KITTI copy that has them."""
    checked = 0
    for frame in sorted(IN_FOV):
        if frame in ("000006", "000008"):
            continue
        assert counts_in_boxes(kitti_root, calibs[frame], frame, "velodyne") == FACTS[frame], frame
        points = read_scan(kitti_root / "training" / "velodyne" / f"{frame}.bin")
        assert fov_mask(kitti_samples, calibs[frame], frame, points).sum() == IN_FOV[frame], frame
        checked += 1
    assert checked == 15


def devkit_corners_rect(cam):
    """KITTI devkit computeBox3D: corners of label boxes in the rectified camera frame."""
    out = []
    for x, y, z, l, h, w, ry in cam:
        rot = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
        local = np.array([[l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2],
                          [0, 0, 0, 0, -h, -h, -h, -h],
                          [w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2]])
        out.append((rot @ local).T + [x, y, z])
    return np.array(out)


@pytest.mark.parametrize("frame", ["000008", "000142", "004747", "000006"])
def test_lidar_boxes_have_the_devkit_corners(kitti_samples, calibs, frame):
    """The LiDAR box's corners, moved to the camera, are the devkit's: this pins dx/dy/dz and the
    heading's direction (the point counts alone cannot tell heading from heading + pi)."""
    _, cam = read_labels(kitti_samples / "training" / "label_2" / f"{frame}.txt")
    c_lidar = corners(camera_to_lidar(cam, calibs[frame]))  # (N, 8, 3)
    c_rect = lidar_points_to_rect(c_lidar.reshape(-1, 3), calibs[frame]).reshape(-1, 8, 3)
    dev = devkit_corners_rect(cam)
    # the devkit's front corners (x = +l/2 in the object frame) are ours 0, 1, 4, 5 (front = +dx)
    front = [0, 1, 4, 5]
    for ours, theirs in zip(c_rect, dev, strict=True):
        d = np.linalg.norm(ours[:, None] - theirs[None], axis=-1)
        # OpenPCDet's conversion ignores the few-mrad rotation between the LiDAR and camera axes
        # (z raised by h/2 along LiDAR z, heading = -ry - pi/2): corners land ~1-3 cm apart, while
        # distinct corners of a box are >= 0.3 m apart, so the matching below is unambiguous
        assert d.min(axis=1).max() < 0.05
        assert set(d[front].argmin(axis=1)) == set(front)


def fov_mask(kitti_samples, calib, frame, points):
    """The points that project into image_2 (its size from tests/data's image_shapes.json)."""
    shapes = json.loads((kitti_samples / "image_shapes.json").read_text())
    width, height = shapes[f"training/{frame}"]["width_height"]
    rect = lidar_points_to_rect(points, calib)
    uv, depth = project_to_image(rect, calib["P2"], return_depth=True)
    assert uv.shape == (len(points), 2) and depth.shape == (len(points),)
    return (rect[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)


@pytest.mark.parametrize("frame", ["000006", "000008"])
def test_projection_reproduces_the_official_fov_crop(kitti_samples, calibs, frame):
    points = read_scan(kitti_samples / "training" / "velodyne" / f"{frame}.bin")
    keep = fov_mask(kitti_samples, calibs[frame], frame, points)
    assert keep.sum() == IN_FOV[frame]
    np.testing.assert_array_equal(points[keep], read_scan(kitti_samples / "training" / "velodyne_reduced"
                                                          / f"{frame}.bin"))


def test_project_to_image_by_hand():
    p2 = np.array([[700.0, 0, 600, 40], [0, 700, 170, 0.2], [0, 0, 1, 0.003]])
    uv, depth = project_to_image(np.array([[1.0, 2.0, 10.0]]), p2, return_depth=True)
    np.testing.assert_allclose(depth, [10.003])
    np.testing.assert_allclose(uv, [[(700 + 6000 + 40) / 10.003, (1400 + 1700 + 0.2) / 10.003]])
    assert project_to_image(np.array([[1.0, 2.0, 10.0, 0.5]]), p2).shape == (1, 2)


calib_groups = st.sampled_from(["000008", "000000", "000006"])  # the three calibration days


@settings(max_examples=50, deadline=None)
@given(frame=calib_groups,
       xyz=hnp.arrays(np.float64, (5, 3), elements=st.floats(-60, 60, allow_nan=False)),
       size=hnp.arrays(np.float64, (5, 3), elements=st.floats(0.1, 20, allow_nan=False)),
       ry=hnp.arrays(np.float64, (5, 1), elements=st.floats(-7, 7, allow_nan=False)))
def test_camera_lidar_round_trip(kitti_samples, frame, xyz, size, ry):
    calib = read_calib(kitti_samples / "training" / "calib" / f"{frame}.txt")
    cam = np.concatenate([xyz, size, ry], axis=1)
    lidar = camera_to_lidar(cam, calib)
    np.testing.assert_allclose(lidar[:, 3:6], cam[:, [3, 5, 4]])  # l, w, h -> dx, dy, dz
    np.testing.assert_allclose(lidar[:, 6], -cam[:, 6] - math.pi / 2)
    np.testing.assert_allclose(lidar_to_camera(lidar, calib), cam, atol=1e-9)
    np.testing.assert_allclose(camera_to_lidar(lidar_to_camera(lidar, calib), calib), lidar, atol=1e-9)
    pts = rect_points_to_lidar(xyz, calib)
    np.testing.assert_allclose(lidar_points_to_rect(pts, calib), xyz, atol=1e-9)
    # the LiDAR z axis is (nearly) the camera's -y: a box's LiDAR centre is h/2 above its bottom
    assert np.all(np.abs(limit_period(lidar[:, 6] + cam[:, 6] + math.pi / 2)) < 1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_inputs_keep_kind_and_gradients(kitti_samples, calibs, dtype):
    _, cam_np = read_labels(kitti_samples / "training" / "label_2" / "000008.txt")
    calib = SimpleNamespace(**calibs["000008"])  # attribute access works like keys
    cam = torch.tensor(cam_np, dtype=dtype, requires_grad=True)
    lidar = camera_to_lidar(cam, calib)
    assert isinstance(lidar, torch.Tensor) and lidar.dtype == dtype
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    np.testing.assert_allclose(lidar.detach().numpy(), camera_to_lidar(cam_np, calibs["000008"]),
                               atol=tol, rtol=tol)
    lidar.sum().backward()
    assert cam.grad is not None and torch.isfinite(cam.grad).all()
    back = lidar_to_camera(lidar.detach(), calib)
    np.testing.assert_allclose(back.numpy(), cam_np, atol=tol * 10, rtol=tol)
    uv = project_to_image(lidar_points_to_rect(lidar.detach()[:, :3], calib), calib.P2)
    assert isinstance(uv, torch.Tensor) and uv.shape == (len(cam_np), 2) and uv.dtype == dtype
    if dtype == torch.float64:
        assert torch.autograd.gradcheck(lambda c: camera_to_lidar(c, calib), (cam.detach().requires_grad_(),))


def test_float32_numpy_stays_float32(calibs):
    cam = np.array([[1.0, 1.5, 10.0, 4.0, 1.5, 1.6, 0.3]], dtype=np.float32)
    assert camera_to_lidar(cam, calibs["000008"]).dtype == np.float32
    assert lidar_points_to_rect(cam[:, :3], calibs["000008"]).dtype == np.float32


def test_empty_inputs(calibs):
    c = calibs["000008"]
    assert camera_to_lidar(np.zeros((0, 7)), c).shape == (0, 7)
    assert lidar_to_camera(np.zeros((0, 7)), c).shape == (0, 7)
    assert lidar_points_to_rect(np.zeros((0, 4)), c).shape == (0, 3)
    assert project_to_image(np.zeros((0, 3)), c["P2"]).shape == (0, 2)


def test_errors_name_the_argument(calibs):
    c = calibs["000008"]
    with pytest.raises(ValueError, match=r"boxes_cam: expected shape \(\*, 7\)"):
        camera_to_lidar(np.zeros((2, 8)), c)
    with pytest.raises(ValueError, match="boxes_cam: expected positive sizes l, h, w"):
        camera_to_lidar(np.array([[0, 0, 5, 1, 0, 1, 0.0]]), c)
    with pytest.raises(ValueError, match="boxes_lidar: expected positive sizes"):
        lidar_to_camera(np.array([[0, 0, 5, 1, -1, 1, 0.0]]), c)
    with pytest.raises(ValueError, match="calib: expected a mapping with key 'Tr_velo_to_cam'"):
        camera_to_lidar(np.zeros((0, 7)), {"P2": c["P2"], "R0_rect": c["R0_rect"]})
    with pytest.raises(ValueError, match=r"calib.R0_rect: expected shape \(3, 3\), got \(4, 4\)"):
        lidar_points_to_rect(np.zeros((1, 3)), dict(c, R0_rect=np.eye(4)))
    with pytest.raises(ValueError, match="calib: expected a mapping or object with 'R0_rect'"):
        lidar_points_to_rect(np.zeros((1, 3)), object())
    with pytest.raises(ValueError, match="P2: expected a finite"):
        project_to_image(np.zeros((1, 3)), np.eye(3))
    with pytest.raises(ValueError, match="points_rect: expected finite"):
        project_to_image(np.full((1, 3), np.nan), c["P2"])
