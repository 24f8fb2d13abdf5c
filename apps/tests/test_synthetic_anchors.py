"""The shipped synthetic anchor configs give the synthetic world's road users positive anchors.

An anchor is a positive when its BEV IoU with a ground-truth box reaches the class's
``matched_threshold`` (a negative below ``unmatched_threshold``); a box with no anchor at the
threshold trains only through the assigner's forced best match. With a 1.28 m anchor grid (an 8x
backbone on 0.16 m voxels, BEV output at the backbone's resolution) 65 % of the world's cars, 93 % of
its pedestrians and 86 % of its cyclists had no positive anchor at all, and a typical pedestrian's
best anchor (BEV IoU 0.17) sat below the negative threshold — a suspect for SECOND's weak
Pedestrian/Cyclist AP on this world (not yet shown to be the cause: see below). The oracle here is
brute force: the BEV IoU of every box with every anchor of the head's map, boxes taken straight from
the scene sampler (no labelling, no assigner code).

Not fixed in the shipped configs yet: upsampling the BEV output 2x (0.64 m anchors, +20 % step time)
or 4x (0.32 m, +85 %) gave SECOND 0.73 and 2.48 Car moderate 3D AP after a 600-step schedule against
today's 0.52 (BEV 3.27 and 10.44 against 3.45; Pedestrian and Cyclist 0 in all three), about the same
AP per CPU second, so the change waits for the learning curves (issue 16) to show whether it raises
the plateau. The test is a strict xfail: it fails loudly once a config fixes the grid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from apro3d.app.experiment import load_config
from apro3d.box_ops import iou_bev
from apro3d.datasets3d.synthetic.scene import sample_scene
from apro3d.voxel_backbones.anchor_generator import AnchorGenerator

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "synthetic"
ANCHOR_CONFIGS = ["second", "apro3d", "parta2", "parta2_rfe"]


def _scene_boxes(n_scenes: int, point_cloud_range) -> dict[str, np.ndarray]:
    """LiDAR-frame boxes per KITTI class of ``n_scenes`` scenes, centres inside the range's BEV."""
    x0, y0, _, x1, y1, _ = point_cloud_range
    out: dict[str, list] = {}
    for index in range(n_scenes):
        rng = np.random.default_rng(np.random.SeedSequence([0, index]))
        scene = sample_scene(rng)
        inv = np.linalg.inv(scene.default_sensor_pose())
        yaw = np.arctan2(inv[1, 0], inv[0, 0])
        for obj in scene.objects:
            if obj.label is None:
                continue
            box = np.asarray(obj.box, dtype=np.float64).copy()
            box[:3] = inv[:3, :3] @ box[:3] + inv[:3, 3]
            box[6] += yaw
            if x0 <= box[0] < x1 and y0 <= box[1] < y1:
                out.setdefault(obj.label, []).append(box)
    return {k: np.asarray(v, dtype=np.float32) for k, v in out.items()}


_XFAIL = pytest.mark.xfail(
    strict=True, raises=AssertionError,
    reason="the synthetic configs' 1.28 m anchor grid: measured on 40 scenes, 35 % of cars, 9 % of pedestrians "
           "and 20 % of cyclists have a positive anchor; median best IoU 0.53 / 0.18 / 0.24 (module docstring)")
#: the BEV output upsampled 4x (0.32 m anchors): 86 % / 94 % / 100 %, median best IoU 0.78 / 0.60 / 0.70
FINE_GRID = ("model.rpn.bev.upsample_strides=[4,8]", "model.rpn.head.feature_map_stride=2")


@pytest.mark.parametrize(("name", "overrides"), [
    *[pytest.param(n, (), marks=_XFAIL, id=n) for n in ANCHOR_CONFIGS],
    pytest.param("second", FINE_GRID, id="second-bev-x4"),
])
def test_synthetic_anchors_match_the_worlds_objects(name, overrides):
    rpn = load_config(CONFIGS / f"{name}.yaml", list(overrides)).model.rpn
    nx, ny, _ = rpn.voxelizer.grid_size
    stride = rpn.head.feature_map_stride
    boxes = _scene_boxes(40, rpn.voxelizer.point_cloud_range)
    report = {}
    for cls in rpn.head.classes:
        gt = boxes.get(cls.name)
        assert gt is not None and len(gt) >= 15, f"{cls.name}: too few boxes in 40 scenes"
        anchors = AnchorGenerator(rpn.voxelizer.point_cloud_range, (cls,)).generate(ny // stride, nx // stride)
        iou = iou_bev(gt, anchors.reshape(-1, 7).numpy())
        best = iou.max(axis=1)
        with_positive = float(np.mean((iou >= cls.matched_threshold).any(axis=1)))
        report[cls.name] = (len(gt), with_positive, float(np.median(best)))
    msg = f"{name}: (boxes, share with a positive anchor, median best IoU) per class: {report}"
    car = report["Car"]
    assert car[1] >= 0.8, msg
    for cls in rpn.head.classes:
        # a typical box's best anchor is not a negative by IoU
        assert report[cls.name][2] >= cls.unmatched_threshold, msg
