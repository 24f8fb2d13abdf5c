"""The OpenPCDet / APRO3D-Net converter, on state dicts built from the official key and shape listings."""

from __future__ import annotations

import pytest
import torch

from apro3d.voxel_backbones.convert import detect_spconv_layout, from_openpcdet
from apro3d.voxel_backbones.presets import KITTI, NUSCENES
from apro3d.voxel_backbones.second import SECONDRPN
from apro3d.voxel_backbones.second_detector import SECONDDetector


def _state_dict_from_listing(path, seed=0):
    gen = torch.Generator().manual_seed(seed)
    sd = {}
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        key, shape = line.split("\t")
        dims = [int(s) for s in shape.strip("[]").split(",") if s.strip()]
        if key.endswith("num_batches_tracked"):
            sd[key] = torch.tensor(int(torch.randint(0, 1000, (1,), generator=gen)))
        else:
            sd[key] = torch.randn(*dims, generator=gen)
    return sd


def _to_spconv1(sd):
    # (out, k0, k1, k2, in) -> (k0, k1, k2, in, out), written out index by index on one weight below
    return {k: (v.permute(1, 2, 3, 4, 0).contiguous() if k.startswith("backbone_3d.") and v.ndim == 5 else v)
            for k, v in sd.items()}


def _assert_loaded(model, sd):
    own = model.state_dict()
    for k, v in sd.items():
        assert torch.equal(own[k], v), k


def test_openpcdet_second_kitti_loads_strictly(reference_dir):
    sd = _state_dict_from_listing(reference_dir / "openpcdet_second_kitti_state_dict_shapes.txt")
    assert detect_spconv_layout(sd) == 2
    rpn = SECONDRPN(KITTI)
    rpn.load_openpcdet(sd)
    _assert_loaded(rpn, sd)
    assert set(from_openpcdet(sd)) == set(rpn.state_dict())


def test_spconv1_layout_is_detected_and_transposed(reference_dir):
    sd2 = _state_dict_from_listing(reference_dir / "openpcdet_second_kitti_state_dict_shapes.txt", seed=1)
    sd1 = _to_spconv1(sd2)
    w1 = sd1["backbone_3d.conv2.0.0.weight"]
    assert tuple(w1.shape) == (3, 3, 3, 16, 32)
    assert detect_spconv_layout(sd1) == 1
    out = from_openpcdet(sd1)
    for k, v in sd2.items():
        assert torch.equal(out[k], v), k
    # one entry by hand: spconv 1.x [k0, k1, k2, in, out] is spconv 2.x [out, k0, k1, k2, in]
    assert out["backbone_3d.conv2.0.0.weight"][5, 2, 0, 1, 7] == w1[2, 0, 1, 7, 5]
    rpn = SECONDRPN(KITTI)
    rpn.load_openpcdet(sd1)
    _assert_loaded(rpn, sd2)


def test_apro3d_checkpoint_needs_its_second_stage_skipped(reference_dir):
    sd = _state_dict_from_listing(reference_dir / "official_apro3d_kitti_state_dict_shapes.txt")
    with pytest.raises(ValueError, match=r"keys that SECOND does not have.*point_head\..*roi_head\."):
        from_openpcdet(sd)
    out = from_openpcdet(sd, skip_prefixes=("point_head.", "roi_head."))
    rpn = SECONDRPN(KITTI)
    assert set(out) == set(rpn.state_dict())
    rpn.load_openpcdet(sd, skip_prefixes=("point_head.", "roi_head."))


def test_apro3d_nuscenes_residual_backbone_loads(reference_dir):
    sd = _state_dict_from_listing(reference_dir / "official_apro3d_nuscenes_state_dict_shapes.txt")
    rpn = SECONDRPN(NUSCENES)
    rpn.load_openpcdet(_to_spconv1(sd), skip_prefixes=("point_head.", "roi_head."))
    _assert_loaded(rpn, {k: v for k, v in sd.items() if not k.startswith(("point_head.", "roi_head."))})


def test_detector_loads_under_rpn_prefix(reference_dir):
    sd = _state_dict_from_listing(reference_dir / "openpcdet_second_kitti_state_dict_shapes.txt")
    det = SECONDDetector(KITTI)
    det.load_openpcdet(sd)
    assert torch.equal(det.state_dict()["rpn.dense_head.conv_box.weight"], sd["dense_head.conv_box.weight"])


def test_missing_unexpected_and_misshaped_keys_are_listed(reference_dir):
    sd = _state_dict_from_listing(reference_dir / "openpcdet_second_kitti_state_dict_shapes.txt")
    rpn = SECONDRPN(KITTI)
    missing = dict(sd)
    del missing["backbone_2d.blocks.1.4.weight"]
    with pytest.raises(ValueError, match=r"missing \['backbone_2d.blocks.1.4.weight'\]"):
        rpn.load_openpcdet(missing)
    unknown = dict(sd, **{"vfe.some.weight": torch.zeros(1)})
    with pytest.raises(ValueError, match=r"vfe.some.weight"):
        from_openpcdet(unknown)
    wrong = dict(sd, **{"dense_head.conv_cls.weight": torch.zeros(6, 512, 1, 1)})
    with pytest.raises(ValueError, match=r"dense_head.conv_cls.weight.*\(6, 512, 1, 1\), \(18, 512, 1, 1\)"):
        rpn.load_openpcdet(wrong)
    # the failed loads changed nothing
    fresh = SECONDRPN(KITTI).state_dict()
    assert set(fresh) == set(rpn.state_dict())


def test_bad_inputs():
    with pytest.raises(ValueError, match="model_state"):
        from_openpcdet({"model_state": {"a": torch.zeros(1)}})
    bad = {"backbone_3d.conv_out.0.weight": torch.zeros(2, 2, 2, 2, 2)}
    with pytest.raises(ValueError, match=r"\(3, 1, 1\) kernel"):
        from_openpcdet(bad)
    mixed = {"backbone_3d.conv_out.0.weight": torch.zeros(128, 3, 1, 1, 64),
             "backbone_3d.conv1.0.0.weight": torch.zeros(3, 3, 3, 16, 16)}
    with pytest.raises(ValueError, match="disagree"):
        from_openpcdet(mixed)
