"""Part-A²'s refinement head: RoI-aware pooling against a brute-force voxel loop (values and gradients),
its CUDA kernels under the simulator, the Refiner contract, parameter count and the OpenPCDet converter."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from apro3d.box_ops import points_to_box_frame
from apro3d.box_ops.structures import PointFeatures, Refiner, RPNOutput, check_feature_specs
from apro3d.roi_refiners.roiaware_pool import (
    assign_roi_voxels,
    roiaware_avg_pool,
    roiaware_max_pool,
    roiaware_pool3d,
)

from .conftest import DummyRPN, make_gt
from .refiner_contract import RefinerContract

pytest.importorskip("spconv")

from apro3d.roi_refiners.parta2_head import (  # noqa: E402
    PARTA2_TARGETS,
    PartA2FCHead,
    PartA2FCHeadConfig,
    parta2_head_from_openpcdet,
)

# ------------------------------------------------------------------------------------------------
# the reference: for each ROI, each voxel, the points of the ROI's frame that fall into it
# ------------------------------------------------------------------------------------------------


def brute_force_pool(xyz, bi, feats, rois, frames, size, cap, method):
    gx, gy, gz = size
    out = []
    for r in range(rois.shape[0]):
        box = rois[r]
        sel = (bi == frames[r]).nonzero().view(-1)  # index order = point order
        local = points_to_box_frame(xyz[sel], box)
        inside = ((xyz[sel, 2] - box[2]).abs() <= box[5] / 2) & (local[:, 0].abs() < box[3] / 2 + 1e-5) \
            & (local[:, 1].abs() < box[4] / 2 + 1e-5)
        half = box[3:6] / 2
        cell = box[3:6] / torch.tensor(size, dtype=box.dtype)
        ijk = torch.floor((local + half) / cell).long()
        ijk = torch.minimum(ijk.clamp(min=0), torch.tensor(size) - 1)
        grid = []
        for i in range(gx):
            for j in range(gy):
                for k in range(gz):
                    members = sel[inside & (ijk[:, 0] == i) & (ijk[:, 1] == j) & (ijk[:, 2] == k)][:cap]
                    if members.numel() == 0:
                        grid.append(feats.new_zeros(feats.shape[1]) + 0 * feats.sum())
                    elif method == "max":
                        grid.append(feats[members].max(0).values)
                    else:
                        grid.append(feats[members].mean(0))
        out.append(torch.stack(grid).view(gx, gy, gz, -1))
    return torch.stack(out) if out else feats.new_zeros((0, gx, gy, gz, feats.shape[1]))


def scene(seed, n=600, b=2, r=5, c=3, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(n, 3, generator=g, dtype=dtype) * torch.tensor([12.0, 12.0, 3.0], dtype=dtype)
    bi = torch.randint(0, b, (n,), generator=g)
    centre = torch.rand(r, 3, generator=g, dtype=dtype) * torch.tensor([8.0, 8.0, 1.0], dtype=dtype) \
        + torch.tensor([2.0, 2.0, 1.0], dtype=dtype)
    sizes = torch.rand(r, 3, generator=g, dtype=dtype) * 3 + 0.5
    heading = (torch.rand(r, 1, generator=g, dtype=dtype) - 0.5) * 4 * math.pi
    rois = torch.cat([centre, sizes, heading], 1)
    frames = torch.randint(0, b, (r,), generator=g)
    feats = torch.randn(n, c, generator=g, dtype=dtype)
    return xyz, bi, rois, frames, feats


def dense_scene(seed, n=60, c=2):
    """Three ROIs in two frames with every point inside one of them (small inputs that fill voxels)."""
    g = torch.Generator().manual_seed(seed)
    rois = torch.tensor([[2.0, 2.0, 1.0, 3.0, 2.0, 1.5, 0.4], [2.5, 2.0, 1.0, 2.0, 2.0, 1.0, -2.0],
                         [6.0, 1.0, 0.5, 2.5, 1.5, 1.0, 3.0]], dtype=torch.float64)
    frames = torch.tensor([0, 0, 1])
    which = torch.randint(0, 3, (n,), generator=g)
    local = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * rois[which, 3:6] * 0.98
    c_, s_ = torch.cos(rois[which, 6]), torch.sin(rois[which, 6])
    xyz = torch.stack([c_ * local[:, 0] - s_ * local[:, 1], s_ * local[:, 0] + c_ * local[:, 1], local[:, 2]], 1)
    return xyz + rois[which, :3], frames[which], rois, frames, torch.randn(n, c, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("method", ["max", "avg"])
def test_pooling_equals_brute_force(seed, method):
    xyz, bi, rois, frames, feats = scene(seed, n=3000)
    size, cap = (4, 3, 2), 3  # a cap of 3 points per voxel truncates many voxels here
    got = roiaware_pool3d(xyz, feats, bi, rois, frames, 2, size, cap, method)
    want = brute_force_pool(xyz, bi, feats, rois, frames, size, cap, method)
    torch.testing.assert_close(got, want)
    a = assign_roi_voxels(xyz, bi, rois, frames, 2, size, cap)
    assert int(a.count.max()) == cap and int((a.count == 0).sum()) > 0


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), g=st.integers(1, 4), cap=st.integers(1, 6), n=st.integers(0, 300))
def test_pooling_property(seed, g, cap, n):
    xyz, bi, rois, frames, feats = scene(seed, n=n, r=3)
    for method in ("max", "avg"):
        got = roiaware_pool3d(xyz, feats, bi, rois, frames, 2, g, cap, method)
        torch.testing.assert_close(got, brute_force_pool(xyz, bi, feats, rois, frames, (g, g, g), cap, method))


@pytest.mark.parametrize("method", ["max", "avg"])
def test_pooling_backward_equals_brute_force(method):
    xyz, bi, rois, frames, feats = scene(4, n=400)
    size, cap = (3, 3, 2), 4
    f1 = feats.clone().requires_grad_(True)
    f2 = feats.clone().requires_grad_(True)
    weights = torch.randn(rois.shape[0], *size, feats.shape[1], dtype=feats.dtype)
    (roiaware_pool3d(xyz, f1, bi, rois, frames, 2, size, cap, method) * weights).sum().backward()
    (brute_force_pool(xyz, bi, f2, rois, frames, size, cap, method) * weights).sum().backward()
    assert float(f1.grad.abs().sum()) > 0
    torch.testing.assert_close(f1.grad, f2.grad)
    xyz, bi, rois, frames, feats = dense_scene(5, n=30)
    a = assign_roi_voxels(xyz, bi, rois, frames, 2, 2, 4)
    assert torch.autograd.gradcheck(lambda f: roiaware_avg_pool(f, a), (feats.clone().requires_grad_(True),))
    assert torch.autograd.gradcheck(lambda f: roiaware_max_pool(f, a)[0], (feats.clone().requires_grad_(True),))


def test_max_pool_ties_go_to_the_first_point_and_empty_voxels_are_zero():
    xyz = torch.tensor([[0.1, 0.1, 0.0], [0.2, 0.2, 0.0], [0.3, 0.1, 0.0], [-0.3, -0.3, 0.0]])
    bi = torch.zeros(4, dtype=torch.int64)
    rois = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    feats = torch.tensor([[1.0], [1.0], [0.5], [-2.0]], requires_grad=True)
    a = assign_roi_voxels(xyz, bi, rois, torch.zeros(1, dtype=torch.int64), 1, 2, 128)
    pooled, argmax = roiaware_max_pool(feats, a)
    # points 0-2 are in voxel (1, 1, 0) (z = 0 is the lower half's upper edge... floor(0.5 / 0.5) = 1)
    assert a.count[0, 1, 1, 1] == 3 and a.count[0, 0, 0, 1] == 1 and int(a.count.sum()) == 4
    assert float(pooled[0, 1, 1, 1, 0].detach()) == 1.0 and int(argmax[0, 1, 1, 1, 0]) == 0
    assert float(pooled[0, 0, 0, 1, 0].detach()) == -2.0  # a negative max is kept, not clipped at 0
    assert float(pooled[0, 0, 1, 0, 0].detach()) == 0.0 and int(argmax[0, 0, 1, 0, 0]) == -1
    pooled.sum().backward()
    assert feats.grad.view(-1).tolist() == [1.0, 0.0, 0.0, 1.0]


def test_pooling_empty_inputs_and_errors():
    xyz, bi, rois, frames, feats = scene(0, n=50)
    out = roiaware_pool3d(xyz, feats, bi, rois[:0], frames[:0], 2, 3, 8, "avg")
    assert out.shape == (0, 3, 3, 3, 3)
    out = roiaware_pool3d(xyz[:0], feats[:0], bi[:0], rois, frames, 2, 3, 8, "max")
    assert out.shape == (5, 3, 3, 3, 3) and float(out.abs().sum()) == 0
    with pytest.raises(ValueError, match="method"):
        roiaware_pool3d(xyz, feats, bi, rois, frames, 2, 3, 8, "sum")
    with pytest.raises(ValueError, match="out_size"):
        assign_roi_voxels(xyz, bi, rois, frames, 2, (3, 0, 3), 8)
    with pytest.raises(ValueError, match="max_points_per_voxel"):
        assign_roi_voxels(xyz, bi, rois, frames, 2, 3, 0)
    with pytest.raises(ValueError, match="roi_frame: expected frame indices in \\[0, 2\\)"):
        assign_roi_voxels(xyz, bi, rois, frames + 5, 2, 3, 8)
    with pytest.raises(ValueError, match="rois: expected a float"):
        assign_roi_voxels(xyz, bi, rois[:, :5], frames, 2, 3, 8)
    a = assign_roi_voxels(xyz, bi, rois, frames, 2, 3, 8)
    with pytest.raises(ValueError, match="features: expected a float \\(50, C\\)"):
        roiaware_max_pool(feats[:10], a)


_SIM_SCRIPT = r"""
import json, sys
import numpy as np
from apro3d.roi_refiners import _roiaware_pool_cuda as K
a = json.loads(sys.stdin.read())
xyz = np.array(a["xyz"]); start = np.array(a["start"], np.int64); rois = np.array(a["rois"])
frame = np.array(a["frame"], np.int64); feats = np.array(a["feats"]); gx, gy, gz = a["size"]; cap = a["cap"]
r, g = rois.shape[0], gx * gy * gz
codes = np.empty((r, int(np.diff(start).max())), np.int64)
K.launch_codes(xyz, start, rois, frame, gx, gy, gz, codes, stream=0)
count = np.zeros((r, g), np.int64); total = np.zeros(r, np.int64)
K.launch_count(start, frame, codes, cap, count, total, stream=0)
roi_start = np.concatenate([[0], np.cumsum(total)]).astype(np.int64)
point = np.empty(roi_start[-1], np.int64); voxel = np.empty(roi_start[-1], np.int64)
K.launch_fill(start, frame, codes, cap, roi_start, g, np.zeros((r, g), np.int64), point, voxel, stream=0)
pmax = np.zeros((r * g, feats.shape[1])); amax = np.full((r * g, feats.shape[1]), -1, np.int64)
K.launch_max(feats, roi_start, point, voxel, pmax, amax, stream=0)
pavg = np.zeros((r * g, feats.shape[1]))
K.launch_avg(feats, roi_start, point, voxel, count.reshape(-1), pavg, g, stream=0)
print(json.dumps({"count": count.tolist(), "point": point.tolist(), "voxel": voxel.tolist(),
                  "max": pmax.tolist(), "argmax": amax.tolist(), "avg": pavg.tolist()}))
