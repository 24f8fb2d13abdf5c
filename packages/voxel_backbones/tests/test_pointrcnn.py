"""PointRCNN's RPN: OpenPCDet's listing key by key, input sampling (near/far rule, padding, eval
determinism), the SA / FP levels against brute-force grouping and interpolation, PointHeadBox targets
and losses by hand, the RPN contract, proposal and detection settings."""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np
import pytest
import torch

from apro3d.box_ops import PointResidualCoder
from apro3d.box_ops.structures import Detections, GroundTruth
from apro3d.box_ops.testing import reference_ball_query, reference_farthest_point_sample
from apro3d.voxel_backbones.point_head_box import PointHeadBox, PointHeadBoxConfig
from apro3d.voxel_backbones.pointnet2_msg import FeaturePropagation, PointNet2MSG, PointNet2MSGConfig, SetAbstractionMSG
from apro3d.voxel_backbones.pointrcnn import (
    PointRCNNConfig,
    PointRCNNRPN,
    PointSamplingConfig,
    pointrcnn_rpn_from_openpcdet,
    sample_frame_points,
)
from apro3d.voxel_backbones.proposal_layer import NMSConfig, ProposalConfig

from .test_second import RPNContract

LISTING = "openpcdet_pointrcnn_kitti_state_dict_shapes.txt"
RANGE = (0.0, -10.0, -3.0, 20.0, 10.0, 1.0)


def small_config(**kw) -> PointRCNNConfig:
    """The real layer widths, on 512 sampled points with small SA levels."""
    base = dict(
        point_cloud_range=RANGE,
        sampling=PointSamplingConfig(num_points_train=512, num_points_test=512),
        backbone=replace(PointNet2MSGConfig(), npoints=(128, 64, 32, 8)),
        proposals=ProposalConfig(train=NMSConfig(512, 40, 0.8), test=NMSConfig(512, 12, 0.85)),
    )
    base.update(kw)
    return PointRCNNConfig(**base)


def frame_points(n: int, b: int, g: torch.Generator, boxes=()) -> torch.Tensor:
    lo, hi = torch.tensor(RANGE[:3]), torch.tensor(RANGE[3:])
    xyz = lo + torch.rand(n, 3, generator=g) * (hi - lo) * 0.999
    parts = [xyz]
    for box in boxes:  # points inside each box, so that the head sees foreground
        local = (torch.rand(60, 3, generator=g) - 0.5) * torch.tensor(box[3:6]) * 0.9
        c, s = math.cos(box[6]), math.sin(box[6])
        parts.append(torch.stack([c * local[:, 0] - s * local[:, 1] + box[0],
                                  s * local[:, 0] + c * local[:, 1] + box[1], local[:, 2] + box[2]], 1))
    xyz = torch.cat(parts)
    return torch.cat([torch.full((len(xyz), 1), float(b)), xyz, torch.rand(len(xyz), 1, generator=g)], 1)


BOXES = [[(5.0, 2.0, -1.0, 3.9, 1.6, 1.56, 0.3)], [(8.0, -3.0, -0.9, 0.8, 0.6, 1.73, 1.0),
                                                   (12.0, 4.0, -1.0, 3.9, 1.6, 1.56, -0.5)]]


def batch():
    g = torch.Generator().manual_seed(0)
    points = torch.cat([frame_points(700, b, g, BOXES[b]) for b in range(2)])
    boxes = torch.zeros(2, 2, 7)
    boxes[0, 0] = torch.tensor(BOXES[0][0])
    boxes[1, :2] = torch.tensor(BOXES[1])
    gt = GroundTruth(boxes, torch.tensor([[0, 0], [1, 0]]), torch.tensor([[True, False], [True, True]]))
    return points, 2, gt


# ------------------------------------------------------------------------------------------------
# parameters and OpenPCDet's listing
# ------------------------------------------------------------------------------------------------

def _listing(reference_dir):
    shapes, sections = {}, {}
    for line in (reference_dir / LISTING).read_text().splitlines():
        m = re.match(r"## (\w+) \((\w+)\): (\d+) parameters", line)
        if m:
            sections[m.group(1)] = int(m.group(3))
        if line.startswith("#") or not line.strip():
            continue
        key, shape = line.split("\t")
        shapes[key] = tuple(int(v) for v in re.findall(r"\d+", shape))
    return shapes, sections


def test_parameter_counts_are_openpcdets(reference_dir):
    _, sections = _listing(reference_dir)
    rpn = PointRCNNRPN()
    n_backbone = sum(p.numel() for p in rpn.backbone_3d.parameters())
    n_head = sum(p.numel() for p in rpn.point_head.parameters())
    assert (n_backbone, n_head) == (3_007_632, 201_483)
    assert (sections["backbone_3d"], sections["point_head"]) == (n_backbone, n_head)
    # the whole model (with PointRCNNHead, from roi_refiners) is counted as built in
    # tests/test_parameter_counts.py: 4,038,819


