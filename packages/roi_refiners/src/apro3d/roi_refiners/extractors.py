"""The RoI extractors: how each refiner reads the RPN's feature maps at its ROIs (``RoiExtractor``s).

- ``PointPoolExtractor``: the RFE's — the points of several maps inside each enlarged ROI
  (``pooling.pool_points``), a fixed number per map, in the ROI's canonical frame;
- ``RoiAwareExtractor``: Part-A²'s — RoI-aware max / avg pooling of the stride-1 voxel features and
  the part features into a ``g x g x g`` grid per ROI (``roiaware_pool``);
- ``PointRCNNPoolExtractor``: PointRCNN's — ``[score, depth, features]`` of the points inside each
  ROI, pooled as the official ``roipoint_pool3d``.

They hold no parameters: a refiner's checkpoint keys are those of its encoder and heads.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from apro3d.box_ops.structures import FeatureSpec, PointFeatures

from .pooling import PooledPoints, pool_points
from .roi_head import RoiExtractor
from .roiaware_pool import assign_roi_voxels, roiaware_avg_pool, roiaware_max_pool

__all__ = ["PointPoolExtractor", "RoiAwareExtractor", "PointRCNNPoolExtractor"]


class PointPoolExtractor(RoiExtractor):
    """``{name: PooledPoints}`` of every source ``(name, channels, num_points)``; shuffles the points
    before pooling in training; ``detach`` cuts the gradient into the RPN through pooling."""

    def __init__(self, sources: Sequence, extra_width: Sequence[float], detach: bool) -> None:
        super().__init__()
        self.sources = tuple(sources)
        self.extra_width = tuple(extra_width)
        self.detach = detach
        self.required_features = [FeatureSpec(s.name, s.channels) for s in self.sources]

    def forward(self, features: Mapping[str, PointFeatures], rois: Tensor, roi_frame: Tensor,
                batch_size: int) -> dict[str, PooledPoints]:
        return {
            s.name: pool_points(features[s.name], rois, roi_frame, s.num_points, self.extra_width, batch_size,
                                shuffle=self.training, detach=self.detach)
            for s in self.sources
        }


class RoiAwareExtractor(RoiExtractor):
    """``(max-pooled RPN features (R, g, g, g, C), avg-pooled parts (R, g, g, g, 4), points per voxel
    (R, g, g, g))``. Part locations of points scoring below ``seg_score_threshold`` are zeroed and the
    score is detached before pooling (as OpenPCDet)."""

    def __init__(self, rpn_features: str, rpn_channels: int, part_features: str, pool_size: int,
                 max_points_per_voxel: int, seg_score_threshold: float, detach: bool) -> None:
        super().__init__()
        self.rpn_features, self.part_features = rpn_features, part_features
        self.pool_size, self.max_points_per_voxel = pool_size, max_points_per_voxel
        self.seg_score_threshold, self.detach = seg_score_threshold, detach
        self.required_features = [FeatureSpec(rpn_features, rpn_channels), FeatureSpec(part_features, 4)]

    def check_features(self, features: Mapping[str, PointFeatures]) -> None:
        rpn, part = features[self.rpn_features], features[self.part_features]
        if len(rpn) != len(part):
            raise ValueError(f"rpn_output.features: expected {self.part_features!r} at the points of "
                             f"{self.rpn_features!r} ({len(rpn)}), got {len(part)} points")

    def pool(self, rpn: PointFeatures, part: PointFeatures, rois: Tensor, roi_frame: Tensor,
             batch_size: int) -> tuple[Tensor, Tensor, Tensor]:
        a = assign_roi_voxels(rpn.xyz, rpn.batch_index, rois, roi_frame, batch_size, self.pool_size,
                              self.max_points_per_voxel)
        feats = rpn.features.detach() if self.detach else rpn.features
        pf = part.features.detach() if self.detach else part.features
        score = pf[:, 3:4].detach()
        parts = pf[:, 0:3] * (score >= self.seg_score_threshold).to(pf.dtype)
        pooled_rpn, _ = roiaware_max_pool(feats, a)
        pooled_part = roiaware_avg_pool(torch.cat([parts, score], dim=1), a)
        return pooled_rpn, pooled_part, a.count

    def forward(self, features: Mapping[str, PointFeatures], rois: Tensor, roi_frame: Tensor,
                batch_size: int) -> tuple[Tensor, Tensor, Tensor]:
        return self.pool(features[self.rpn_features], features[self.part_features], rois, roi_frame, batch_size)


class PointRCNNPoolExtractor(RoiExtractor):
    """Pooled points (R, M, 3) canonical and (R, M, 2 + C) ``[score, depth, features]``, depth =
    ``|xyz| / depth_normalizer - 0.5``; no gradient reaches the RPN (the original pools under
    ``no_grad``)."""

    def __init__(self, features: str, feature_channels: int, scores: str, num_points: int,
                 extra_width: Sequence[float], depth_normalizer: float) -> None:
        super().__init__()
        self.features, self.scores = features, scores
        self.num_points, self.extra_width = num_points, tuple(extra_width)
        self.depth_normalizer = depth_normalizer
        self.required_features = [FeatureSpec(features, feature_channels), FeatureSpec(scores, 1)]

    def forward(self, features: Mapping[str, PointFeatures], rois: Tensor, roi_frame: Tensor,
                batch_size: int) -> PooledPoints:
        feats, scores = features[self.features], features[self.scores]
        if len(feats) != len(scores) or not torch.equal(feats.batch_index, scores.batch_index):
            raise ValueError(f"rpn_output.features: expected {self.features!r} and {self.scores!r} at the same "
                             f"points, got {len(feats)} and {len(scores)} points")
        depth = feats.xyz.detach().norm(dim=1, keepdim=True) / self.depth_normalizer - 0.5
        joined = torch.cat([scores.features.detach().to(feats.features.dtype), depth.to(feats.features.dtype),
                            feats.features.detach()], dim=1)
        pf = PointFeatures(feats.xyz.detach(), joined, feats.batch_index, feats.stride)
        return pool_points(pf, rois, roi_frame, self.num_points, self.extra_width, batch_size,
                           shuffle=self.training, detach=True)
