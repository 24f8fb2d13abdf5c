"""Part-A² learns: with its own RoI-aware head it overfits 2 synthetic frames, and the ROI Feature Encoder
refines the proposals of its U-Net RPN.

A reduced but real configuration so that it runs on a CPU in minutes: a 25.6 m x 25.6 m range at
0.2 m x 0.2 m x 0.1 m voxels (the full U-Net, 40 z-voxels), a slim BEV backbone, a 4^3 RoI-aware grid with
32 sparse-conv channels and 64-wide FC layers (instead of 12^3, 128 and 256), 32 ROIs per frame.
BatchNorm momentum is raised to 0.5 because a few dozen steps are too few for the default to bring the
running statistics (used in eval mode) near the training batches'.

* ``test_parta2_overfits_two_frames``: after 40 joint steps, every GT car of the two frames has a
  final (refined, NMS-ed) detection at BEV IoU >= 0.7.
* ``test_rfe_refines_parta2_proposals``: the RPN is trained briefly (so that its proposals are rough),
  then frozen; the RFE, pooling the decoder maps ``up_x4`` / ``up_x3`` / ``up_x1``, is trained on its
  proposals. On the same frames (eval mode) the refined boxes overlap their cars better than the
  proposals they came from (mean 3D IoU). On two frames this measures that the refiner learns to
  correct the RPN's boxes, not that it generalises (``test_two_stage_learning`` has the held-out test).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

pytest.importorskip("spconv")

from apro3d.app.architectures import ARCHITECTURES  # noqa: E402
from apro3d.app.experiment import ModelConfig, build_model  # noqa: E402
from apro3d.box_ops import iou_3d, iou_3d_aligned, iou_bev  # noqa: E402
from apro3d.box_ops.structures import GroundTruth  # noqa: E402
from apro3d.datasets3d.synthetic.dataset import generate_frame  # noqa: E402
from apro3d.datasets3d.synthetic.scene import SceneConfig  # noqa: E402
from apro3d.roi_refiners import PoolSource, RoiFeatureEncoderConfig, RoiTargetConfig  # noqa: E402
from apro3d.roi_refiners.parta2_head import PARTA2_TARGETS, PartA2FCHeadConfig  # noqa: E402
from apro3d.voxel_backbones.base_bev_backbone import BEVBackboneConfig  # noqa: E402
from apro3d.voxel_backbones.parta2 import PARTA2_SYNTHETIC, PartA2RPN  # noqa: E402
from apro3d.voxel_backbones.proposal_layer import NMSConfig, ProposalConfig  # noqa: E402

CLASSES = ("Car", "Pedestrian", "Cyclist")
RANGE = (0.0, -12.8, -3.0, 25.6, 12.8, 1.0)


def _frames():
    scene = SceneConfig(cars=(3, 4), pedestrians=(0, 0), cyclists=(0, 0), trailers=(0, 0), poles=(0, 0),
                        bushes=(0, 0), outside_fraction=0.0, focus_region=(2.0, -12.0, 24.0, 12.0))
    pts, boxes, labels = [], [], []
    for b in range(2):
        f = generate_frame(3, b, scene)
        p = f.points
        lo, hi = np.array(RANGE[:3]), np.array(RANGE[3:])
        # without the ground (z < -1.6 m: 80 % of the points) the sparse convs have a quarter of the voxels
        p = p[((p[:, :3] > lo) & (p[:, :3] < hi)).all(1) & (p[:, 2] > -1.6)]
        pts.append(np.concatenate([np.full((len(p), 1), b, np.float32), p], 1))
        names = f.labels.labels.type
        ok = np.isin(names, CLASSES) & np.isfinite(f.labels.boxes).all(1)
        bx = f.labels.boxes[ok]
        inside = (bx[:, 0] > RANGE[0]) & (bx[:, 0] < RANGE[3]) & (bx[:, 1] > RANGE[1]) & (bx[:, 1] < RANGE[4])
        boxes.append(torch.from_numpy(bx[inside]).float())
        labels.append(torch.tensor([CLASSES.index(n) for n in names[ok][inside]]))
    m = max(len(b) for b in boxes)
    gt = GroundTruth(torch.zeros(2, m, 7), torch.zeros(2, m, dtype=torch.int64), torch.zeros(2, m, dtype=torch.bool))
    for b in range(2):
        n = len(boxes[b])
        gt.boxes[b, :n], gt.labels[b, :n], gt.valid[b, :n] = boxes[b], labels[b], True
    return torch.from_numpy(np.concatenate(pts)), gt


def _rpn_config():
    return dataclasses.replace(
        PARTA2_SYNTHETIC,
        voxelizer=dataclasses.replace(PARTA2_SYNTHETIC.voxelizer, point_cloud_range=RANGE, voxel_size=(0.2, 0.2, 0.1)),
        bev=BEVBackboneConfig(layer_nums=(1, 1), num_filters=(32, 64), upsample_strides=(1, 2),
                              num_upsample_filters=(64, 64)),
        proposals=ProposalConfig(train=NMSConfig(2048, 64, 0.8), test=NMSConfig(1024, 32, 0.7)),
    )


def _build(architecture: str, refiner):
    assert architecture in ARCHITECTURES
    det = build_model(ModelConfig(architecture=architecture, rpn=_rpn_config(), refiner=refiner))
    for m in det.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = 0.5
    return det


def _train(det, params, points, gt, steps, lr):
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    det.train()
    first = last = None
    for _ in range(steps):
        out = det(points, 2, gt)
        opt.zero_grad()
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], 10.0)
        opt.step()
        last = float(out.loss.detach())
        first = last if first is None else first
    return first, last


RFE_STEPS = 60
ROUGH_STEPS = 12  # joint steps after which the RPN's state is kept for the RFE test (rough proposals)
STEPS = 40


@pytest.fixture(scope="module")
def trained():
    """Part-A² with its own head trained jointly for ``STEPS`` steps on the two frames, and the RPN's
    state after ``ROUGH_STEPS`` of them."""
    torch.manual_seed(0)
    points, gt = _frames()
    head = PartA2FCHeadConfig(pool_size=4, num_features=32, shared_fc=(64, 64, 64), cls_fc=(64,), reg_fc=(64,),
                              dropout=0.0, targets=dataclasses.replace(PARTA2_TARGETS, rois_per_frame=32,
                                                                       add_gt_to_candidates=True))
    det = _build("parta2", head)
    first, rough = _train(det, det.parameters(), points, gt, ROUGH_STEPS, 3e-3)
    rough_rpn = {k: v.clone() for k, v in det.rpn.state_dict().items()}
    _, last = _train(det, det.parameters(), points, gt, STEPS - ROUGH_STEPS, 3e-3)
    return points, gt, det, rough_rpn, (first, rough, last)


@pytest.mark.slow
def test_parta2_overfits_two_frames(trained):
    points, gt, det, _, (first, _, last) = trained
    assert int(gt.valid.sum()) >= 6
    assert last < 0.3 * first, (first, last)
    dets = det.predict(points, 2)
    for b in range(2):
        g = gt.boxes[b][gt.valid[b]]
        assert len(dets[b]) > 0
        best = iou_bev(g, dets[b].boxes[:, :7]).max(1).values
        assert bool((best >= 0.7).all()), best  # recall 1.0 at BEV IoU 0.7


@pytest.mark.slow
def test_rfe_refines_parta2_proposals(trained):
    points, gt, _, rough_rpn, _ = trained
    torch.manual_seed(0)
    rfe = RoiFeatureEncoderConfig(
        sources=(PoolSource("up_x4", 64, 16), PoolSource("up_x3", 64, 32), PoolSource("up_x1", 16, 128)),
        attention_dim=32, hidden_dim=64, repetitions=1, shared_fc=(64, 64), cls_fc=(64,), reg_fc=(64,),
        dropout=0.0, max_drop_path=0.0, auxiliary=None,
        targets=RoiTargetConfig(rois_per_frame=32, bg_iou=0.25, add_gt_to_candidates=True))
    det = _build("parta2_rfe", rfe)
    # the RPN after a short joint run (rough proposals), frozen: eval mode, no gradient; its output in
    # eval mode is deterministic, so it is computed once
    det.rpn.load_state_dict(rough_rpn)
    det.rpn.eval().requires_grad_(False)
    with torch.no_grad():
        rpn_out = det.rpn(points, 2)
    det.refiner.train()
    opt = torch.optim.AdamW(det.refiner.parameters(), lr=5e-3, weight_decay=0.0)
    for _ in range(RFE_STEPS):
        out = det.refiner(rpn_out, gt)
        loss = sum(out.losses.values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    det.refiner.eval()
    with torch.no_grad():
        refined = det.refiner(rpn_out)
    props = rpn_out.proposals
    iou_props, iou_refined = [], []
    for b in range(2):
        v = props.valid[b]
        g = gt.boxes[b][gt.valid[b]]
        best, arg = iou_3d(props.boxes[b][v][:, :7], g).max(1)
        matched = best > 0.3  # proposals that found an object
        iou_props += best[matched].tolist()
        iou_refined += iou_3d_aligned(refined.boxes[b][v][matched], g[arg[matched]]).tolist()
    assert len(iou_props) >= 6, "the RPN found too few objects to judge the refinement"
    assert np.mean(iou_refined) > np.mean(iou_props) + 0.02, (np.mean(iou_refined), np.mean(iou_props))


def test_rfe_on_parta2_mismatch_fails_at_build_time():
    """The RFE's sources are checked against the U-Net RPN's declared maps when the detector is built."""
    from pathlib import Path

    from apro3d.app.experiment import load_config

    root = Path(__file__).resolve().parents[1] / "configs"
    offered = PartA2RPN(_rpn_config())  # the maps and strides do not depend on the grid
    for name in ("kitti/parta2_rfe.yaml", "synthetic/parta2_rfe.yaml"):
        cfg = load_config(root / name, [])
        # the defaults: the decoder's stride-8, stride-4 and stride-1 maps
        assert [(s.name, s.channels) for s in cfg.model.refiner.sources] == [("up_x4", 64), ("up_x3", 64),
                                                                               ("up_x1", 16)]
        assert [offered.feature_strides[s.name] for s in cfg.model.refiner.sources] == [8, 4, 1]
        assert cfg.model.refiner.auxiliary is None
    base = RoiFeatureEncoderConfig(auxiliary=None)
    wrong_channels = dataclasses.replace(base, sources=(PoolSource("up_x4", 64, 8), PoolSource("up_x2", 64, 8)))
    with pytest.raises(ValueError, match=r"'up_x2' with 64 channels; the RPN offers 32"):
        build_model(ModelConfig(architecture="parta2_rfe", rpn=_rpn_config(), refiner=wrong_channels))
    unknown = dataclasses.replace(base, sources=(PoolSource("x_conv5", 64, 8),))
    with pytest.raises(ValueError, match=r"'x_conv5'.*the RPN offers \{.*'up_x1': 16"):
        build_model(ModelConfig(architecture="parta2_rfe", rpn=_rpn_config(), refiner=unknown))
    # the native head needs the part map, which only the Part-A² RPN offers
    from apro3d.app.two_stage import TwoStageDetector
    from apro3d.roi_refiners.parta2_head import PartA2FCHead
    from apro3d.voxel_backbones.second import SECONDRPN

    second = SECONDRPN(_rpn_config_second())
    with pytest.raises(ValueError, match="'up_x1'"):
        TwoStageDetector(second, PartA2FCHead(PartA2FCHeadConfig(pool_size=2, num_features=8, shared_fc=(8,),
                                                                 cls_fc=(8,), reg_fc=(8,))))


def _rpn_config_second():
    from apro3d.voxel_backbones.second import SECONDConfig

    c = _rpn_config()
    return SECONDConfig(voxelizer=c.voxelizer, head=c.head, bev=c.bev, proposals=c.proposals)
