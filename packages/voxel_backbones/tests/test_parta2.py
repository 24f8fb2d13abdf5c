"""Part-A²'s RPN: the U-Net decoder maps, the point head's targets, parameter counts, the converter, the contract."""

from __future__ import annotations

import math

import pytest
import torch

from apro3d.box_ops.structures import RPN, GroundTruth
from apro3d.voxel_backbones.parta2 import (
    PARTA2_KITTI,
    PartA2Config,
    PartA2RPN,
    parta2_rpn_from_openpcdet,
)
from apro3d.voxel_backbones.parta2_unet import PartA2UNet
from apro3d.voxel_backbones.point_intra_part_head import PointIntraPartOffsetHead, PointTargets

from .conftest import TINY_RANGE, random_points, tiny_config
from .test_second import RPNContract

LISTING = "openpcdet_parta2_kitti_state_dict_shapes.txt"


def _config(**changes) -> PartA2Config:
    t = tiny_config()
    return PartA2Config(voxelizer=t.voxelizer, head=t.head, **changes)


def _batch():
    """Two frames of random points plus dense points inside the GT cars, so every loss is live."""
    g = torch.Generator().manual_seed(5)
    pts = [random_points(300, 2, g)]
    boxes = torch.tensor([[[3.0, 0.5, -1.0, 3.9, 1.6, 1.56, 0.3]], [[2.5, -1.0, -1.1, 3.9, 1.6, 1.56, -0.4]]])
    for b in range(2):
        box = boxes[b, 0]
        local = (torch.rand(200, 3, generator=g) - 0.5) * box[3:6]
        c, s = math.cos(box[6]), math.sin(box[6])
        xyz = torch.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], 1)
        pts.append(torch.cat([torch.full((200, 1), float(b)), xyz + box[:3], torch.rand(200, 1, generator=g)], 1))
    gt = GroundTruth(boxes=boxes, labels=torch.zeros(2, 1, dtype=torch.int64), valid=torch.ones(2, 1, dtype=torch.bool))
    return torch.cat(pts), 2, gt


class TestPartA2RPNContract(RPNContract):
    config = _config()

    def make_rpn(self):
        torch.manual_seed(0)
        return PartA2RPN(self.config)

    def make_batch(self):
        return _batch()


