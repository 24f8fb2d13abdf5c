"""End to end on a synthetic nuScenes-layout dataset: tables → multi-sweep frames → submission → metric.

Oracles: the generator's ground truth (which object each ray hit, each object's true velocity) and
the metric's definition (perfect predictions score 1).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from apro3d.box_ops.testing import reference_points_in_boxes_mask
from apro3d.datasets3d.nuscenes import (
    CVPR_2019,
    DetectionConfig,
    NuScenesDataset,
    detections_to_global,
    evaluate,
    ground_truth_from_tables,
    write_submission,
)
from apro3d.datasets3d.nuscenes.synthetic import generate_nuscenes

SWEEPS_BETWEEN = 3


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return generate_nuscenes(tmp_path_factory.mktemp("nusc"), scenes=2, keyframes=3,
                             sweeps_between=SWEEPS_BETWEEN, seed=0)


def _frames(synthetic, split, **kw):
    ds = NuScenesDataset(synthetic.root, "v1.0-mini", split, sweeps=10, **kw)
    return ds, [ds[i] for i in range(len(ds))]


@pytest.mark.parametrize("split", ["mini_train", "mini_val"])
def test_sweeps_are_moved_into_the_keyframe_frame(synthetic, split):
    ds, frames = _frames(synthetic, split, drop_empty_boxes=False)
    assert len(frames) == 3
    assert [f.meta["num_scans"] for f in frames] == [SWEEPS_BETWEEN + 1, 2 * SWEEPS_BETWEEN + 2, 10]
    t = ds.tables
    checked = {"static": 0, "moving": 0}
    unshifted = []   # moving objects' old points tested against their key-frame box instead
    for f in frames:
        scene = f.meta["scene_name"]
        obj_of = {tok: oi for oi, tok in synthetic.instances[scene].items()}
        box_of = {}
        for i, ann_token in enumerate(f.annotations["tokens"]):
            inst = t.get("sample_annotation", ann_token)["instance_token"]
            box_of[obj_of[inst]] = f.boxes[i].astype(np.float64)
        sd, start = t.get("sample_data", f.meta["lidar_token"]), 0
        for k in range(f.meta["num_scans"]):
            hits = synthetic.hit_ids[sd["token"]]
            scan = f.points[start:start + hits.size]
            lag = k * 0.05
            np.testing.assert_allclose(scan[:, 4], lag, atol=1e-6)
            for oi, b in box_of.items():
                mine = hits == oi
                if mine.sum() < 5:
                    continue
                moved = b.copy()
                moved[:2] -= b[7:9] * lag          # where the object was `lag` seconds earlier
                inside = reference_points_in_boxes_mask(scan[mine], moved[None], extra=0.2)[:, 0]
                assert inside.mean() > 0.98, (k, oi, inside.mean())
                speed = np.hypot(*b[7:9])
                checked["moving" if speed > 0 else "static"] += 1
                if speed * lag > 0.5:
                    unshifted.append(reference_points_in_boxes_mask(scan[mine], b[None], extra=0.2)[:, 0])
            start += hits.size
            if k + 1 < f.meta["num_scans"]:
                sd = t.get("sample_data", sd["prev"])
        assert start == f.points.shape[0]          # every point accounted for, in prev-chain order
    assert checked["static"] > 20 and checked["moving"] > 5
    # negative control: without the motion they would not fit (so the check above can fail)
    assert np.concatenate(unshifted).mean() < 0.85


def test_velocities_are_the_true_ones_in_the_lidar_frame(synthetic):
    _, frames = _frames(synthetic, "mini_train")
    ds, _ = _frames(synthetic, "mini_train")
    n = 0
    for f in frames:
        rot = np.linalg.inv(f.meta["ego_to_global"] @ f.meta["lidar_to_ego"])[:3, :3]
        for i, ann_token in enumerate(f.annotations["tokens"]):
            inst = ds.tables.get("sample_annotation", ann_token)["instance_token"]
            expected = rot @ synthetic.velocities[inst]
            np.testing.assert_allclose(f.boxes[i, 7:9], expected[:2], atol=1e-4)
            n += 1
        assert f.annotations["velocity_valid"].all()
    assert n > 10 and any(np.any(f.boxes[:, 7:9] != 0) for f in frames)


def test_training_split_drops_boxes_without_points_and_cbgs(synthetic):
    _, frames = _frames(synthetic, "mini_train")
    _, all_frames = _frames(synthetic, "mini_train", drop_empty_boxes=False)
    for f, g in zip(frames, all_frames, strict=True):
        assert np.all(f.annotations["num_lidar_pts"] > 0)
        assert f.num_boxes == int(np.sum(g.annotations["num_lidar_pts"] > 0))
    balanced = NuScenesDataset(synthetic.root, "v1.0-mini", "mini_train", sweeps=1, cbgs=True, seed=3)
    assert len(balanced) > 0 and set(balanced.indices) <= {0, 1, 2}


def _perfect_submission(synthetic, tmp_path):
    results = {}
    for split in ("mini_train", "mini_val"):
        _, frames = _frames(synthetic, split, drop_empty_boxes=True)
        for f in frames:
            results[f.frame_id] = detections_to_global(
                f.frame_id, f.boxes, np.full(f.num_boxes, 0.9), list(f.names), f.meta["lidar_to_ego"],
                f.meta["ego_to_global"], attributes=list(f.annotations["attributes"]))
    path = tmp_path / "submission.json"
    write_submission(path, results)
    return path


def test_perfect_predictions_score_one(synthetic, tmp_path):
    path = _perfect_submission(synthetic, tmp_path)
    submission = json.loads(path.read_text())
    ds = NuScenesDataset(synthetic.root, "v1.0-mini", "mini_val", sweeps=1)
    gt = ground_truth_from_tables(ds.tables, ds.sample_tokens)
    preds = {tok: submission["results"][tok] for tok in ds.sample_tokens}
    # the writer's global boxes are the annotations (LiDAR frame and back)
    for tok in ds.sample_tokens:
        kept = [b for b in gt["results"][tok] if b["num_pts"] > 0]
        assert len(kept) == len(preds[tok])
        for g, p in zip(kept, preds[tok], strict=True):
            np.testing.assert_allclose(p["translation"], g["translation"], atol=1e-3)
            np.testing.assert_allclose(p["size"], g["size"], atol=1e-5)
            np.testing.assert_allclose(np.abs(np.dot(p["rotation"], g["rotation"])), 1.0, atol=1e-6)
            np.testing.assert_allclose(p["velocity"], g["velocity"], atol=1e-4)
    ranges = CVPR_2019.class_range
    present = {b["detection_name"] for boxes in gt["results"].values() for b in boxes  # evaluated GT
               if b["num_pts"] > 0 and np.hypot(*b["ego_translation"][:2]) < ranges[b["detection_name"]]}
    assert {"car", "pedestrian"} <= present
    config = DetectionConfig(class_range={c: r for c, r in CVPR_2019.class_range.items() if c in present})
    m = evaluate(gt, preds, config=config)
    assert m["mean_ap"] == pytest.approx(1.0, abs=1e-9)
    for err in m["tp_errors"].values():
        assert err == pytest.approx(0.0, abs=1e-3)
    assert m["nd_score"] == pytest.approx(1.0, abs=1e-3)
    # the official 10-class mean counts the absent classes as 0
    assert evaluate(gt, preds)["mean_ap"] == pytest.approx(len(present) / 10, abs=1e-9)


def test_cli_from_dataset_root(synthetic, tmp_path):
    path = _perfect_submission(synthetic, tmp_path)
    sub = json.loads(path.read_text())
    ds = NuScenesDataset(synthetic.root, "v1.0-mini", "mini_train", sweeps=1)
    sub["results"] = {tok: sub["results"][tok] for tok in ds.sample_tokens}
    path.write_text(json.dumps(sub))
    out = tmp_path / "metrics.json"
    r = subprocess.run([sys.executable, "-m", "apro3d.datasets3d.nuscenes.eval",
                        "--root", str(synthetic.root), "--version", "v1.0-mini", "--split", "mini_train",
                        str(path), "--json", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    metrics = json.loads(out.read_text())
    gt = ground_truth_from_tables(ds.tables, ds.sample_tokens)
    assert metrics["mean_ap"] == pytest.approx(evaluate(gt, sub)["mean_ap"], abs=1e-12)
    assert metrics["mean_dist_aps"]["car"] == pytest.approx(1.0, abs=1e-9)
