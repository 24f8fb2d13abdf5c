"""Layer structure, parameter counts, map shapes and strides, and voxel-centre coordinates."""

from __future__ import annotations

import dataclasses
import warnings
from fractions import Fraction

import numpy as np
import pytest
import torch

from apro3d.voxel_backbones.base_bev_backbone import BaseBEVBackbone, BEVBackboneConfig
from apro3d.voxel_backbones.height_compression import HeightCompression
from apro3d.voxel_backbones.point_features import voxel_centres
from apro3d.voxel_backbones.presets import KITTI, NUSCENES, SYNTHETIC
from apro3d.voxel_backbones.second import SECONDRPN, bev_depth_of
from apro3d.voxel_backbones.voxel_backbone_8x import VoxelBackBone8x
from apro3d.voxel_backbones.voxel_res_backbone_8x import VoxelResBackBone8x
from apro3d.voxel_backbones.voxelizer import Voxelizer


def _listing(path, prefix):
    out = {}
    for line in path.read_text().splitlines():
        if line.startswith(prefix):
            key, shape = line.split("\t")
            out[key[len(prefix):]] = tuple(int(s) for s in shape.strip("[]").split(",") if s.strip())
    return out


def _shapes(module):
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


def test_parameter_counts_kitti():
    rpn = SECONDRPN(KITTI)
    counts = {n: sum(p.numel() for p in getattr(rpn, n).parameters())
              for n in ("backbone_3d", "backbone_2d", "dense_head")}
    assert counts == {"backbone_3d": 711_872, "backbone_2d": 4_576_768, "dense_head": 36_936}


def test_parameter_counts_nuscenes():
    rpn = SECONDRPN(NUSCENES)
    counts = {n: sum(p.numel() for p in getattr(rpn, n).parameters())
              for n in ("backbone_3d", "backbone_2d", "dense_head")}
    # the official APRO3D-Net nuScenes listing
    assert counts == {"backbone_3d": 2_695_312, "backbone_2d": 4_576_768, "dense_head": 194_940}


@pytest.mark.parametrize("listing, config", [
    ("openpcdet_second_kitti_state_dict_shapes.txt", KITTI),
    ("official_apro3d_kitti_state_dict_shapes.txt", KITTI),
])
def test_state_dict_matches_official_listing_kitti(reference_dir, listing, config):
    rpn = SECONDRPN(config)
    for prefix in ("backbone_3d.", "backbone_2d.", "dense_head."):
        assert _shapes(getattr(rpn, prefix[:-1])) == _listing(reference_dir / listing, prefix)


def test_state_dict_matches_official_listing_nuscenes(reference_dir):
    rpn = SECONDRPN(NUSCENES)
    path = reference_dir / "official_apro3d_nuscenes_state_dict_shapes.txt"
    for prefix in ("backbone_3d.", "backbone_2d.", "dense_head."):
        assert _shapes(getattr(rpn, prefix[:-1])) == _listing(path, prefix)


def _few_voxels(grid, n, channels, gen, batch_size=2):
    nx, ny, nz = grid
    coords = torch.stack([torch.randint(0, batch_size, (n,), generator=gen), torch.randint(0, nz, (n,), generator=gen),
                          torch.randint(0, ny, (n,), generator=gen), torch.randint(0, nx, (n,), generator=gen)], 1)
    coords = torch.unique(coords, dim=0).int()
    return torch.randn(coords.shape[0], channels, generator=gen), coords


