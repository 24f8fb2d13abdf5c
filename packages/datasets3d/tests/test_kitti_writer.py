"""KITTI result writer: LiDAR boxes → result lines (camera box, alpha, projected 2D box)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from apro3d.box_ops import camera_to_lidar
from apro3d.datasets3d.kitti.calibration import Calibration
from apro3d.datasets3d.kitti.labels import read_label_file, read_result_file
from apro3d.datasets3d.kitti.metric import evaluate, read_frame_ids
from apro3d.datasets3d.kitti.writer import result_lines, write_results

# A camera looking along LiDAR x: rectified = (-y, -z, x) of LiDAR, focal 100 px, centre (150, 100).
SIMPLE = {"P2": np.array([[100.0, 0, 150, 0], [0, 100, 100, 0], [0, 0, 1, 0]]), "R0_rect": np.eye(3),
          "Tr_velo_to_cam": np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]])}
SIMPLE_SHAPE = (200, 300)


def cam_box(x, y, z, l, h, w, ry):
    return np.array([[x, y, z, l, h, w, ry]], dtype=np.float64)


def one_line(box_cam, calib=SIMPLE, shape=SIMPLE_SHAPE, name="Car", score=0.5):
    lidar = camera_to_lidar(box_cam, calib)
    (line,) = result_lines(lidar, np.array([score]), [name], calib, shape)
    return line.split()


def test_box_in_front_by_hand():
    # bottom centre (0, 1, 5), 2 m long along x, 2 m wide, 1 m high: corners at depth 4 and 6, the
    # widest extent at depth 4: u = 150 +- 100 * 1 / 4, v from 100 (y = 0) to 100 + 100 * 1 / 4
    tok = one_line(cam_box(0.0, 1.0, 5.0, 2.0, 1.0, 2.0, 0.0))
    assert tok[0] == "Car" and tok[1] == "-1.0000" and tok[2] == "-1"
    np.testing.assert_allclose([float(t) for t in tok[4:8]], [125, 100, 175, 125], atol=1e-4)
    np.testing.assert_allclose([float(t) for t in tok[8:11]], [1.0, 2.0, 2.0], atol=1e-4)  # h w l
    np.testing.assert_allclose([float(t) for t in tok[11:14]], [0.0, 1.0, 5.0], atol=1e-4)
    assert float(tok[14]) == pytest.approx(0.0, abs=1e-4) and float(tok[15]) == 0.5
    assert float(tok[3]) == pytest.approx(0.0, abs=1e-4)  # alpha = ry - atan2(0, 5)


def test_alpha_and_rotation_wrapped():
    # seen 45 degrees to the left (x = -5, z = 5): alpha = ry + pi/4; ry = 3 -> alpha = 3.785 - 2 pi
    tok = one_line(cam_box(-5.0, 1.0, 5.0, 2.0, 1.0, 2.0, 3.0))
    assert float(tok[14]) == pytest.approx(3.0, abs=1e-4)
    assert float(tok[3]) == pytest.approx(3.0 + math.pi / 4 - 2 * math.pi, abs=1e-4)
    tok = one_line(cam_box(0.0, 1.0, 5.0, 2.0, 1.0, 2.0, -3.5))  # heading round trip leaves -3.5
    assert float(tok[14]) == pytest.approx(-3.5 + 2 * math.pi, abs=1e-4)


def test_box_reaching_behind_the_camera_is_cut_at_the_near_plane():
    # depth from -0.5 to 1.5: far corners at u = 150 +- 66.7, v = 100 .. 166.7; the cut at depth
    # 0.1 projects to u = 150 +- 1000, v = 100 .. 1100, clipped to the 300 x 200 image
    tok = one_line(cam_box(0.0, 1.0, 0.5, 2.0, 1.0, 2.0, 0.0))
    np.testing.assert_allclose([float(t) for t in tok[4:8]], [0, 100, 299, 199], atol=1e-4)
    # wholly behind: zero-height box (ignored by the metric's height filter), not garbage
    tok = one_line(cam_box(0.0, 1.0, -5.0, 2.0, 1.0, 2.0, 0.0))
    assert [float(t) for t in tok[4:8]] == [0, 0, 0, 0]
    # in front but off to the side: clipped to the right border, zero width
    tok = one_line(cam_box(40.0, 1.0, 5.0, 2.0, 1.0, 2.0, 0.0))
    assert float(tok[4]) == float(tok[6]) == 299


def _devkit_box2d(loc, dims_hwl, ry, P2, shape):
    """Independent 2D box: the KITTI devkit's computeBox3D corners, projected, min/max, clipped."""
    h, w, l = dims_hwl
    xs = [l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2]
    ys = [0, 0, 0, 0, -h, -h, -h, -h]
    zs = [w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2]
    R = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
    pts = R @ np.array([xs, ys, zs]) + np.asarray(loc)[:, None]
    assert (pts[2] > 0.1).all()
    uvw = P2 @ np.vstack([pts, np.ones(8)])
    u, v = uvw[0] / uvw[2], uvw[1] / uvw[2]
    H, W = shape
    return [min(max(u.min(), 0), W - 1), min(max(v.min(), 0), H - 1),
            min(max(u.max(), 0), W - 1), min(max(v.max(), 0), H - 1)]