"""


def test_cuda_kernels_under_the_simulator_equal_the_cpu_kernels():
    xyz, bi, rois, frames, feats = dense_scene(7)
    order = torch.argsort(bi, stable=True)
    xyz_s, feats_s = xyz[order], feats[order]  # the kernels index frame-sorted points
    start = torch.zeros(3, dtype=torch.int64)
    start[1:] = torch.cumsum(torch.bincount(bi, minlength=2), 0)
    size, cap = (2, 2, 2), 2
    a = assign_roi_voxels(xyz_s, bi[order], rois, frames, 2, size, cap)
    pmax, amax = roiaware_max_pool(feats_s, a)
    pavg = roiaware_avg_pool(feats_s, a)
    args = {"xyz": xyz_s.tolist(), "start": start.tolist(), "rois": rois.tolist(), "frame": frames.tolist(),
            "feats": feats_s.tolist(), "size": list(size), "cap": cap}
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="1")
    res = subprocess.run([sys.executable, "-c", _SIM_SCRIPT], input=json.dumps(args), capture_output=True,
                         text=True, env=env, timeout=300, check=False)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got["count"] == a.count.view(3, -1).tolist()
    assert got["point"] == a.point.tolist() and got["voxel"] == a.voxel.tolist()
    assert got["argmax"] == amax.reshape(-1, 2).tolist()
    torch.testing.assert_close(torch.tensor(got["max"], dtype=torch.float64), pmax.reshape(-1, 2))
    torch.testing.assert_close(torch.tensor(got["avg"], dtype=torch.float64), pavg.reshape(-1, 2))
    assert int(a.count.max()) == cap and len(got["point"]) > 5


@pytest.mark.needs_cuda
def test_cuda_pooling_matches_cpu():
    xyz, bi, rois, frames, feats = scene(11, n=5000, r=60, c=16, dtype=torch.float32)
    a = assign_roi_voxels(xyz, bi, rois, frames, 2, 6, 16)
    b = assign_roi_voxels(xyz.cuda(), bi.cuda(), rois.cuda(), frames.cuda(), 2, 6, 16)
    assert torch.equal(a.point, b.point.cpu()) and torch.equal(a.count, b.count.cpu())
    torch.testing.assert_close(roiaware_max_pool(feats, a)[0], roiaware_max_pool(feats.cuda(), b)[0].cpu())
    torch.testing.assert_close(roiaware_avg_pool(feats, a), roiaware_avg_pool(feats.cuda(), b).cpu())


# ------------------------------------------------------------------------------------------------
# the head
# ------------------------------------------------------------------------------------------------


def small_head_config(**kw) -> PartA2FCHeadConfig:
    targets = dataclasses.replace(PARTA2_TARGETS, rois_per_frame=16, add_gt_to_candidates=True)
    base = dict(rpn_channels=8, pool_size=3, num_features=16, max_points_per_voxel=16, shared_fc=(32, 32),
                cls_fc=(16,), reg_fc=(16,), targets=targets)
    base.update(kw)
    return PartA2FCHeadConfig(**base)


def parta2_rpn_output(gt, num_proposals, seed=0, channels=8) -> RPNOutput:
    """The dummy RPN's proposals and points, with an ``up_x1``-like map and a part map at the same points."""
    out = DummyRPN().make_output(gt, num_proposals, seed)
    x = out.features["x_conv1"]
    g = torch.Generator().manual_seed(seed + 100)
    feats = {"up_x1": PointFeatures(x.xyz, torch.randn(len(x), channels, generator=g), x.batch_index, 1),
             "point_parts": PointFeatures(x.xyz, torch.rand(len(x), 4, generator=g), x.batch_index, 1)}
    return RPNOutput(out.proposals, feats, {})