def test_decoder_maps_shapes_and_strides():
    torch.manual_seed(0)
    rpn = PartA2RPN(_config()).eval()
    points, b, _ = _batch()
    with torch.no_grad():
        run = rpn.run(points, b)
        feats = rpn.point_features(run)
    enc, dec = run.sparse.maps, run.sparse.decoder
    # each decoder map lives on the sites of the encoder map of its stride; channels 64 / 64 / 32 / 16
    pairs = {"up_x4": ("x_conv4", 64, 8), "up_x3": ("x_conv3", 64, 4), "up_x2": ("x_conv2", 32, 2),
             "up_x1": ("x_conv1", 16, 1)}
    nx, ny, nz = rpn.config.voxelizer.grid_size
    for name, (twin, ch, stride) in pairs.items():
        assert torch.equal(dec[name].indices, enc[twin].indices), name
        assert list(dec[name].spatial_shape) == list(enc[twin].spatial_shape), name
        assert dec[name].features.shape == (enc[twin].features.shape[0], ch), name
        assert rpn.feature_strides[name] == stride and rpn.feature_channels[name] == ch
        assert feats[name].stride == stride and feats[name].channels == ch
    assert list(dec["up_x1"].spatial_shape) == [nz + 1, ny, nx]
    assert list(dec["up_x4"].spatial_shape) == [5, ny // 8, nx // 8]
    # voxel centre by hand for one site of each map: ((w, h, d) + 0.5) * voxel * stride + range min
    vs, lo = rpn.config.voxelizer.voxel_size, TINY_RANGE[:3]
    for name, (_, _, stride) in pairs.items():
        bzyx = dec[name].indices[3].tolist()
        want = [(bzyx[3] + 0.5) * vs[0] * stride + lo[0], (bzyx[2] + 0.5) * vs[1] * stride + lo[1],
                (bzyx[1] + 0.5) * vs[2] * stride + lo[2]]
        torch.testing.assert_close(feats[name].xyz[3], torch.tensor(want))
    # the part map sits at up_x1's points and holds probabilities of the point head's logits
    parts = feats["point_parts"]
    assert torch.equal(parts.xyz, feats["up_x1"].xyz) and parts.channels == 4
    torch.testing.assert_close(parts.features[:, 3], torch.sigmoid(run.point_cls_logits))
    torch.testing.assert_close(parts.features[:, :3], torch.sigmoid(run.point_part_logits))


def test_part_location_targets_by_hand():
    head = PointIntraPartOffsetHead(16)
    # heading pi/2: the box's x axis (its length, 4 m) points along world +y
    box = torch.tensor([[10.0, 5.0, -1.0, 4.0, 2.0, 1.5, math.pi / 2]])
    xyz = torch.tensor([
        [10.0, 6.0, -0.625],   # 1 m ahead, 0.375 m up: part (1/4 + 0.5, 0.5, 0.375/1.5 + 0.5)
        [10.5, 4.0, -1.5],     # 1 m behind, 0.5 m to the right (world +x is the box's -y), 0.5 m down
        [11.05, 5.0, -1.0],    # 0.05 m beyond the right face: inside the box enlarged by 0.2 m -> ignored
        [11.2, 5.0, -1.0],     # 0.2 m beyond: background
        [10.0, 5.0, 2.0],      # far above: background
    ])
    t = head.targets(xyz, torch.zeros(5, dtype=torch.int64),
                     GroundTruth(boxes=box[None], labels=torch.zeros(1, 1, dtype=torch.int64),
                                 valid=torch.ones(1, 1, dtype=torch.bool)))
    assert t.foreground.tolist() == [True, True, False, False, False]
    assert t.ignore.tolist() == [False, False, True, False, False]
    want = torch.tensor([[0.75, 0.5, 0.75], [0.25, 0.25, 1.0 / 6.0], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    torch.testing.assert_close(t.parts, want, atol=1e-5, rtol=0)


def test_point_losses_by_hand():
    head = PointIntraPartOffsetHead(16)
    cls = torch.tensor([2.0, -1.0, 0.5])
    part = torch.tensor([[0.0, 1.0, -1.0], [3.0, 3.0, 3.0], [0.0, 0.0, 0.0]])
    t = PointTargets(foreground=torch.tensor([True, False, False]), ignore=torch.tensor([False, False, True]),
                     parts=torch.tensor([[0.25, 0.5, 1.0], [0, 0, 0], [0, 0, 0]]))
    out = head.loss(cls, part, t)

    def focal(x, y):
        p = 1 / (1 + math.exp(-x))
        pt, a = (p, 0.25) if y else (1 - p, 0.75)
        return -a * (1 - pt) ** 2 * math.log(pt)

    assert float(out["point_cls"]) == pytest.approx(focal(2.0, 1) + focal(-1.0, 0))  # 1 positive; point 2 ignored

    def bce(x, y):
        p = 1 / (1 + math.exp(-x))
        return -(y * math.log(p) + (1 - y) * math.log(1 - p))

    want = (bce(0.0, 0.25) + bce(1.0, 0.5) + bce(-1.0, 1.0)) / 3
    assert float(out["point_part"]) == pytest.approx(want, rel=1e-5)


def _listing(reference_dir):
    rows = []
    for line in (reference_dir / LISTING).read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        key, shape = line.split("\t")
        rows.append((key, [int(s) for s in shape.strip("[]").split(",") if s.strip()]))
    return rows


def _fake_state_dict(reference_dir, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {k: (torch.tensor(7) if k.endswith("num_batches_tracked") else torch.randn(*dims, generator=g))
            for k, dims in _listing(reference_dir)}


def test_parameter_counts_equal_openpcdet(reference_dir):
    rpn = PartA2RPN(PARTA2_KITTI)

    def count(m):
        return sum(p.numel() for p in m.parameters())

    assert count(rpn.backbone_3d) == 1_922_784
    assert count(rpn.backbone_2d) == 4_576_768
    assert count(rpn.dense_head) == 36_936
    assert count(rpn.point_head) == 68
    # and per prefix against the listing (its parameters: every entry but the BatchNorm statistics)
    stats = ("running_mean", "running_var", "num_batches_tracked")
    listed: dict[str, int] = {}
    for key, dims in _listing(reference_dir):
        if not key.endswith(stats):
            listed[key.split(".")[0]] = listed.get(key.split(".")[0], 0) + math.prod(dims)
    assert listed["backbone_3d"] == 1_922_784 and listed["point_head"] == 68
    assert count(rpn) == sum(v for k, v in listed.items() if k != "roi_head") == 6_536_556
    # the whole model (with PartA2FCHead, which lives in roi_refiners) is counted as built in
    # tests/test_parameter_counts.py: 63,814,772


def test_openpcdet_state_dict_loads_key_by_key(reference_dir):
    sd = _fake_state_dict(reference_dir)
    converted = parta2_rpn_from_openpcdet(sd)
    assert not any(k.startswith("roi_head.") for k in converted)
    rpn = PartA2RPN(PARTA2_KITTI)
    assert set(converted) == set(rpn.state_dict())
    rpn.load_openpcdet(sd)
    own = rpn.state_dict()
    for k in converted:
        assert torch.equal(own[k], sd[k]), k
    # spconv 1.x layout (k0, k1, k2, in, out): detected and transposed, incl. the inverse convs
    sd1 = {k: (v.permute(1, 2, 3, 4, 0).contiguous() if k.startswith("backbone_3d.") and v.ndim == 5 else v)
           for k, v in sd.items()}
    out = parta2_rpn_from_openpcdet(sd1)
    assert torch.equal(out["backbone_3d.inv_conv3.0.weight"], sd["backbone_3d.inv_conv3.0.weight"])
    w1 = sd1["backbone_3d.inv_conv3.0.weight"]
    assert out["backbone_3d.inv_conv3.0.weight"][5, 2, 0, 1, 7] == w1[2, 0, 1, 7, 5]
    with pytest.raises(ValueError, match="keys that the Part-A² RPN does not have.*pfe.x"):
        parta2_rpn_from_openpcdet(dict(sd, **{"pfe.x": torch.zeros(1)}))
    del sd["point_head.cls_layers.0.bias"]
    with pytest.raises(ValueError, match=r"missing \['point_head.cls_layers.0.bias'\]"):
        rpn.load_openpcdet(sd)


def test_unet_alone_matches_encoder_names():
    net = PartA2UNet(4, (64, 64, 40))
    names = {n.split(".")[0] for n, _ in net.named_parameters()}
    assert {"conv_input", "conv1", "conv2", "conv3", "conv4", "conv_out", "conv5", "inv_conv2", "inv_conv3",
            "inv_conv4"} <= names
    assert not any(p.ndim == 1 for n, p in net.named_parameters() if "conv_up_t" in n and ".conv" in n)


def test_predict_and_config_properties():
    cfg = _config()
    assert cfg.class_names == ("Car", "Pedestrian", "Cyclist")
    assert cfg.point_cloud_range == TINY_RANGE and cfg.box_size == 7 and cfg.num_point_features == 4
    rpn = PartA2RPN(cfg).train()
    assert isinstance(rpn, RPN)
    points, b, gt = _batch()
    dets = rpn.predict(points, b)
    assert rpn.training and len(dets) == 2
    for d in dets:
        assert bool((d.scores >= cfg.post_processing.score_threshold).all())
    out = rpn(points, b, gt)
    assert set(out.losses) == {"rpn_cls", "rpn_loc", "rpn_dir", "point_cls", "point_part"}


def test_config_errors():
    import dataclasses

    cfg = _config()
    with pytest.raises(ValueError, match="at least 16 voxels along z"):
        dataclasses.replace(cfg, voxelizer=dataclasses.replace(cfg.voxelizer, voxel_size=(0.1, 0.1, 0.4)))
    with pytest.raises(ValueError, match="gt_extra_width"):
        from apro3d.voxel_backbones.point_intra_part_head import PointIntraPartHeadConfig

        PointIntraPartHeadConfig(gt_extra_width=(0.2, -0.1, 0.2))
    with pytest.raises(ValueError, match="expected 16 feature channels"):
        from apro3d.box_ops.structures import PointFeatures

        PointIntraPartOffsetHead(16)(PointFeatures(torch.zeros(2, 3), torch.zeros(2, 8),
                                                   torch.zeros(2, dtype=torch.int64), 1))
