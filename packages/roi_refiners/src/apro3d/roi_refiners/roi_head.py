"""The RoI-head skeleton every refiner of this package is built on.

``RoiHead.forward(rpn_output, gt)`` owns the flow, written once:

1. features check — the maps and channels of ``required_features`` (the extractor's, plus any an
   auxiliary part adds), then the extractor's own cross-map checks;
2. ROI preparation and, with ground truth, target sampling (``target_sampler.prepare_rois``);
3. the **extractor** (an ``RoiExtractor`` module) reads the RPN's feature maps at the valid ROIs;
4. the **encoder** (``encode_rois``) turns what was extracted into per-ROI features;
5. the **heads** (``run_heads``) give one logit and 7 residuals per ROI;
6. decoding in each ROI's canonical frame (``box_coding``), score = sigmoid(logit), label = the ROI's;
7. losses (``RefinementLoss``, plus ``auxiliary_losses``) when targets exist.

A refiner is a subclass that sets ``self.extractor`` and implements ``encode_rois`` and
``run_heads``; its layers stay its own attributes, so its state-dict keys are its own.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from apro3d.box_ops.structures import FeatureSpec, GroundTruth, PointFeatures, RefinerOutput, RPNOutput

from .box_coding import decode_residuals
from .losses import RefinementLoss, RefinementLossConfig
from .target_sampler import RoiTargetConfig, RoiTargetSampler, prepare_rois

__all__ = ["RoiExtractor", "RoiHead", "check_rpn_features"]


def check_rpn_features(required: list[FeatureSpec], features: Mapping[str, PointFeatures]) -> None:
    """The maps a refiner needs are in ``rpn_output.features``, with the declared channels."""
    missing = [s.name for s in required if s.name not in features]
    if missing:
        raise ValueError(f"rpn_output.features: expected maps {[s.name for s in required]}, missing {missing}; "
                         f"offered {sorted(features)}")
    for s in required:
        ch = features[s.name].channels
        if ch != s.channels:
            raise ValueError(f"rpn_output.features[{s.name!r}]: expected {s.channels} channels, got {ch}")


class RoiExtractor(nn.Module):
    """Reads the RPN's feature maps at a flat set of ROIs (a pooling, without parameters of its own).

    Subclasses set ``required_features`` (the maps and channels they read) and implement
    ``forward(features, rois (R, 7), roi_frame (R,) int64, batch_size) -> extracted`` (any structure
    their refiner's encoder understands); ``check_features`` adds checks across maps.
    """

    required_features: list[FeatureSpec]

    def check_features(self, features: Mapping[str, PointFeatures]) -> None:
        """Called once per forward after the names and channels were checked; nothing by default."""


class RoiHead(nn.Module):
    """The skeleton (see the module docstring); a ``Refiner`` of ``apro3d.box_ops.structures``.

    ``forward(rpn_output, gt)``: eval (or no ``gt``) refines every valid proposal in the proposals'
    (B, K) layout (with ``gt`` in eval, the losses are computed on all valid proposals); training
    with ``gt`` re-samples ``targets.rois_per_frame`` ROIs per frame and returns them refined (B, S)
    with ``refine_cls``, ``refine_reg``, ``refine_corner`` (and the auxiliary losses, if any).
    ROIs are detached: the RPN gets no gradient through them.
    """

    extractor: RoiExtractor

    def __init__(self, num_classes: int, targets: RoiTargetConfig, loss: RefinementLossConfig) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.sampler = RoiTargetSampler(targets)
        self.loss = RefinementLoss(loss)

    # -- the parts a refiner provides ------------------------------------------------------------
    def encode_rois(self, extracted: Any, rois: Tensor, labels: Tensor) -> Any:
        """Per-ROI features from what the extractor gave; rois (R, 7), labels (R,) 0-based."""
        raise NotImplementedError

    def run_heads(self, encoded: Any) -> tuple[Tensor, Tensor]:
        """cls logits (R,) and box residuals (R, 7)."""
        raise NotImplementedError

    def auxiliary_losses(self, features: Mapping[str, PointFeatures], gt: GroundTruth) -> dict[str, Tensor]:
        """Losses of auxiliary parts trained beside the refinement (none by default)."""
        return {}

    # -- the flow --------------------------------------------------------------------------------
    def refine(self, features: Mapping[str, PointFeatures], rois: Tensor, labels: Tensor,
               valid: Tensor) -> tuple[Tensor, Tensor]:
        """cls logits (B, K) and residuals (B, K, 7) of the valid ROIs (zeros elsewhere)."""
        b, k = valid.shape
        frame, slot = valid.nonzero(as_tuple=True)
        flat = rois[frame, slot, :7]
        cls = rois.new_zeros((b, k))
        reg = rois.new_zeros((b, k, 7))
        if flat.shape[0] == 0:
            return cls, reg
        extracted = self.extractor(features, flat, frame, b)
        c, r = self.run_heads(self.encode_rois(extracted, flat, labels[frame, slot]))
        return cls.index_put((frame, slot), c.to(cls.dtype)), reg.index_put((frame, slot), r.to(reg.dtype))

    def loss_anchor(self) -> Tensor:
        """A zero attached to every trainable parameter: added to each loss, it gives a batch without
        any ROI a graph autograd can go through, and every parameter a (zero) gradient."""
        return torch.stack([p.sum() for p in self.parameters() if p.requires_grad]).sum() * 0.0

    def forward(self, rpn_output: RPNOutput, gt: GroundTruth | None = None) -> RefinerOutput:
        features = rpn_output.features
        check_rpn_features(self.required_features, features)
        self.extractor.check_features(features)
        rois, labels, valid, targets = prepare_rois(rpn_output.proposals, gt, self.num_classes, self.sampler,
                                                    self.training)
        cls, reg = self.refine(features, rois, labels, valid)
        boxes = torch.where(valid.unsqueeze(-1), decode_residuals(reg, rois), 0.0)
        scores = torch.sigmoid(cls) * valid.to(cls.dtype)
        losses: dict[str, Tensor] = {}
        if targets is not None:
            losses.update(self.loss(cls, reg, targets, anchor=self.loss_anchor()))
            losses.update(self.auxiliary_losses(features, gt))
        return RefinerOutput(boxes=boxes, scores=scores, labels=torch.where(valid, labels, 0), valid=valid,
                             losses=losses)
