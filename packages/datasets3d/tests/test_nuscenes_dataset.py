"""NuScenesDataset and the tables on the real nuScenes keyframe, wrapped in hand-built tables.

The tables are built here independently of the reader: boxes go from the mmdetection3d info (LiDAR
frame) to the global frame with the info's 4x4 matrices and scipy rotations; the reader must bring
them back and find the annotated point counts inside them.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from apro3d.box_ops.testing import reference_points_in_boxes_mask
from apro3d.datasets3d.nuscenes import (
    CATEGORY_TO_DETECTION_NAME,
    CLASS_NAMES,
    NuScenesDataset,
    TableError,
    class_balanced_indices,
    read_lidar_file,
    split_scenes,
)
from apro3d.datasets3d.nuscenes.splits import _RANGES

INFO = "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.info.json"
CATEGORY_OF = {v: k for k, v in CATEGORY_TO_DETECTION_NAME.items()}  # one general category per class
CATEGORY_OF["-1"] = "movable_object.debris"


def _quat_wxyz(matrix):
    x, y, z, w = Rotation.from_matrix(matrix).as_quat()
    return [float(w), float(x), float(y), float(z)]


def write_tables(root: Path, version: str, tables: dict[str, list[dict]]) -> None:
    folder = root / version
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
                 "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility"):
        (folder / f"{name}.json").write_text(json.dumps(tables.get(name, [])))


def real_sample_tables(nuscenes_samples: Path, root: Path) -> tuple[dict, dict]:
    info = json.loads((nuscenes_samples / INFO).read_text())
    lidar_path = root / info["lidar_path"]
    lidar_path.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.symlink(nuscenes_samples / info["lidar_path"], lidar_path)
    except OSError:
        shutil.copy(nuscenes_samples / info["lidar_path"], lidar_path)
    l2e, e2g = np.array(info["lidar2ego"]), np.array(info["ego2global"])
    to_global = e2g @ l2e
    ts = int(round(info["timestamp"] * 1e6))
    anns, instances, categories = [], [], {}
    for i, inst in enumerate(info["instances"]):
        x, y, z, dx, dy, dz, yaw = inst["bbox_3d"]
        centre = to_global @ np.array([x, y, z, 1.0])
        rot = to_global[:3, :3] @ Rotation.from_euler("z", yaw).as_matrix()
        cat = CATEGORY_OF[inst["label"]]
        categories.setdefault(cat, {"token": f"cat{len(categories)}", "name": cat, "description": ""})
        instances.append({"token": f"inst{i}", "category_token": categories[cat]["token"],
                          "nbr_annotations": 1,
                          "first_annotation_token": f"ann{i}", "last_annotation_token": f"ann{i}"})
        anns.append({"token": f"ann{i}", "sample_token": info["sample_token"], "instance_token": f"inst{i}",
                     "visibility_token": "4", "attribute_tokens": [], "translation": centre[:3].tolist(),
                     "size": [dy, dx, dz], "rotation": _quat_wxyz(rot), "prev": "", "next": "",
                     "num_lidar_pts": inst["num_lidar_pts"], "num_radar_pts": inst["num_radar_pts"]})
    tables = {
        "sensor": [{"token": "sensor0", "channel": "LIDAR_TOP", "modality": "lidar"}],
        "calibrated_sensor": [{"token": "cs0", "sensor_token": "sensor0", "translation": l2e[:3, 3].tolist(),
                               "rotation": _quat_wxyz(l2e[:3, :3]), "camera_intrinsic": []}],
        "ego_pose": [{"token": "ego0", "timestamp": ts, "translation": e2g[:3, 3].tolist(),
                      "rotation": _quat_wxyz(e2g[:3, :3])}],
        "log": [{"token": "log0", "logfile": "n015-2018-07-24-11-22-45+0800", "vehicle": "n015",
                 "date_captured": "2018-07-24", "location": "singapore-onenorth"}],
        "scene": [{"token": "scene0", "log_token": "log0", "nbr_samples": 1, "name": "scene-0061",
                   "first_sample_token": info["sample_token"], "last_sample_token": info["sample_token"],
                   "description": ""}],
        "sample": [{"token": info["sample_token"], "timestamp": ts, "prev": "", "next": "",
                    "scene_token": "scene0"}],
        "sample_data": [{"token": "sd0", "sample_token": info["sample_token"], "ego_pose_token": "ego0",
                         "calibrated_sensor_token": "cs0", "timestamp": ts, "fileformat": "pcd",
                         "is_key_frame": True, "height": 0, "width": 0, "filename": info["lidar_path"],
                         "prev": "", "next": ""}],
        "category": list(categories.values()),
        "instance": instances,
        "sample_annotation": anns,
        "attribute": [],
        "visibility": [{"token": "4", "level": "v80-100", "description": ""}],
    }
    write_tables(root, "v1.0-mini", tables)
    return info, tables


def test_real_keyframe_boxes_come_back_and_contain_their_points(nuscenes_samples, tmp_path):
    info, _ = real_sample_tables(nuscenes_samples, tmp_path)
    ds = NuScenesDataset(tmp_path, "v1.0-mini", "mini_train", sweeps=10, drop_empty_boxes=False)
    assert len(ds) == 1 and ds.sample_tokens == [info["sample_token"]]
    frame = ds[0]
    raw = read_lidar_file(nuscenes_samples / info["lidar_path"])
    assert frame.points.shape == (34688, 5) and frame.meta["num_scans"] == 1
    np.testing.assert_array_equal(frame.points[:, :4], raw[:, :4])
    assert np.all(frame.points[:, 4] == 0)
    kept = [i for i in info["instances"] if i["label"] != "-1"]
    assert frame.boxes.shape == (len(kept), 9) == (68, 9)
    expected = np.array([i["bbox_3d"] for i in kept])
    np.testing.assert_allclose(frame.boxes[:, :6], expected[:, :6], atol=2e-4)
    dyaw = (frame.boxes[:, 6] - expected[:, 6] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(dyaw, 0, atol=1e-5)
    assert list(frame.names) == [i["label"] for i in kept]
    np.testing.assert_array_equal(frame.annotations["num_lidar_pts"], [i["num_lidar_pts"] for i in kept])
    # no neighbouring annotations: the devkit's velocity is NaN, carried as 0 + velocity_valid False
    assert not frame.annotations["velocity_valid"].any() and np.all(frame.boxes[:, 7:] == 0)
    # the README: with z at the centre 61 of the 69 boxes hold exactly num_lidar_pts points; 60 of
    # them are among the 68 boxes of the 10 classes (the 69th is an unmapped category)
    counts = reference_points_in_boxes_mask(frame.points, frame.boxes.astype(np.float64)).sum(axis=0)
    exact = counts == frame.annotations["num_lidar_pts"]
    assert exact.sum() >= 60
    assert np.all(np.abs(counts - frame.annotations["num_lidar_pts"]) <= 16)


def test_training_split_drops_boxes_without_points(nuscenes_samples, tmp_path):
    info, _ = real_sample_tables(nuscenes_samples, tmp_path)
    frame = NuScenesDataset(tmp_path, "v1.0-mini", "mini_train", sweeps=1)[0]
    kept = [i for i in info["instances"]
            if i["label"] != "-1" and i["num_lidar_pts"] + i["num_radar_pts"] > 0]
    assert frame.num_boxes == len(kept) < 68
    assert np.all(frame.annotations["num_lidar_pts"] + frame.annotations["num_radar_pts"] > 0)


def _break(root: Path, table: str, fn) -> None:
    path = root / "v1.0-mini" / f"{table}.json"
    records = json.loads(path.read_text())
    fn(records)
    path.write_text(json.dumps(records))


@pytest.mark.parametrize(("table", "fn", "message"), [
    ("ego_pose", lambda r: r[0].pop("rotation"),
     "table 'ego_pose' token 'ego0': field 'rotation': expected a list of 4 finite numbers, got missing"),
    ("sample_data", lambda r: r[0].update(ego_pose_token="nope"),
     "table 'ego_pose': no record with token 'nope' (referenced by table 'sample_data' token 'sd0' "
     "field 'ego_pose_token')"),
    ("sample_annotation", lambda r: r[3].update(size=[1.0, "2", 3.0]),
     "table 'sample_annotation' token 'ann3': field 'size'"),
    ("calibrated_sensor", lambda r: r[0].update(translation=[0, 0]),
     "table 'calibrated_sensor' token 'cs0': field 'translation'"),
    ("sample", lambda r: r[0].pop("token"), "table 'sample': record #0: field 'token'"),
])
def test_malformed_tables_name_table_token_and_field(nuscenes_samples, tmp_path, table, fn, message):
    real_sample_tables(nuscenes_samples, tmp_path)
    _break(tmp_path, table, fn)
    with pytest.raises(TableError) as err:
        ds = NuScenesDataset(tmp_path, "v1.0-mini", "mini_train")
        ds[0]
    assert message in str(err.value)


def test_argument_errors(nuscenes_samples, tmp_path):
    real_sample_tables(nuscenes_samples, tmp_path)
    with pytest.raises(ValueError, match="split: expected one of"):
        NuScenesDataset(tmp_path, "v1.0-mini", "training")
    with pytest.raises(ValueError, match="belongs to v1.0-trainval"):
        NuScenesDataset(tmp_path, "v1.0-mini", "val")
    with pytest.raises(ValueError, match="sweeps: expected an integer >= 1"):
        NuScenesDataset(tmp_path, "v1.0-mini", "mini_train", sweeps=0)
    with pytest.raises(ValueError, match="no sample .* split 'mini_val'"):
        NuScenesDataset(tmp_path, "v1.0-mini", "mini_val")
    with pytest.raises(ValueError, match="root: expected a nuScenes folder"):
        NuScenesDataset(tmp_path, "v1.0-trainval", "val")
    bad = tmp_path / "bad.bin"
    bad.write_bytes(np.zeros(7, dtype=np.float32).tobytes())
    with pytest.raises(ValueError, match="multiple of 5"):
        read_lidar_file(bad)


def test_official_split_lists():
    sizes = {s: len(split_scenes(s)) for s in _RANGES}
    assert sizes == {"train": 700, "val": 150, "test": 150, "mini_train": 8, "mini_val": 2}
    train, val, test = (set(split_scenes(s)) for s in ("train", "val", "test"))
    assert not (train & val or train & test or val & test) and len(train | val | test) == 1000
    assert set(split_scenes("mini_train")) < train | val and set(split_scenes("mini_val")) <= val
    assert split_scenes("val")[:3] == ("scene-0003", "scene-0012", "scene-0013")
    assert split_scenes("train")[-1] == "scene-1110" and split_scenes("test")[-1] == "scene-1043"


def test_cbgs_balances_class_frequencies():
    rng = np.random.default_rng(0)
    frames = [["car"] * 5] * 90 + [["car", "pedestrian"]] * 8 + [["bicycle"]] * 2
    idx = class_balanced_indices(frames, CLASS_NAMES, rng)
    # N = 98 + 8 + 2 = 108 listings over K = 3 occurring classes: each gets int(108 / 3) = 36 draws
    assert idx.shape == (108,)
    drawn = [frames[i] for i in idx]
    assert sum("bicycle" in f for f in drawn) == 36
    assert sum("pedestrian" in f for f in drawn) >= 36
    # grouped in CLASS_NAMES order: car, then bicycle, then pedestrian
    assert set(idx[:36]) <= set(range(98)) and set(idx[36:72]) <= {98, 99}
    assert set(idx[72:]) <= set(range(90, 98))
    # all ten classes present: the reference formula int(N / 10) per class
    ten = [[c] for c in CLASS_NAMES] * 3 + [["car"]] * 20
    assert class_balanced_indices(ten, CLASS_NAMES, rng).shape == (10 * int(50 / 10),)
    with pytest.raises(ValueError, match="no frame contains"):
        class_balanced_indices([["van"]], CLASS_NAMES, rng)


def test_sweep_is_moved_by_poses_and_loses_ego_body_points(nuscenes_samples, tmp_path):
    info, tables = real_sample_tables(nuscenes_samples, tmp_path)
    # one earlier sweep 0.05 s before, the ego vehicle 1.5 m further back and turned by 0.02 rad
    e2g = np.array(info["ego2global"])
    back = np.eye(4)
    back[:3, :3] = Rotation.from_euler("z", 0.02).as_matrix()
    back[0, 3] = -1.5
    e2g_prev = e2g @ back
    sweep_points = np.array([[0.5, -0.5, 0.1, 7, 3], [0.5, 3.0, 0.2, 8, 4], [5.0, 0.0, 1.0, 9, 5],
                             [-0.99, 0.99, 0.0, 1, 1], [1.2, 0.0, -1.0, 2, 2]], dtype=np.float32)
    (tmp_path / "sweeps" / "LIDAR_TOP").mkdir(parents=True)
    (tmp_path / "sweeps" / "LIDAR_TOP" / "prev.pcd.bin").write_bytes(sweep_points.tobytes())
    ts = tables["sample_data"][0]["timestamp"]
    tables["ego_pose"].append({"token": "ego1", "timestamp": ts - 50000,
                               "translation": e2g_prev[:3, 3].tolist(),
                               "rotation": _quat_wxyz(e2g_prev[:3, :3])})
    tables["sample_data"][0]["prev"] = "sd1"
    tables["sample_data"].append(dict(tables["sample_data"][0], token="sd1", ego_pose_token="ego1",
                                      timestamp=ts - 50000, is_key_frame=False, prev="", next="sd0",
                                      filename="sweeps/LIDAR_TOP/prev.pcd.bin"))
    write_tables(tmp_path, "v1.0-mini", tables)
    frame = NuScenesDataset(tmp_path, "v1.0-mini", "mini_train", sweeps=10)[0]
    assert frame.meta["num_scans"] == 2 and frame.points.shape[0] == 34688 + 3
    l2e = np.array(info["lidar2ego"])
    ref_from_sweep = np.linalg.inv(e2g @ l2e) @ e2g_prev @ l2e
    kept = sweep_points[[1, 2, 4]]          # |x| < 1 and |y| < 1 (the ego body) removed
    expected = kept[:, :3].astype(np.float64) @ ref_from_sweep[:3, :3].T + ref_from_sweep[:3, 3]
    np.testing.assert_allclose(frame.points[34688:, :3], expected, atol=1e-5)
    np.testing.assert_array_equal(frame.points[34688:, 3], kept[:, 3])
    np.testing.assert_allclose(frame.points[34688:, 4], 0.05, atol=1e-7)
    assert NuScenesDataset(tmp_path, "v1.0-mini", "mini_train", sweeps=1)[0].points.shape[0] == 34688


def test_box_velocity_follows_the_devkit_time_limits(tmp_path):
    from apro3d.datasets3d.nuscenes import NuScenesTables

    stamps = [0, 1_000_000, 3_500_000, 4_000_000]          # µs: gaps 1.0 s, 2.5 s, 0.5 s
    xs = [0.0, 2.0, 7.0, 8.0]
    samples = [{"token": f"s{i}", "timestamp": ts, "prev": "", "next": "", "scene_token": "sc"}
               for i, ts in enumerate(stamps)]
    anns = [{"token": f"a{i}", "sample_token": f"s{i}", "translation": [x, 1.0, 0.0],
             "prev": f"a{i - 1}" if i else "", "next": f"a{i + 1}" if i < 3 else ""}
            for i, x in enumerate(xs)]
    anns.append({"token": "lonely", "sample_token": "s0", "translation": [0.0, 0.0, 0.0],
                 "prev": "", "next": ""})
    write_tables(tmp_path, "v1.0-mini", {"sample": samples, "sample_annotation": anns})
    t = NuScenesTables(tmp_path, "v1.0-mini")
    v = {a["token"]: t.box_velocity(a) for a in t.table("sample_annotation")}
    np.testing.assert_allclose(v["a0"], [2.0, 0.0, 0.0])      # forward difference over 1.0 s <= 1.5 s
    assert np.isnan(v["a1"]).all()                            # centred over 3.5 s > 2 x 1.5 s
    np.testing.assert_allclose(v["a2"], [6.0 / 3.0, 0.0, 0.0])  # centred over 3.0 s: allowed
    np.testing.assert_allclose(v["a3"], [2.0, 0.0, 0.0])      # backward over 0.5 s
    assert np.isnan(v["lonely"]).all()