class TestPartA2FCHeadContract(RefinerContract):
    def make_refiner(self):
        return PartA2FCHead(small_head_config())

    def make_rpn_output(self, gt, num_proposals, seed=0):
        return parta2_rpn_output(gt, num_proposals, seed)


def test_is_a_refiner_declaring_its_maps():
    head = PartA2FCHead(small_head_config())
    assert isinstance(head, Refiner)
    assert {(s.name, s.channels) for s in head.required_features} == {("up_x1", 8), ("point_parts", 4)}
    with pytest.raises(ValueError, match="point_parts"):
        check_feature_specs(head.required_features, {"up_x1": 8, "x_conv1": 16})
    with pytest.raises(ValueError, match="with 8 channels; the RPN offers 16"):
        check_feature_specs(head.required_features, {"up_x1": 16, "point_parts": 4})
    out = parta2_rpn_output(make_gt(), 4)
    bad = dict(out.features, point_parts=PointFeatures(out.features["up_x1"].xyz[:5], torch.rand(5, 4),
                                                       out.features["up_x1"].batch_index[:5], 1))
    with pytest.raises(ValueError, match="expected 'point_parts' at the points of 'up_x1'"):
        head.eval()(RPNOutput(out.proposals, bad, {}))


def test_low_scoring_points_pool_no_part_location():
    head = PartA2FCHead(small_head_config(seg_score_threshold=0.3)).eval()
    xyz = torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2]])
    bi = torch.zeros(2, dtype=torch.int64)
    parts = PointFeatures(xyz, torch.tensor([[0.9, 0.8, 0.7, 0.2], [0.6, 0.5, 0.4, 0.9]]), bi, 1)
    rpn = PointFeatures(xyz, torch.ones(2, 8), bi, 1)
    roi = torch.tensor([[0.0, 0.0, 0.0, 3.0, 3.0, 3.0, 0.0]])
    _, pooled_part, count = head.pool(rpn, parts, roi, torch.zeros(1, dtype=torch.int64), 1)
    assert int(count[0, 1, 1, 1]) == 2  # both in the centre voxel
    # point 0 scores 0.2 < 0.3: its part location counts as zero in the mean; both scores are averaged
    torch.testing.assert_close(pooled_part[0, 1, 1, 1], torch.tensor([0.3, 0.25, 0.2, 0.55]))


