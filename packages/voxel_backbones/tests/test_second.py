"""SECOND as an RPN (the contract every RPN implementation must meet) and as a single-stage detector."""

from __future__ import annotations

import dataclasses
import io

import pytest
import torch

from apro3d.box_ops import iou_bev
from apro3d.box_ops.structures import RPN, Detections, GroundTruth, PointFeatures, Proposals, RPNOutput
from apro3d.voxel_backbones.post_processing import DetectionPostProcessor, PostProcessConfig
from apro3d.voxel_backbones.proposal_layer import NMSConfig, ProposalConfig, ProposalLayer
from apro3d.voxel_backbones.second import SECONDRPN, SECONDConfig
from apro3d.voxel_backbones.second_detector import SECONDDetector


class RPNContract:
    """What any ``RPN`` must do. Subclasses provide ``make_rpn()`` and ``make_batch()``
    (points, batch_size, gt with at least one box that can be matched)."""

    def make_rpn(self):
        raise NotImplementedError

    def make_batch(self):
        raise NotImplementedError

    def test_typed_point_batch_equals_the_packed_points(self):
        from apro3d.box_ops.structures import PointBatch

        points, b, gt = self.make_batch()
        typed = PointBatch.from_packed(points, b)
        assert typed.batch_index.dtype == torch.int64 and torch.equal(typed.packed(), points)
        for train in (False, True):
            rpn = self.make_rpn().train(train)
            torch.manual_seed(3)
            a = rpn(points, b, gt if train else None)
            torch.manual_seed(3)
            z = rpn(typed, gt=gt if train else None)
            assert torch.equal(a.proposals.boxes, z.proposals.boxes)
            assert torch.equal(a.proposals.valid, z.proposals.valid)
            assert a.losses.keys() == z.losses.keys() and all(torch.equal(a.losses[k], z.losses[k]) for k in a.losses)
        dets = self.make_rpn().predict(typed)
        assert len(dets) == b
        with pytest.raises(ValueError, match="batch_size: expected None or the PointBatch's 2, got 3"):
            self.make_rpn()(typed, 3)
        with pytest.raises(ValueError, match="batch_size: expected the number of frames"):
            self.make_rpn()(points)

    def test_is_an_rpn_with_declared_features(self):
        rpn = self.make_rpn().eval()
        assert isinstance(rpn, RPN)
        points, b, _ = self.make_batch()
        with torch.no_grad():
            out = rpn(points, b)
        assert isinstance(out, RPNOutput) and isinstance(out.proposals, Proposals)
        assert out.losses == {}
        assert set(out.features) == set(rpn.feature_channels)
        for name, f in out.features.items():
            assert isinstance(f, PointFeatures)
            assert f.channels == rpn.feature_channels[name]
            assert f.batch_index.min() >= 0 and f.batch_index.max() < b
        assert out.proposals.batch_size == b

    def test_losses_with_ground_truth_and_gradients_reach_every_parameter(self):
        rpn = self.make_rpn().train()
        points, b, gt = self.make_batch()
        out = rpn(points, b, gt)
        assert out.losses and all(v.ndim == 0 and torch.isfinite(v) for v in out.losses.values())
        sum(out.losses.values()).backward()
        no_grad = [n for n, p in rpn.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
        assert no_grad == []

    def test_feature_gradients_flow_to_the_backbone(self):
        rpn = self.make_rpn().train()
        points, b, _ = self.make_batch()
        out = rpn(points, b)
        name = sorted(out.features)[-1]
        out.features[name].features.sum().backward()
        assert any(p.grad is not None and torch.any(p.grad != 0) for p in rpn.parameters())

    def test_predict_gives_detections_per_frame_and_keeps_the_mode(self):
        rpn = self.make_rpn().train()
        points, b, _ = self.make_batch()
        dets = rpn.predict(points, b)
        assert rpn.training  # restored
        assert isinstance(dets, list) and len(dets) == b
        for d in dets:
            assert isinstance(d, Detections)
            n = d.boxes.shape[0]
            assert d.boxes.ndim == 2 and d.boxes.shape[1] >= 7 and d.scores.shape == (n,) and d.labels.shape == (n,)
            assert bool(((d.scores >= 0) & (d.scores <= 1)).all())
            assert bool(((d.labels >= 0) & (d.labels < len(self.config.class_names))).all())

    def test_state_dict_round_trip(self):
        a = self.make_rpn().eval()
        buf = io.BytesIO()
        torch.save(a.state_dict(), buf)
        buf.seek(0)
        b = self.make_rpn().eval()
        b.load_state_dict(torch.load(buf, weights_only=True))
        points, bs, _ = self.make_batch()
        with torch.no_grad():
            pa, pb = a(points, bs).proposals, b(points, bs).proposals
        torch.testing.assert_close(pa.boxes, pb.boxes)
        assert torch.equal(pa.valid, pb.valid)

    def test_frame_order_does_not_matter(self):
        rpn = self.make_rpn().eval()
        points, b, _ = self.make_batch()
        if b < 2:
            pytest.skip("needs two frames")
        swapped = points.clone()
        swapped[:, 0] = (b - 1) - points[:, 0]
        with torch.no_grad():
            p, q = rpn(points, b).proposals, rpn(swapped, b).proposals
        for i in range(b):
            j = b - 1 - i
            torch.testing.assert_close(p.boxes[i][p.valid[i]], q.boxes[j][q.valid[j]], atol=1e-4, rtol=1e-4)


class TestSECONDRPNContract(RPNContract):
    @pytest.fixture(autouse=True)
    def _setup(self, make_tiny_config, make_points):
        self.config = make_tiny_config()
        self.make_points = make_points

    def make_rpn(self):
        torch.manual_seed(0)
        return SECONDRPN(self.config)

    def make_batch(self):
        points = self.make_points(400, 2, torch.Generator().manual_seed(5))
        anchors, _ = SECONDRPN(self.config).dense_head.anchors(torch.device("cpu"), torch.float32)
        car = anchors[(3 * 8 + 4) * 6]  # a Car anchor: IoU 1 with this box, so every loss term is live
        ped = anchors[(5 * 8 + 2) * 6 + 2]
        boxes = torch.zeros(2, 2, 7)
        boxes[0, 0], boxes[1, 0], boxes[1, 1] = car, ped, car + torch.tensor([0.1, 0.1, 0, 0, 0, 0, 0.2])
        gt = GroundTruth(boxes=boxes, labels=torch.tensor([[0, 0], [1, 0]]),
                         valid=torch.tensor([[True, False], [True, True]]))
        return points, 2, gt


def test_rpn_predict_equals_the_single_stage_detector(make_tiny_config, make_points):
    cfg = make_tiny_config()
    # untrained scores sit near sigmoid(bias) ~ 0.01: keep every box so that there is something to compare
    cfg = dataclasses.replace(cfg, post_processing=dataclasses.replace(cfg.post_processing, score_threshold=0.0))
    torch.manual_seed(3)
    det = SECONDDetector(cfg).eval()
    pts = make_points(400, 2, torch.Generator().manual_seed(2))
    with torch.no_grad():
        ref = det(pts, 2).detections
    got = det.rpn.predict(pts, 2)
    assert any(len(d.scores) for d in ref)
    for r, g in zip(ref, got, strict=True):
        torch.testing.assert_close(g.boxes, r.boxes)
        torch.testing.assert_close(g.scores, r.scores)
        assert torch.equal(g.labels, r.labels)


def test_proposal_counts_follow_train_and_eval_settings(make_tiny_config, make_points):
    cfg = make_tiny_config(proposals=ProposalConfig(train=NMSConfig(300, 40, 0.8), test=NMSConfig(100, 7, 0.7)))
    rpn = SECONDRPN(cfg)
    pts = make_points(300, 2, torch.Generator().manual_seed(1))
    assert rpn.train()(pts, 2).proposals.boxes.shape == (2, 40, 7)
    with torch.no_grad():
        p = rpn.eval()(pts, 2).proposals
    assert p.boxes.shape == (2, 7, 7) and bool(p.valid.all())
    assert bool((p.scores[:, :-1] >= p.scores[:, 1:]).all())


def test_preset_nms_settings():
    cfg = ProposalConfig()
    assert (cfg.train.pre_max_size, cfg.train.post_max_size, cfg.train.iou_threshold) == (9000, 512, 0.8)
    assert (cfg.test.pre_max_size, cfg.test.post_max_size, cfg.test.iou_threshold) == (1024, 100, 0.7)
    post = PostProcessConfig()
    assert post.score_threshold == 0.1 and post.nms.iou_threshold == 0.01


def test_proposal_layer_by_hand():
    # three boxes, the first two overlapping at IoU 0.9 (1.8 / 2.0 wide... see below), the third apart
    boxes = torch.tensor([[[0.0, 0, 0, 2, 2, 1, 0], [0.1, 0, 0, 2, 2, 1, 0], [5.0, 5, 0, 2, 2, 1, 0]]])
    logits = torch.tensor([[[2.0, -5.0], [-5.0, 3.0], [0.0, -1.0]]])
    layer = ProposalLayer(ProposalConfig(train=NMSConfig(10, 4, 0.8), test=NMSConfig(10, 4, 0.95))).eval()
    p = layer(boxes, logits)
    # IoU(0, 1) = 1.9 * 2 / (8 - 3.8) = 0.905 <= 0.95: both kept in eval, best (box 1, class 1) first
    assert p.valid.tolist() == [[True, True, True, False]]
    assert p.labels[0, :3].tolist() == [1, 0, 0]
    torch.testing.assert_close(p.scores[0, :3], torch.sigmoid(torch.tensor([3.0, 2.0, 0.0])))
    p = layer.train()(boxes, logits)
    assert p.valid.tolist() == [[True, True, False, False]]  # at 0.8 box 0 is suppressed by box 1
    torch.testing.assert_close(p.boxes[0, 1], boxes[0, 2])


def test_detector_eval_detections_obey_threshold_and_nms(make_tiny_config, make_points):
    cfg = make_tiny_config(post_processing=PostProcessConfig(score_threshold=0.005, nms=NMSConfig(500, 50, 0.1)))
    det = SECONDDetector(cfg).eval()
    pts = make_points(300, 2, torch.Generator().manual_seed(2))
    with torch.no_grad():
        out = det(pts, 2)
    assert len(out.detections) == 2 and out.losses == {}
    for d in out.detections:
        assert len(d) > 1
        assert bool((d.scores >= 0.005).all())
        assert bool((d.scores[:-1] >= d.scores[1:]).all())
        iou = iou_bev(d.boxes, d.boxes)
        assert float((iou - torch.eye(len(d))).max()) <= 0.1 + 1e-6
        assert int(d.labels.min()) >= 0 and int(d.labels.max()) < 3


def test_detector_postprocessor_by_hand():
    boxes = torch.tensor([[[0.0, 0, 0, 2, 2, 1, 0], [0.1, 0, 0, 2, 2, 1, 0], [5.0, 5, 0, 2, 2, 1, 0],
                           [9.0, 9, 0, 2, 2, 1, 0]]])
    logits = torch.logit(torch.tensor([[[0.9, 0.1], [0.2, 0.8], [0.05, 0.3], [0.09, 0.02]]]))
    d = DetectionPostProcessor(PostProcessConfig(score_threshold=0.1, nms=NMSConfig(10, 10, 0.01)))(boxes, logits)[0]
    # box 3 is under the threshold; box 1 is suppressed by box 0; box 2 survives with class 1
    torch.testing.assert_close(d.scores, torch.tensor([0.9, 0.3]))
    assert d.labels.tolist() == [0, 1]
    torch.testing.assert_close(d.boxes, boxes[0, [0, 2]])


def test_detector_training_returns_losses_only(make_tiny_config, make_points):
    det = SECONDDetector(make_tiny_config()).train()
    pts = make_points(200, 1, torch.Generator().manual_seed(3))
    gt = GroundTruth(boxes=torch.tensor([[[3.0, 0.0, -0.9, 3.9, 1.6, 1.56, 0.3]]]), labels=torch.tensor([[0]]),
                     valid=torch.tensor([[True]]))
    out = det(pts, 1, gt)
    assert out.detections is None and set(out.losses) == {"rpn_cls", "rpn_loc", "rpn_dir"}


def test_empty_frame_in_batch(make_tiny_config, make_points):
    rpn = SECONDRPN(make_tiny_config()).eval()
    pts = make_points(200, 1, torch.Generator().manual_seed(4))  # frame 0 only; frame 1 has no points
    with torch.no_grad():
        out = rpn(pts, 2)
    assert int((out.features["x_conv1"].batch_index == 1).sum()) == 0
    assert out.proposals.boxes.shape[0] == 2


def test_input_errors(make_tiny_config, make_points, tiny_range):
    rpn = SECONDRPN(make_tiny_config()).eval()
    pts = make_points(50, 1, torch.Generator().manual_seed(0))
    gt = GroundTruth(boxes=torch.zeros(2, 1, 7), labels=torch.zeros(2, 1, dtype=torch.int64),
                     valid=torch.zeros(2, 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="gt: expected 1 frames"):
        rpn(pts, 1, gt)
    far = pts.clone()
    far[:, 1] += 100.0
    with pytest.raises(ValueError, match="no point of the batch lies inside point_cloud_range"):
        rpn(far, 1)


def test_config_errors(make_tiny_config):
    cfg = make_tiny_config()
    with pytest.raises(ValueError, match="backbone_3d: expected one of"):
        dataclasses.replace(cfg, backbone_3d="UNet")
    with pytest.raises(ValueError, match="at least 16 voxels along z"):
        dataclasses.replace(cfg, voxelizer=dataclasses.replace(cfg.voxelizer, voxel_size=(0.1, 0.1, 0.4)))
    with pytest.raises(ValueError, match="divisible by 16"):
        dataclasses.replace(cfg, voxelizer=dataclasses.replace(
            cfg.voxelizer, point_cloud_range=(0.0, -3.2, -3.0, 7.2, 3.2, 1.0)))
    assert isinstance(cfg, SECONDConfig)


def test_kitti_preset_end_to_end_on_a_real_frame(kitti_samples):
    import numpy as np

    from apro3d.voxel_backbones.presets import KITTI

    raw = np.fromfile(kitti_samples / "training" / "velodyne_reduced" / "000008.bin", dtype=np.float32)
    pts = torch.from_numpy(raw.reshape(-1, 4))
    pts = torch.cat([torch.zeros(len(pts), 1), pts], dim=1)
    torch.manual_seed(0)
    rpn = SECONDRPN(KITTI).eval()
    with torch.no_grad():
        out = rpn(pts, 1)
    assert out.proposals.boxes.shape == (1, 100, 7) and bool(out.proposals.valid.all())
    lo, hi = torch.tensor(KITTI.voxelizer.point_cloud_range[:3]), torch.tensor(KITTI.voxelizer.point_cloud_range[3:])
    vz = KITTI.voxelizer.voxel_size[2]
    for name, f in out.features.items():
        assert bool(((f.xyz[:, :2] >= lo[:2]) & (f.xyz[:, :2] <= hi[:2])).all()), name
        # OpenPCDet's sparse grid is nz + 1 voxels deep, so a coarse cell's centre can sit up to one
        # coarse cell above z_max (x_conv2: 1.1 m for z_max 1 m)
        assert bool((f.xyz[:, 2] >= lo[2]).all() & (f.xyz[:, 2] <= hi[2] + vz * f.stride).all()), name
    assert {k: f.channels for k, f in out.features.items()} == rpn.feature_channels
