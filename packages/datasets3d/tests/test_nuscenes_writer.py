"""Submission writer: LiDAR-frame detections → global submission boxes (scipy as the oracle)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from apro3d.datasets3d.nuscenes import default_attribute, detections_to_global, write_submission


def _transform(rotvec, t):
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    m[:3, 3] = t
    return m


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3), st.floats(-np.pi, np.pi),
       st.floats(-np.pi, np.pi), st.floats(-50, 50), st.floats(-50, 50))
def test_boxes_go_to_the_global_frame(tilt, ego_yaw, heading, x, y):
    lidar_to_ego = _transform(np.array(tilt) * 0.05 + [0, 0, -np.pi / 2], [0.9, 0.0, 1.8])
    ego_to_global = _transform([0, 0, ego_yaw], [400.0, 1100.0, 0.0])
    box = np.array([[x, y, -0.5, 4.0, 1.8, 1.5, heading, 3.0, -1.0]])
    [out] = detections_to_global("tok", box, np.array([0.7]), ["car"], lidar_to_ego, ego_to_global)
    to_global = ego_to_global @ lidar_to_ego
    np.testing.assert_allclose(out["translation"], (to_global @ [x, y, -0.5, 1.0])[:3], atol=1e-9)
    assert out["size"] == [1.8, 4.0, 1.5]
    w, qx, qy, qz = out["rotation"]
    expected = Rotation.from_matrix(to_global[:3, :3]) * Rotation.from_euler("z", heading)
    got = Rotation.from_quat([qx, qy, qz, w]).as_quat()
    assert abs(np.dot(got, expected.as_quat())) == pytest.approx(1.0)
    np.testing.assert_allclose(out["velocity"], (to_global[:3, :3] @ [3.0, -1.0, 0.0])[:2], atol=1e-9)
    assert out["attribute_name"] == "vehicle.moving" and out["detection_score"] == 0.7


def test_default_attributes_by_class_and_speed():
    moving = {n: default_attribute(n, 1.0) for n in ("car", "bus", "bicycle", "motorcycle", "pedestrian",
                                                     "barrier", "traffic_cone", "trailer")}
    still = {n: default_attribute(n, 0.1) for n in moving}
    assert moving == {"car": "vehicle.moving", "bus": "vehicle.moving", "bicycle": "cycle.with_rider",
                      "motorcycle": "cycle.with_rider", "pedestrian": "pedestrian.moving", "barrier": "",
                      "traffic_cone": "", "trailer": "vehicle.moving"}
    assert still == {"car": "vehicle.parked", "bus": "vehicle.stopped", "bicycle": "cycle.without_rider",
                     "motorcycle": "cycle.without_rider", "pedestrian": "pedestrian.standing", "barrier": "",
                     "traffic_cone": "", "trailer": "vehicle.parked"}
    with pytest.raises(ValueError, match="name: expected one of"):
        default_attribute("van", 0.0)


def test_writer_checks_and_writes_whole(tmp_path):
    eye = np.eye(4)
    with pytest.raises(ValueError, match="boxes: expected an"):
        detections_to_global("t", np.zeros((2, 8)), np.zeros(2), ["car", "car"], eye, eye)
    with pytest.raises(ValueError, match="positive sizes"):
        detections_to_global("t", np.zeros((1, 7)), np.zeros(1), ["car"], eye, eye)
    with pytest.raises(ValueError, match="names: expected 1 names"):
        detections_to_global("t", np.ones((1, 7)), np.zeros(1), ["van"], eye, eye)
    boxes = detections_to_global("t", np.ones((2, 7)), np.array([0.1, 0.2]), ["car", "barrier"], eye, eye)
    assert boxes[1]["attribute_name"] == "" and boxes[0]["velocity"] == [0.0, 0.0]
    path = tmp_path / "sub.json"
    write_submission(path, {"t": boxes})
    data = json.loads(path.read_text())
    assert data["meta"]["use_lidar"] is True and data["results"]["t"] == boxes
    assert [p.name for p in tmp_path.iterdir()] == ["sub.json"]
    with pytest.raises(ValueError, match="at most 500"):
        write_submission(path, {"t": boxes * 251})
