"""KITTI calibration files: parsing real ones, round trips, transforms, errors naming file and line."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from apro3d.datasets3d.kitti.calibration import Calibration, CalibrationError


@pytest.fixture(scope="module")
def calib(kitti_samples):
    return Calibration.from_file(kitti_samples / "training/calib/000008.txt")


def test_parses_the_real_file(kitti_samples, calib):
    # hand-read from the file: P2's first row and Tr_velo_to_cam's translation
    np.testing.assert_allclose(calib.P2[0], [721.5377, 0.0, 609.5593, 44.85728])
    np.testing.assert_allclose(calib.Tr_velo_to_cam[:, 3], [-0.004069766, -0.07631618, -0.2717806])
    assert calib.R0_rect.shape == (3, 3) and calib.Tr_imu_to_velo.shape == (3, 4)
    assert calib.P0.dtype == np.float64 and not calib.P0.flags.writeable


def test_text_round_trip(calib, tmp_path):
    path = tmp_path / "c.txt"
    calib.write(path)
    again = Calibration.from_file(path)
    for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        np.testing.assert_array_equal(getattr(again, key), getattr(calib, key))


@settings(max_examples=30, deadline=None)
@given(arrays(np.float64, (20, 3), elements=st.floats(-80, 80)))
def test_lidar_rect_round_trip_and_box_ops_agreement(kitti_samples, points):
    from apro3d.box_ops.kitti_frames import lidar_points_to_rect

    calib = Calibration.from_file(kitti_samples / "training/calib/000000.txt")
    rect = calib.lidar_to_rect(points)
    np.testing.assert_allclose(calib.rect_to_lidar(rect), points, atol=1e-9)
    np.testing.assert_allclose(rect, lidar_points_to_rect(points, calib), atol=1e-9)
    # the image projection by hand: P2 @ [R0 @ (Tr @ [p; 1]); 1]
    h = np.c_[points, np.ones(len(points))]
    cam = (calib.R0_rect @ (calib.Tr_velo_to_cam @ h.T)).T
    img = (calib.P2 @ np.c_[cam, np.ones(len(cam))].T).T
    uv, depth = calib.lidar_to_image(points)
    np.testing.assert_allclose(depth, img[:, 2], atol=1e-9)
    front = np.abs(img[:, 2]) > 1e-3
    np.testing.assert_allclose(uv[front], img[front, :2] / img[front, 2:], rtol=1e-9, atol=1e-6)


def test_missing_tr_velo_to_cam_names_the_file(kitti_samples, tmp_path):
    text = (kitti_samples / "training/calib/000001.txt").read_text()
    bad = tmp_path / "000001.txt"
    bad.write_text("\n".join(line for line in text.splitlines() if not line.startswith("Tr_velo_to_cam")))
    with pytest.raises(CalibrationError, match=r"000001\.txt.*Tr_velo_to_cam"):
        Calibration.from_file(bad)


@pytest.mark.parametrize("line, match", [
    ("P2: 1 2 3", r"line 3: P2: expected 12 numbers, got 3"),
    ("R0_rect: 1 0 0 0 1 0 0 0 x", r"line 3: R0_rect: non-numeric"),
    ("garbage without a colon", r"line 3: expected 'KEY: numbers'"),
])
def test_malformed_lines_name_file_and_line(tmp_path, line, match):
    p = tmp_path / "c.txt"
    p.write_text("P0: " + " ".join(["0"] * 12) + "\nP1: " + " ".join(["0"] * 12) + f"\n{line}\n")
    with pytest.raises(CalibrationError, match=match) as info:
        Calibration.from_file(p)
    assert str(p) in str(info.value)


def test_unreadable_file_and_bad_shapes(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read"):
        Calibration.from_file(tmp_path / "missing.txt")
    m = np.zeros((3, 4))
    with pytest.raises(ValueError, match="R0_rect"):
        Calibration(P0=m, P1=m, P2=m, P3=m, R0_rect=np.zeros((3, 4)), Tr_velo_to_cam=m, Tr_imu_to_velo=m)


def test_fov_mask_rule(calib):
    # points straight ahead project inside, points behind never do, far to the side are cut
    pts = np.array([[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [10.0, 30.0, 0.0], [5.0, 0.0, -1.0]])
    np.testing.assert_array_equal(calib.fov_mask(pts, (375, 1242)), [True, False, False, True])
    with pytest.raises(ValueError, match="points"):
        calib.fov_mask(np.zeros((3, 2)), (375, 1242))