def _iou2d(a, b):
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def _real_frames(kitti_samples):
    shapes = json.loads((kitti_samples / "image_shapes.json").read_text())
    for fid in read_frame_ids(kitti_samples / "ImageSets" / "labelled.txt"):
        gt = read_label_file(kitti_samples / "training" / "label_2" / f"{fid}.txt")
        calib = Calibration.from_file(kitti_samples / "training" / "calib" / f"{fid}.txt")
        w, h = shapes[f"training/{fid}"]["width_height"]
        yield fid, gt[gt.type != "DontCare"], calib, (h, w)


def test_real_labels_round_trip(kitti_samples, tmp_path):
    ious = []
    for fid, gt, calib, shape in _real_frames(kitti_samples):
        cam = np.concatenate([gt.location, gt.dimensions[:, [2, 0, 1]], gt.rotation_y[:, None]], axis=1)
        lidar = camera_to_lidar(cam, calib)
        scores = np.linspace(0.9, 0.1, len(gt))
        path = write_results(tmp_path / "res", fid, lidar.astype(np.float32), scores, gt.type, calib, shape)
        res = read_result_file(path)
        assert list(res.type) == list(gt.type)
        np.testing.assert_allclose(res.location, gt.location, atol=2e-4)  # float32 boxes, 4 decimals
        np.testing.assert_allclose(res.dimensions, gt.dimensions, atol=2e-4)
        np.testing.assert_allclose(np.cos(res.rotation_y - gt.rotation_y), 1.0, atol=1e-6)
        np.testing.assert_allclose(res.score, np.round(scores, 4))
        # alpha = ry - atan2(x, z) (OpenPCDet's definition); KITTI's annotated alphas follow it to
        # within 0.05 rad on these frames (they were derived in a slightly different frame)
        want_alpha = gt.rotation_y - np.arctan2(gt.location[:, 0], gt.location[:, 2])
        np.testing.assert_allclose(np.cos(res.alpha - want_alpha), 1.0, atol=1e-7)
        assert (np.abs(res.alpha) <= math.pi).all() and (np.abs(res.rotation_y) <= math.pi).all()
        assert (np.abs(np.angle(np.exp(1j * (res.alpha - gt.alpha)))) < 0.06).all()
        for k in range(len(gt)):
            want = _devkit_box2d(gt.location[k], gt.dimensions[k], gt.rotation_y[k], calib.P2, shape)
            np.testing.assert_allclose(res.bbox[k], want, atol=0.02)
            if gt.occluded[k] == 0 and gt.truncated[k] == 0:
                ious.append(_iou2d(res.bbox[k], gt.bbox[k]))
    # projected 3D boxes against the annotated 2D boxes: right camera, right frame
    assert len(ious) > 20 and np.median(ious) > 0.75


def test_written_results_evaluate(kitti_samples, tmp_path):
    ids = []
    for fid, gt, calib, shape in _real_frames(kitti_samples):
        cam = np.concatenate([gt.location, gt.dimensions[:, [2, 0, 1]], gt.rotation_y[:, None]], axis=1)
        write_results(tmp_path, fid, camera_to_lidar(cam, calib), np.linspace(0.9, 0.1, len(gt)), gt.type,
                      calib, shape)
        ids.append(fid)
    r = evaluate(kitti_samples / "training" / "label_2", tmp_path, frame_ids=ids)
    # boxes are the labels themselves: BEV/3D find every object whose projected 2D box is not too small
    assert r["Car"]["3d"]["R40"]["hard"] > 50 and r["Car"]["bev"]["R40"]["hard"] > 50
    assert not list(tmp_path.glob(".*"))  # no temporary files left


