"""A two-stage detector: any RPN of the contract, then any refiner of the contract.

``TwoStageDetector(rpn, refiner)`` checks at construction that the refiner's required feature maps
and channels are offered by the RPN (``check_feature_specs``), so a mismatch fails when the model
is built, naming what was offered. Training is end to end: the returned ``loss`` is the sum of the
RPN's losses and the refiner's (refinement and auxiliary) losses; ``predict`` gives per-frame
``Detections`` after the refiner's boxes are score-thresholded and class-agnostically NMS-ed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from apro3d.box_ops.structures import (
    Detections,
    GroundTruth,
    PointBatch,
    RefinerOutput,
    RPNOutput,
    check_feature_specs,
    eval_mode,
)
from apro3d.roi_refiners.postprocess import PostProcessConfig, select_detections

__all__ = ["TwoStageOutput", "TwoStageDetector"]


@dataclass(frozen=True)
class TwoStageOutput:
    """``losses``: every loss by name, the RPN's prefixed ``rpn.`` and the refiner's ``refiner.``;
    ``loss``: their sum (``None`` without ground truth)."""

    rpn: RPNOutput
    refined: RefinerOutput
    losses: dict[str, Tensor] = field(default_factory=dict)
    loss: Tensor | None = None


class TwoStageDetector(nn.Module):
    def __init__(self, rpn: nn.Module, refiner: nn.Module, post_processing: PostProcessConfig | None = None):
        super().__init__()
        for name, obj, attr in (("rpn", rpn, "feature_channels"), ("refiner", refiner, "required_features")):
            if not isinstance(obj, nn.Module) or not hasattr(obj, attr):
                raise ValueError(
                    f"{name}: expected a torch.nn.Module with a {attr!r} attribute, got {type(obj).__name__}"
                )
        check_feature_specs(refiner.required_features, rpn.feature_channels)
        self.rpn = rpn
        self.refiner = refiner
        self.post_processing = post_processing or PostProcessConfig()
        self.rpn_frozen = False

    def freeze_rpn(self) -> TwoStageDetector:
        """Train the refiner alone on a fixed RPN: the RPN's parameters stop requiring gradients and its
        BatchNorm layers stay in eval mode (running statistics fixed) whatever ``train()`` says; the
        RPN still runs its training-time proposal settings and losses (constants then: logged, not
        learned from). For the check "the refiner on a frozen, converged RPN vs that RPN's own head"."""
        for p in self.rpn.parameters():
            p.requires_grad_(False)
        self.rpn_frozen = True
        return self.train(self.training)

    def train(self, mode: bool = True) -> TwoStageDetector:
        super().train(mode)
        if self.rpn_frozen:
            for m in self.rpn.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self

    def forward(self, points: Tensor | PointBatch, batch_size: int | None = None,
                gt: GroundTruth | None = None) -> TwoStageOutput:
        """points: a ``PointBatch``, or (N, 1 + F) with the frame index in column 0 and ``batch_size``
        (the RPN contract)."""
        rpn_out = self.rpn(points, batch_size, gt)
        refined = self.refiner(rpn_out, gt)
        losses = {f"rpn.{k}": v for k, v in rpn_out.losses.items()}
        losses.update({f"refiner.{k}": v for k, v in refined.losses.items()})
        loss = (
            torch.stack([v.reshape(()) for v in losses.values()]).sum() if gt is not None and losses else None
        )
        return TwoStageOutput(rpn=rpn_out, refined=refined, losses=losses, loss=loss)

    @torch.no_grad()
    def predict(self, points: Tensor | PointBatch, batch_size: int | None = None) -> list[Detections]:
        """Per-frame detections in eval mode (restores the previous train/eval mode afterwards)."""
        with eval_mode(self):
            out = self(points, batch_size)
        return select_detections(out.refined, self.post_processing)