@pytest.mark.parametrize("config, channels", [
    (KITTI, {"x_conv1": 16, "x_conv2": 32, "x_conv3": 64, "x_conv4": 64}),
    (NUSCENES, {"x_conv1": 16, "x_conv2": 32, "x_conv3": 64, "x_conv4": 128}),
    (SYNTHETIC, {"x_conv1": 16, "x_conv2": 32, "x_conv3": 64, "x_conv4": 64}),
])
def test_map_shapes_and_strides_per_config(config, channels):
    nx, ny, nz = config.voxelizer.grid_size
    cls = VoxelResBackBone8x if config.backbone_3d == "VoxelResBackBone8x" else VoxelBackBone8x
    net = cls(config.num_point_features, (nx, ny, nz)).eval()
    feats, coords = _few_voxels((nx, ny, nz), 300, config.num_point_features, torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = net(feats, coords, 2)
    # sparse depth nz + 1 = 41 -> 21 -> 11 -> 5 -> 2; x and y halve (rounding up) per stride-2 stage
    want = {"x_conv1": [41, ny, nx], "x_conv2": [21, ny // 2, nx // 2], "x_conv3": [11, ny // 4, nx // 4],
            "x_conv4": [5, ny // 8, nx // 8]}
    assert {k: list(v.spatial_shape) for k, v in out.maps.items()} == want
    assert {k: v.features.shape[1] for k, v in out.maps.items()} == channels == net.feature_channels
    assert list(out.encoded.spatial_shape) == [2, ny // 8, nx // 8]
    assert net.feature_strides == {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8}
    # submanifold stage 1 keeps exactly the input voxels
    assert out.maps["x_conv1"].indices.shape[0] == coords.shape[0]
    bev = HeightCompression(256)(out.encoded)
    assert bev.shape == (2, 256, ny // 8, nx // 8)
    assert bev_depth_of(nz) == 2


def test_height_compression_equals_spconv_dense(make_tiny_config):
    from apro3d.voxel_backbones import spconv_backend as sb

    gen = torch.Generator().manual_seed(0)
    cols = [torch.randint(0, n, (40,), generator=gen) for n in (2, 2, 3, 4)]  # b, z, y, x
    idx = torch.unique(torch.stack(cols, 1), dim=0).int()
    feats = torch.randn(idx.shape[0], 3, generator=gen, requires_grad=True)
    x = sb.sparse_tensor(feats, idx, [2, 3, 4], 2)
    bev = HeightCompression(6)(x)
    # independent oracle: spconv's own dense() (B, C, D, H, W), channel c * D + d
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = x.dense()
    torch.testing.assert_close(bev, ref.reshape(2, 6, 3, 4))
    b0, z0, y0, x0 = idx[0].tolist()
    assert bev[b0, 2 * 2 + z0, y0, x0] == feats[0, 2]
    bev.sum().backward()
    torch.testing.assert_close(feats.grad, torch.ones_like(feats))
    with pytest.raises(ValueError, match="C x D = 8"):
        HeightCompression(8)(x)


def test_bev_backbone_shapes_and_config_errors():
    net = BaseBEVBackbone(256, BEVBackboneConfig()).eval()
    with torch.no_grad():
        out = net(torch.randn(1, 256, 8, 6))
    assert out.shape == (1, 512, 8, 6)
    with pytest.raises(ValueError, match="divisible by 2"):
        net(torch.randn(1, 256, 7, 6))
    with pytest.raises(ValueError, match="upsample_strides"):
        BEVBackboneConfig(upsample_strides=(1, 4))
    with pytest.raises(ValueError, match="layer_strides"):
        BEVBackboneConfig(layer_strides=(1,))


def test_bev_backbone_upsampled_output():
    """An output scale above 1 (every level upsampled past the input, as OpenPCDet's PointPillars
    does) gives a map that many times finer, and SECOND's head stride must follow it."""
    cfg = BEVBackboneConfig(layer_nums=(1, 1), num_filters=(8, 16), upsample_strides=(2, 4),
                            num_upsample_filters=(8, 8))
    assert cfg.output_scale == 2 and cfg.cumulative_strides == (1, 2)
    with torch.no_grad():
        out = BaseBEVBackbone(4, cfg).eval()(torch.randn(1, 4, 6, 10))
    assert out.shape == (1, 16, 12, 20)
    assert BEVBackboneConfig(layer_strides=(2, 2, 2), upsample_strides=(1, 2, 4), layer_nums=(0, 0, 0),
                             num_filters=(4, 4, 4), num_upsample_filters=(4, 4, 4)).output_scale == Fraction(1, 2)
    with pytest.raises(ValueError, match="one resolution"):
        BEVBackboneConfig(upsample_strides=(2, 2))

    fine = dataclasses.replace(KITTI, bev=dataclasses.replace(KITTI.bev, upsample_strides=(2, 4)),
                               head=dataclasses.replace(KITTI.head, feature_map_stride=4))
    assert fine.head.feature_map_stride == 4
    with pytest.raises(ValueError, match="gives stride 4, got 8"):
        dataclasses.replace(KITTI, bev=fine.bev)


def test_voxel_centres_by_hand():
    # KITTI: voxel (0.05, 0.05, 0.1), range min (0, -40, -3); a voxel at [b, z=3, y=7, x=11] of the stride-4 map
    idx = torch.tensor([[1, 3, 7, 11]], dtype=torch.int32)
    xyz = voxel_centres(idx, 4, (0.05, 0.05, 0.1), (0.0, -40.0, -3.0))
    want = [(11 + 0.5) * 0.05 * 4 + 0.0, (7 + 0.5) * 0.05 * 4 - 40.0, (3 + 0.5) * 0.1 * 4 - 3.0]
    np.testing.assert_allclose(xyz[0].numpy(), want, rtol=0, atol=1e-5)


def test_stride1_point_features_are_the_voxel_centres_of_the_points(make_tiny_config):
    cfg = make_tiny_config()
    rpn = SECONDRPN(cfg).eval()
    # one point per voxel, placed anywhere inside it: the x_conv1 point must be that voxel's centre
    pts = torch.tensor([[0, 1.234, -0.517, -1.96, 0.3], [0, 5.01, 2.99, 0.42, 0.9], [1, 0.05, -3.19, -2.99, 0.1]])
    with torch.no_grad():
        out = rpn(pts, 2)
    f1 = out.features["x_conv1"]
    got = sorted(zip(f1.batch_index.tolist(), [tuple(round(v, 4) for v in r) for r in f1.xyz.tolist()],
                     strict=True))
    by_hand = [(0, (1.25, -0.55, -1.95)), (0, (5.05, 2.95, 0.45)), (1, (0.05, -3.15, -2.95))]
    assert got == sorted(by_hand)
    assert f1.stride == 1 and out.features["x_conv4"].stride == 8
    # every coarser map's points lie on that map's voxel-centre lattice
    for name, s in rpn.feature_strides.items():
        f = out.features[name]
        k = (f.xyz - torch.tensor(cfg.voxelizer.point_cloud_range[:3])) / (torch.tensor(cfg.voxelizer.voxel_size) * s)
        torch.testing.assert_close(k - 0.5, (k - 0.5).round(), atol=1e-4, rtol=0)


def test_real_kitti_frame_map_shapes(kitti_samples):
    raw = np.fromfile(kitti_samples / "training" / "velodyne" / "000008.bin", dtype=np.float32).reshape(-1, 4)
    pts = torch.from_numpy(np.concatenate([np.zeros((raw.shape[0], 1), np.float32), raw], axis=1))
    vox = Voxelizer(KITTI.voxelizer, 4).eval()
    v = vox(pts, 1)
    assert 10_000 < v.coords.shape[0] <= 40_000
    assert int(v.dropped_points[0]) >= 0
    net = VoxelBackBone8x(4, KITTI.voxelizer.grid_size).eval()
    with torch.no_grad():
        out = net((v.points.sum(1) / v.num_points[:, None]), v.coords, 1)
    assert {k: list(m.spatial_shape) for k, m in out.maps.items()} == {
        "x_conv1": [41, 1600, 1408], "x_conv2": [21, 800, 704], "x_conv3": [11, 400, 352], "x_conv4": [5, 200, 176]}
    assert list(out.encoded.spatial_shape) == [2, 200, 176]
    assert out.maps["x_conv1"].indices.shape[0] == v.coords.shape[0]