def test_openpcdet_state_dict_loads_key_by_key(reference_dir):
    shapes, _ = _listing(reference_dir)
    g = torch.Generator().manual_seed(0)
    fake = {k: (torch.tensor(7) if k.endswith("num_batches_tracked") else torch.randn(s, generator=g))
            for k, s in shapes.items()}
    converted = pointrcnn_rpn_from_openpcdet(fake)
    assert not any(k.startswith("roi_head.") for k in converted)
    rpn = PointRCNNRPN()
    own = rpn.state_dict()
    assert set(converted) == set(own)
    for k, v in converted.items():
        assert tuple(own[k].shape) == tuple(v.shape), k
    rpn.load_state_dict(converted, strict=True)
    assert torch.equal(rpn.state_dict()["backbone_3d.FP_modules.3.mlp.0.weight"],
                       fake["backbone_3d.FP_modules.3.mlp.0.weight"])
    assert pointrcnn_rpn_from_openpcdet({"model_state": fake}).keys() == converted.keys()


def test_converter_rejects_other_models():
    with pytest.raises(ValueError, match="point_head"):
        pointrcnn_rpn_from_openpcdet({"backbone_3d.SA_modules.0.mlps.0.0.weight": torch.zeros(1)})


def test_config_validation():
    with pytest.raises(ValueError, match="num_points_test"):
        PointRCNNConfig(sampling=PointSamplingConfig(16384, 2048))
    with pytest.raises(ValueError, match="mean_sizes"):
        PointRCNNConfig(class_names=("Car",))
    with pytest.raises(ValueError, match="mlps"):
        PointNet2MSGConfig(mlps=PointNet2MSGConfig().mlps[:3])
    c = PointRCNNConfig()
    assert (c.box_size, c.num_point_features, c.class_names) == (7, 4, ("Car", "Pedestrian", "Cyclist"))
    assert (c.proposals.train.pre_max_size, c.proposals.train.post_max_size, c.proposals.train.iou_threshold) \
        == (9000, 512, 0.8)
    assert (c.proposals.test.pre_max_size, c.proposals.test.post_max_size, c.proposals.test.iou_threshold) \
        == (9000, 100, 0.85)
    assert c.sampling.num_points_train == c.sampling.num_points_test == 16384


# ------------------------------------------------------------------------------------------------
# input sampling
# ------------------------------------------------------------------------------------------------

def test_sampling_keeps_far_points_and_draws_near_ones_without_replacement():
    g = torch.Generator().manual_seed(1)
    near = torch.rand(300, 3, generator=g) * 20.0
    far = torch.rand(40, 3, generator=g) * 10.0 + torch.tensor([45.0, 0.0, 0.0])
    pts = torch.cat([near, far])[torch.randperm(340, generator=g)]
    idx = sample_frame_points(pts, 100, 40.0, torch.Generator().manual_seed(2))
    assert idx.shape == (100,) and len(set(idx.tolist())) == 100
    depth = pts.norm(dim=1)
    assert set((depth >= 40).nonzero().view(-1).tolist()) <= set(idx.tolist())  # every far point kept
    # more far points than wanted: a uniform draw from all points, still without replacement
    idx = sample_frame_points(pts, 30, 40.0, torch.Generator().manual_seed(2))
    assert len(set(idx.tolist())) == 30 and bool((depth[idx] < 40).any())


@pytest.mark.parametrize("n", [1, 7, 50, 100])
def test_sampling_pads_by_repeating_every_point_evenly(n):
    pts = torch.rand(n, 4)
    idx = sample_frame_points(pts, 100, 40.0, torch.Generator().manual_seed(0))
    counts = torch.bincount(idx, minlength=n)
    assert idx.shape == (100,) and int(counts.min()) >= 1
    assert int(counts.max()) - int(counts.min()) <= 1  # a permutation repeated cyclically


def test_sampling_is_shuffled_and_deterministic_in_eval_only():
    rpn = PointRCNNRPN(small_config())
    points, b, _ = batch()
    rpn.eval()
    a, c = rpn.sample(points, b), rpn.sample(points, b)
    assert torch.equal(a, c)
    first = points[points[:, 0] == 0, 1:]
    assert not torch.equal(a[0, :50], first[:50])  # shuffled
    # the same frame gives the same sample wherever it stands in the batch
    alone = rpn.sample(torch.cat([torch.zeros(len(first), 1), first], 1), 1)
    assert torch.equal(alone[0], a[0])
    rpn.train()
    torch.manual_seed(0)
    x = rpn.sample(points, b)
    y = rpn.sample(points, b)
    assert not torch.equal(x, y)
    assert x.shape == (2, 512, 4)


