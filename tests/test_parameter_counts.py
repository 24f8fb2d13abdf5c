"""The parameter count of each shipped KITTI model, counted on the model the app builds from its config,
against the official / OpenPCDet listings in the reference data (their ``## total parameters`` line
and per-module ``##`` lines), so a missing or extra layer anywhere in the built model fails here."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from apro3d.app.experiment import build_model, load_config

ROOT = Path(__file__).resolve().parents[1]

#: config -> (listing, total parameters written in that listing)
LISTED = {
    "second": ("openpcdet_second_kitti_state_dict_shapes.txt", 5_325_576),
    "apro3d": ("official_apro3d_kitti_state_dict_shapes.txt", 7_740_823),
    "parta2": ("openpcdet_parta2_kitti_state_dict_shapes.txt", 63_814_772),
    "pointrcnn": ("openpcdet_pointrcnn_kitti_state_dict_shapes.txt", 4_038_819),
}
#: the RPN-swap hybrids: the OpenPCDet RPN of the listing, the paper's RFE in place of its own head
HYBRIDS = {"parta2_rfe": "parta2", "pointrcnn_rfe": "pointrcnn"}
RPN_SECTIONS = ("vfe", "backbone_3d", "map_to_bev_module", "backbone_2d", "dense_head", "point_head")
#: the official APRO3D-Net's SECONDPointHead (the RFE's keypoint foreground head) belongs to our refiner
REFINER_SECTIONS = {"apro3d": ("point_head", "roi_head")}


def _sections(reference_dir: Path, listing: str) -> tuple[dict[str, int], int]:
    """Per-module counts and the total from the ``##`` lines of a listing."""
    sections, total = {}, None
    for line in (reference_dir / listing).read_text().splitlines():
        if m := re.match(r"## (\w+) \(\w+\): (\d+) parameters", line):
            sections[m[1]] = int(m[2])
        elif m := re.match(r"## total parameters: (\d+)", line):
            total = int(m[1])
    assert total is not None and sum(sections.values()) == total, listing
    return sections, total


def _count(module) -> int:
    return sum(p.numel() for p in module.parameters())


def _model(name: str):
    return build_model(load_config(ROOT / "configs" / "kitti" / f"{name}.yaml").model)


@pytest.mark.parametrize("name", list(LISTED))
def test_the_built_model_has_the_listed_parameter_count(name, reference_dir):
    listing, expected = LISTED[name]
    sections, total = _sections(reference_dir, listing)
    assert total == expected
    model = _model(name)
    assert _count(model) == expected
    # the RPN and the refiner separately, against the listing's modules
    refiner_sections = REFINER_SECTIONS.get(name, ("roi_head",))
    rpn = model.rpn if hasattr(model, "rpn") else model
    assert _count(rpn) == sum(v for k, v in sections.items() if k not in refiner_sections)
    if "roi_head" in sections:
        assert _count(model.refiner) == sum(sections[k] for k in refiner_sections)


@pytest.mark.parametrize("name", list(HYBRIDS))
def test_a_hybrid_keeps_the_listed_rpn_and_the_official_rfe(name, reference_dir):
    """The RFE of a hybrid reads other feature maps than SECOND's, so its own size has no listing; the
    RPN part must be exactly the listed one, and the RFE what the config's sources imply."""
    rpn_sections, _ = _sections(reference_dir, LISTED[HYBRIDS[name]][0])
    model = _model(name)
    assert _count(model.rpn) == sum(v for k, v in rpn_sections.items() if k in RPN_SECTIONS)
    assert _count(model) == _count(model.rpn) + _count(model.refiner)
