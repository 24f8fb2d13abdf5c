"""apro3d.voxel_backbones — SECOND as a region proposal network and as a single-stage detector.

Names resolve lazily: ``import apro3d.voxel_backbones`` imports neither spconv nor the box kernels.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "SECONDRPN": "second",
    "SECONDConfig": "second",
    "SECONDDetector": "second_detector",
    "SECONDOutput": "second_detector",
    "VoxelizerConfig": "voxelizer",
    "Voxelizer": "voxelizer",
    "MeanVFE": "mean_vfe",
    "VoxelBackBone8x": "voxel_backbone_8x",
    "VoxelResBackBone8x": "voxel_res_backbone_8x",
    "HeightCompression": "height_compression",
    "BaseBEVBackbone": "base_bev_backbone",
    "BEVBackboneConfig": "base_bev_backbone",
    "AnchorClassConfig": "anchor_generator",
    "AnchorGenerator": "anchor_generator",
    "AnchorTargetAssigner": "target_assigner",
    "AnchorHead": "anchor_head",
    "AnchorHeadConfig": "anchor_head",
    "ProposalLayer": "proposal_layer",
    "ProposalConfig": "proposal_layer",
    "NMSConfig": "proposal_layer",
    "DetectionPostProcessor": "post_processing",
    "PostProcessConfig": "post_processing",
    "from_openpcdet": "convert",
    "KITTI": "presets",
    "NUSCENES": "presets",
    "SYNTHETIC": "presets",
    "PRESETS": "presets",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'apro3d.voxel_backbones' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(list(globals()) + __all__)