def test_sampling_rejects_empty_frames_and_bad_points():
    rpn = PointRCNNRPN(small_config()).eval()
    points, _, _ = batch()
    with pytest.raises(ValueError, match="frame 2 of 3 has no point"):
        rpn.sample(points, 3)
    with pytest.raises(ValueError, match="points"):
        rpn.sample(points[:, :4], 2)
    with pytest.raises(ValueError, match="frame indices"):
        rpn.sample(points, 1)


# ------------------------------------------------------------------------------------------------
# backbone levels against brute force
# ------------------------------------------------------------------------------------------------

def test_msg_set_abstraction_matches_brute_force():
    torch.manual_seed(0)
    sa = SetAbstractionMSG(5, (0.4, 0.9), (3, 6), ((6, 8), (5, 7)), in_channels=2).eval()
    xyz = torch.rand(2, 25, 3) * 1.5
    feats = torch.randn(2, 2, 25)
    new_xyz, out = sa(xyz, feats)
    assert out.shape == (2, 15, 5)
    for b in range(2):
        x = xyz[b].double().numpy()
        picks = reference_farthest_point_sample(x[None], 5)[0].tolist()
        np.testing.assert_allclose(new_xyz[b].numpy(), x[picks], atol=1e-6)
        for s, c in enumerate(picks):
            parts = []
            for radius, k, mlp in zip((0.4, 0.9), (3, 6), sa.mlps, strict=True):
                idx, count = reference_ball_query(x[None], x[None, c:c + 1], radius, k)
                near = idx[0, 0, : count[0, 0]].tolist()
                near += [near[0]] * (k - len(near))
                grouped = torch.cat([(xyz[b, near] - xyz[b, c]).T, feats[b][:, near]], 0)[None, :, None]
                parts.append(mlp(grouped).amax(dim=3)[0, :, 0])
            torch.testing.assert_close(out[b, :, s], torch.cat(parts), atol=1e-5, rtol=1e-5)


