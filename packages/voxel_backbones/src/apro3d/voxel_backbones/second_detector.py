"""SECOND alone as a single-stage detector: the RPN's dense predictions, score-thresholded and NMS-ed."""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor, nn

from apro3d.box_ops.structures import Detections, GroundTruth, PointBatch, packed_points

from .second import SECONDRPN, SECONDConfig

__all__ = ["SECONDOutput", "SECONDDetector"]


@dataclass(frozen=True)
class SECONDOutput:
    """``detections``: one ``Detections`` per frame (computed in eval mode; ``None`` while training);
    ``losses``: ``rpn_cls``, ``rpn_loc``, ``rpn_dir`` when ground truth was given."""

    detections: list[Detections] | None
    losses: dict[str, Tensor] = field(default_factory=dict)


class SECONDDetector(nn.Module):
    """``forward(points, batch_size, gt=None) -> SECONDOutput``. Its weights live under ``rpn.``."""

    def __init__(self, config: SECONDConfig) -> None:
        super().__init__()
        self.config = config
        self.rpn = SECONDRPN(config)

    def forward(self, points: Tensor | PointBatch, batch_size: int | None = None,
                gt: GroundTruth | None = None) -> SECONDOutput:
        points, batch_size = packed_points(points, batch_size)
        out = self.rpn.run(points, batch_size)
        losses = self.rpn.losses(out, gt, batch_size) if gt is not None else {}
        detections = None if self.training else self.rpn.detections(out)
        return SECONDOutput(detections=detections, losses=losses)

    def predict(self, points: Tensor | PointBatch, batch_size: int | None = None) -> list[Detections]:
        """Per-frame detections in eval mode: ``SECONDRPN.predict``, the one copy of it."""
        return self.rpn.predict(points, batch_size)

    def load_openpcdet(self, state_dict, *, skip_prefixes: tuple[str, ...] = ()) -> None:
        """Load an OpenPCDet SECOND checkpoint's ``model_state`` (strict; see ``convert``)."""
        self.rpn.load_openpcdet(state_dict, skip_prefixes=skip_prefixes)