def test_torch_and_numpy_give_the_same_lines():
    lidar = camera_to_lidar(np.concatenate([cam_box(1.0, 1.5, 10.0, 4.0, 1.5, 1.7, 0.3),
                                            cam_box(-3.0, 1.6, 20.0, 0.8, 1.7, 0.6, -1.2)]), SIMPLE)
    scores = np.array([0.9, 0.4])
    a = result_lines(lidar, scores, ["Car", "Pedestrian"], SIMPLE, SIMPLE_SHAPE)
    b = result_lines(torch.from_numpy(lidar), torch.from_numpy(scores), ("Car", "Pedestrian"),
                     {k: torch.from_numpy(v) for k, v in SIMPLE.items()}, SIMPLE_SHAPE)
    assert a == b and len(a) == 2


def test_empty_frame_and_overwrite(tmp_path):
    path = write_results(tmp_path, 7, np.zeros((0, 7)), np.zeros(0), [], SIMPLE, SIMPLE_SHAPE)
    assert path.name == "000007.txt" and path.read_text() == ""
    assert len(read_result_file(path)) == 0
    box = camera_to_lidar(cam_box(0.0, 1.0, 5.0, 2.0, 1.0, 2.0, 0.0), SIMPLE)
    write_results(tmp_path, "000007", box, np.array([0.5]), ["Car"], SIMPLE, SIMPLE_SHAPE)
    assert len(read_result_file(path)) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["000007.txt"]


def test_input_errors(tmp_path):
    box = camera_to_lidar(cam_box(0.0, 1.0, 5.0, 2.0, 1.0, 2.0, 0.0), SIMPLE)
    ok = dict(boxes_lidar=box, scores=np.array([0.5]), names=["Car"], calib=SIMPLE, image_shape=SIMPLE_SHAPE)
    cases = [
        (dict(scores=np.array([0.5, 0.2])), r"scores: expected shape \(1,\)"),
        (dict(scores=np.array([np.nan])), "scores: expected finite"),
        (dict(names=["Car", "Van"]), "names: expected 1 class names"),
        (dict(names=["Big car"]), r"names\[0\]: expected a class name"),
        (dict(image_shape=(200,)), "image_shape: expected"),
        (dict(image_shape=(0, 300)), "image_shape: expected"),
        (dict(calib={"R0_rect": np.eye(3)}), "calib: expected P2"),
        (dict(boxes_lidar=box[:, :5]), r"boxes_lidar: expected shape \(N, 7\+\)"),
        (dict(boxes_lidar=[[0.0] * 7]), "boxes_lidar: expected a numpy array"),
    ]
    for change, msg in cases:
        with pytest.raises(ValueError, match=msg):
            write_results(tmp_path / "out", "000001", **{**ok, **change})
    assert not (tmp_path / "out").exists()  # nothing written on bad input
    with pytest.raises(ValueError, match="frame_id"):
        write_results(tmp_path, "../x", **ok)
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="out_dir"):
        write_results(tmp_path / "file", "000001", **ok)


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-30, 30), y=st.floats(0.5, 2.5), z=st.floats(4, 70), l=st.floats(0.3, 12),
       h=st.floats(0.5, 4), w=st.floats(0.3, 3), ry=st.floats(-math.pi, math.pi))
def test_written_line_matches_devkit_geometry(kitti_samples, x, y, z, l, h, w, ry):
    calib = Calibration.from_file(kitti_samples / "training" / "calib" / "000008.txt")
    shape = (375, 1242)
    tok = one_line(cam_box(x, y, z, l, h, w, ry), calib=calib, shape=shape)
    vals = [float(t) for t in tok[3:]]
    np.testing.assert_allclose(vals[5:8], [h, w, l], atol=1e-4)
    np.testing.assert_allclose(vals[8:11], [x, y, z], atol=1e-4)
    assert math.cos(vals[11] - ry) == pytest.approx(1.0, abs=1e-7)
    assert math.cos(vals[0] - (ry - math.atan2(x, z))) == pytest.approx(1.0, abs=1e-7)
    if min(z - (l + w) / 2, z - math.hypot(l, w) / 2) > 0.1:  # wholly in front: the devkit's box
        np.testing.assert_allclose(vals[1:5], _devkit_box2d([x, y, z], [h, w, l], ry, calib.P2, shape),
                                   atol=1e-3)