def test_feature_propagation_matches_inverse_distance_interpolation():
    torch.manual_seed(0)
    fp = FeaturePropagation([4 + 3, 5]).eval()
    unknown, known = torch.rand(2, 9, 3), torch.rand(2, 6, 3)
    uf, kf = torch.randn(2, 3, 9), torch.randn(2, 4, 6)
    out = fp(unknown, known, uf, kf)
    d = torch.cdist(unknown.double(), known.double())
    dist, idx = d.topk(3, dim=2, largest=False)
    w = 1.0 / (dist + 1e-8)
    w = w / w.sum(2, keepdim=True)
    interp = torch.stack([(kf.double()[b][:, idx[b]] * w[b][None]).sum(-1) for b in range(2)])
    want = fp.mlp(torch.cat([interp.float(), uf], 1).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(out, want, atol=1e-5, rtol=1e-5)


def test_backbone_shapes_and_xyz_only_input():
    cfg = replace(PointNet2MSGConfig(), npoints=(64, 32, 16, 4))
    net = PointNet2MSG(1, cfg).eval()
    xyz = torch.rand(2, 100, 3) * 10
    with torch.no_grad():
        l_xyz, l_feat = net.levels(xyz, torch.rand(2, 1, 100))
    assert [t.shape[1] for t in l_xyz] == [100, 64, 32, 16, 4]
    assert [t.shape[1] for t in l_feat] == [128, 256, 512, 512, 1024]
    assert l_feat[0].shape == (2, 128, 100)
    bare = PointNet2MSG(0, cfg).eval()
    assert bare.SA_modules[0].mlps[0][0].in_channels == 3
    with torch.no_grad():
        assert bare(xyz, None).shape == (2, 128, 100)
    with pytest.raises(ValueError, match="features"):
        net(xyz, None)


# ------------------------------------------------------------------------------------------------
# PointHeadBox
# ------------------------------------------------------------------------------------------------

def test_point_targets_by_hand():
    head = PointHeadBox(8, PointHeadBoxConfig())
    box = torch.tensor([2.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0])
    xyz = torch.tensor([[2.0, 0.0, 0.0],  # inside
                        [3.9, 0.9, 0.9],  # inside, near a corner
                        [4.05, 0.0, 0.0],  # in the 0.2 m margin (face at 4.0, enlarged face at 4.1)
                        [4.2, 0.0, 0.0],  # outside
                        [2.0, 0.0, 0.0]])  # inside, but of frame 1 (no GT there)
    bi = torch.tensor([0, 0, 0, 0, 1])
    gt = GroundTruth(torch.stack([box, box])[:, None], torch.tensor([[2], [0]]), torch.tensor([[True], [False]]))
    t = head.targets(xyz, bi, gt)
    assert t.labels.tolist() == [3, 3, -1, 0, 0]
    coder = PointResidualCoder(PointHeadBoxConfig().mean_sizes)
    want = coder.encode(box.expand(2, 7), xyz[:2], torch.tensor([2, 2]))
    torch.testing.assert_close(t.box_codes[:2], want)
    assert float(t.box_codes[2:].abs().sum()) == 0.0


def test_point_losses_by_hand():
    head = PointHeadBox(8, PointHeadBoxConfig())
    from apro3d.voxel_backbones.point_head_box import PointTargets

    logits = torch.tensor([[2.0, -1.0, 0.5], [-3.0, 0.0, 1.0], [0.3, 0.3, 0.3], [-1.0, -2.0, -0.5]])
    labels = torch.tensor([1, 3, -1, 0])
    codes_t = torch.zeros(4, 8)
    codes_t[0, 0], codes_t[1, 3] = 0.05, 1.0
    codes = torch.zeros(4, 8)
    codes[2, :] = 9.0  # an ignored point's prediction does not matter to the box loss
    loss = head.loss(logits, codes, PointTargets(labels, codes_t))

    def focal(x, y):
        p = 1 / (1 + math.exp(-x))
        pt = p if y else 1 - p
        a = 0.25 if y else 0.75
        return -a * (1 - pt) ** 2 * math.log(pt)

    onehot = [[1, 0, 0], [0, 0, 1], None, [0, 0, 0]]
    want_cls = sum(focal(float(logits[i, c]), onehot[i][c]) for i in (0, 1, 3) for c in range(3)) / 2
    assert loss["point_cls"].item() == pytest.approx(want_cls, rel=1e-5)
    beta = 1 / 9
    want_box = (0.5 * 0.05 ** 2 / beta + (1.0 - 0.5 * beta)) / 2
    assert loss["point_box"].item() == pytest.approx(want_box, rel=1e-5)


# ------------------------------------------------------------------------------------------------
# the RPN
# ------------------------------------------------------------------------------------------------

class TestPointRCNNRPNContract(RPNContract):
    config = small_config()

    def make_rpn(self):
        torch.manual_seed(0)
        return PointRCNNRPN(self.config)

    def make_batch(self):
        return batch()


def test_feature_maps_and_proposal_counts():
    rpn = PointRCNNRPN(small_config())
    assert rpn.feature_channels == {"point_features": 128, "point_scores": 1}
    points, b, gt = batch()
    torch.manual_seed(0)
    out = rpn.train()(points, b, gt)
    assert set(out.losses) == {"point_cls", "point_box"}
    assert out.proposals.boxes.shape == (2, 40, 7)
    f, s = out.features["point_features"], out.features["point_scores"]
    assert len(f) == len(s) == 2 * 512 and f.stride == 1 and torch.equal(f.xyz, s.xyz)
    assert torch.equal(f.batch_index, torch.arange(2).repeat_interleave(512))
    assert bool(((s.features >= 0) & (s.features <= 1)).all())
    with torch.no_grad():
        p = rpn.eval()(points, b).proposals
    assert p.boxes.shape == (2, 12, 7) and bool(p.valid.all())
    assert bool((p.scores[:, :-1] >= p.scores[:, 1:]).all())
    # each proposal is the decoded box of a sampled point, its score that point's best probability
    with torch.no_grad():
        run = rpn.run(points, b)
    scores = torch.sigmoid(run.cls_logits).max(-1).values
    for i in range(2):
        k = torch.cdist(p.boxes[i], run.boxes[i]).argmin(1)
        torch.testing.assert_close(p.boxes[i], run.boxes[i][k])
        torch.testing.assert_close(p.scores[i], scores[i][k])


def test_predict_is_the_rpn_alone_with_its_post_processing():
    from apro3d.voxel_backbones.post_processing import PostProcessConfig

    cfg = small_config(post_processing=PostProcessConfig(score_threshold=0.2, nms=NMSConfig(512, 30, 0.1)))
    rpn = PointRCNNRPN(cfg).train()
    points, b, _ = batch()
    dets = rpn.predict(points, b)
    assert rpn.training  # mode restored
    assert len(dets) == 2 and all(isinstance(d, Detections) for d in dets)
    from apro3d.box_ops import iou_bev

    for d in dets:
        assert len(d) <= 30 and bool((d.scores >= 0.2).all())
        if len(d) > 1:
            assert float((iou_bev(d.boxes, d.boxes) - torch.eye(len(d))).max()) <= 0.1 + 1e-6