def test_parameter_count_and_converter(reference_dir):
    head = PartA2FCHead()
    assert sum(p.numel() for p in head.parameters()) == 57_278_216
    g = torch.Generator().manual_seed(0)
    sd = {}
    for line in (reference_dir / "openpcdet_parta2_kitti_state_dict_shapes.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        key, shape = line.split("\t")
        dims = [int(s) for s in shape.strip("[]").split(",") if s.strip()]
        if key.startswith("roi_head.") or key.startswith("point_head."):
            sd[key] = torch.tensor(3) if key.endswith("num_batches_tracked") else torch.randn(*dims, generator=g)
        else:
            sd[key] = torch.zeros(1)  # the RPN's keys: ignored by this converter, contents irrelevant
    converted = parta2_head_from_openpcdet(sd)
    own = head.state_dict()
    assert set(converted) == set(own)
    head.load_state_dict(converted, strict=True)
    own = head.state_dict()
    # key by key
    assert torch.equal(own["conv_part.0.0.weight"], sd["roi_head.conv_part.0.0.weight"])
    assert torch.equal(own["conv_rpn.1.1.running_var"], sd["roi_head.conv_rpn.1.1.running_var"])
    assert torch.equal(own["heads.shared.blocks.0.linear.weight"], sd["roi_head.shared_fc_layer.0.weight"][..., 0])
    assert torch.equal(own["heads.shared.blocks.2.norm.bias"], sd["roi_head.shared_fc_layer.9.bias"])
    assert torch.equal(own["heads.cls.blocks.1.linear.weight"], sd["roi_head.cls_layers.4.weight"][..., 0])
    assert torch.equal(own["heads.cls.out.bias"], sd["roi_head.cls_layers.7.bias"])
    assert torch.equal(own["heads.reg.out.weight"], sd["roi_head.reg_layers.7.weight"][..., 0])
    # spconv 1.x layout (3, 3, 3, in, out)
    w = sd["roi_head.conv_rpn.0.0.weight"]
    sd1 = dict(sd, **{"roi_head.conv_rpn.0.0.weight": w.permute(1, 2, 3, 4, 0).contiguous(),
                      "roi_head.conv_rpn.1.0.weight": sd["roi_head.conv_rpn.1.0.weight"].permute(1, 2, 3, 4, 0),
                      "roi_head.conv_part.0.0.weight": sd["roi_head.conv_part.0.0.weight"].permute(1, 2, 3, 4, 0),
                      "roi_head.conv_part.1.0.weight": sd["roi_head.conv_part.1.0.weight"].permute(1, 2, 3, 4, 0)})
    assert torch.equal(parta2_head_from_openpcdet(sd1)["conv_rpn.0.0.weight"], w)
    with pytest.raises(ValueError, match="unknown Part-A² ROI-head key 'roi_head.extra.weight'"):
        parta2_head_from_openpcdet(dict(sd, **{"roi_head.extra.weight": torch.zeros(1)}))
    with pytest.raises(ValueError, match="roi_head"):
        parta2_head_from_openpcdet({"backbone_3d.conv1.0.0.weight": torch.zeros(1)})


def test_missing_extra_is_a_clear_import_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "apro3d.voxel_backbones.spconv_backend", None)
    with pytest.raises(ImportError, match=r"apro3d-roi-refiners\[parta2\]"):
        PartA2FCHead(small_head_config())


def test_config_errors():
    with pytest.raises(ValueError, match="num_features: expected a positive even int"):
        PartA2FCHeadConfig(num_features=7)
    with pytest.raises(ValueError, match="seg_score_threshold"):
        PartA2FCHeadConfig(seg_score_threshold=1.5)
    with pytest.raises(ValueError, match="two different maps"):
        PartA2FCHeadConfig(part_features="up_x1")
    assert PartA2FCHeadConfig().targets.reg_fg_iou == 0.65 and PartA2FCHeadConfig().targets.fg_iou == 0.65
