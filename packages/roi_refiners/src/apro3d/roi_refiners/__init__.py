"""apro3d.roi_refiners — refinement stages for any RPN that fulfils the typed contract of
``apro3d.box_ops.structures``; first of them APRO3D-Net's ROI Feature Encoder.

Names are resolved lazily so that ``import apro3d.roi_refiners`` stays cheap (no torch import, no
numba compile).
"""

from __future__ import annotations

from apro3d.box_ops.lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    "RoiHead": "roi_head",
    "RoiExtractor": "roi_head",
    "PointPoolExtractor": "extractors",
    "RoiAwareExtractor": "extractors",
    "PointRCNNPoolExtractor": "extractors",
    "RoiFeatureEncoder": "roi_feature_encoder",
    "RoiFeatureEncoderConfig": "roi_feature_encoder",
    "PoolSource": "roi_feature_encoder",
    "RoiTargetConfig": "target_sampler",
    "RoiTargetSampler": "target_sampler",
    "RefinementLossConfig": "losses",
    "AuxiliaryPointHead": "point_head",
    "AuxiliaryPointHeadConfig": "point_head",
    "PostProcessConfig": "postprocess",
    "select_detections": "postprocess",
    "VectorAttention": "attention",
    "MultiHeadAttention": "attention",
    "AttentionModule": "attention_module",
    "pool_points": "pooling",
    "PooledPoints": "pooling",
    "from_apro3d_official": "convert",
    "PointRCNNHead": "pointrcnn_head",
    "PointRCNNHeadConfig": "pointrcnn_head",
    "pointrcnn_head_from_openpcdet": "pointrcnn_head",
    "PartA2FCHead": "parta2_head",
    "PartA2FCHeadConfig": "parta2_head",
    "parta2_head_from_openpcdet": "parta2_head",
    "roiaware_pool3d": "roiaware_pool",
    "assign_roi_voxels": "roiaware_pool",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
