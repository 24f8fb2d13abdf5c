"""PointRCNN's first stage as a region proposal network: sampled points -> PointNet++ -> point head.

``PointRCNNRPN`` fulfils the ``RPN`` protocol of ``apro3d.box_ops.structures``:

1. **Input sampling** (OpenPCDet ``sample_points`` + ``shuffle_points``): each frame is brought to
   exactly ``num_points`` points. With more, all points at depth >= ``near_depth`` (40 m) are kept
   when they are fewer than ``num_points`` and the rest is drawn without replacement from the near
   ones, otherwise ``num_points`` are drawn from all; with fewer, every point is kept and a random
   permutation of them is repeated to fill up. The result is shuffled. Training draws from torch's
   global generator; eval mode from a generator seeded with ``eval_seed`` afresh for every frame, so
   that inference is deterministic and does not depend on a frame's position in the batch.
2. ``PointNet2MSG`` (``backbone_3d``) -> 128 features per sampled point.
3. ``PointHeadBox`` (``point_head``) -> per-point class logits and boxes; focal + smooth-L1 losses.
4. Proposals: per frame best class probability, BEV NMS (train 9000 -> 512 at 0.8, test 9000 -> 100
   at 0.85), padded with ``valid``.

Feature maps offered to a refiner: ``point_features`` (the backbone's 128 channels, stride 1) and
``point_scores`` (1 channel: the best class probability of each point, what PointRCNN's head pools).
Both are at the sampled points, in the order of frames.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from apro3d.box_ops.structures import Detections, GroundTruth, PointBatch, PointFeatures, RPNOutput, packed_points

from .point_head_box import PointHeadBox, PointHeadBoxConfig
from .pointnet2_msg import PointNet2MSG, PointNet2MSGConfig
from .post_processing import DetectionPostProcessor, PostProcessConfig, PredictAlone
from .proposal_layer import NMSConfig, ProposalConfig, ProposalLayer

__all__ = ["PointSamplingConfig", "PointRCNNConfig", "PointRCNNForward", "PointRCNNRPN",
           "sample_frame_points", "pointrcnn_rpn_from_openpcdet"]


@dataclass(frozen=True)
class PointSamplingConfig:
    """Points per frame fed to the backbone (OpenPCDet: 16384 in training and test)."""

    num_points_train: int = 16384
    num_points_test: int = 16384
    near_depth: float = 40.0
    eval_seed: int = 0

    def __post_init__(self) -> None:
        for name in ("num_points_train", "num_points_test"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive int, got {v!r}")
        if not self.near_depth > 0:
            raise ValueError(f"near_depth: expected > 0, got {self.near_depth!r}")


@dataclass(frozen=True)
class PointRCNNConfig:
    """Everything that defines PointRCNN's RPN. Defaults: OpenPCDet ``pointrcnn.yaml`` (KITTI)."""

    class_names: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
    point_cloud_range: tuple[float, float, float, float, float, float] = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
    num_point_features: int = 4
    sampling: PointSamplingConfig = field(default_factory=PointSamplingConfig)
    backbone: PointNet2MSGConfig = field(default_factory=PointNet2MSGConfig)
    head: PointHeadBoxConfig = field(default_factory=PointHeadBoxConfig)
    proposals: ProposalConfig = field(default_factory=lambda: ProposalConfig(
        train=NMSConfig(9000, 512, 0.8), test=NMSConfig(9000, 100, 0.85)))
    #: the RPN used alone as a detector (``predict``): OpenPCDet's final POST_PROCESSING
    post_processing: PostProcessConfig = field(default_factory=lambda: PostProcessConfig(
        score_threshold=0.1, nms=NMSConfig(4096, 500, 0.1)))

    def __post_init__(self) -> None:
        if not self.class_names or len(set(self.class_names)) != len(self.class_names):
            raise ValueError(f"class_names: expected distinct names, got {self.class_names}")
        if len(self.class_names) != self.head.num_classes:
            raise ValueError(f"head.mean_sizes: expected one size per class of {list(self.class_names)}, "
                             f"got {self.head.num_classes}")
        pcr = self.point_cloud_range
        if len(pcr) != 6 or not all(pcr[i] < pcr[i + 3] for i in range(3)):
            raise ValueError(f"point_cloud_range: expected [x0, y0, z0, x1, y1, z1] with lo < hi, got {pcr}")
        if not isinstance(self.num_point_features, int) or self.num_point_features < 3:
            raise ValueError(f"num_point_features: expected an int >= 3, got {self.num_point_features!r}")
        first = self.backbone.npoints[0]
        for name in ("num_points_train", "num_points_test"):
            if getattr(self.sampling, name) < first:
                raise ValueError(f"sampling.{name}: expected >= backbone.npoints[0] = {first}, got "
                                 f"{getattr(self.sampling, name)}")

    @property
    def box_size(self) -> int:
        return 7

    @property
    def num_classes(self) -> int:
        return len(self.class_names)


def sample_frame_points(points: Tensor, num_points: int, near_depth: float,
                        generator: torch.Generator | None = None) -> Tensor:
    """Indices (num_points,) int64 into one frame's ``points`` (n, 3+), n >= 1 (see the module doc).

    ``generator`` is a CPU generator (None: torch's global one); indices are on ``points``' device.
    """
    n = points.shape[0]
    if n == 0:
        raise ValueError("points: a frame has no point; PointRCNN samples a fixed number from each frame")
    dev = points.device

    def perm(k: int) -> Tensor:
        return torch.randperm(k, generator=generator).to(dev)

    if n > num_points:
        depth = points[:, :3].detach().norm(dim=1)
        far = (depth >= near_depth).nonzero().view(-1)
        near = (depth < near_depth).nonzero().view(-1)
        if num_points > far.numel():
            choice = torch.cat([near[perm(near.numel())[: num_points - far.numel()]], far])
        else:
            choice = perm(n)[:num_points]
    else:
        base = torch.arange(n, device=dev)
        extra = base[perm(n)][torch.arange(num_points - n, device=dev) % n]
        choice = torch.cat([base, extra])
    return choice[perm(num_points)]


@dataclass(frozen=True)
class PointRCNNForward:
    """What one forward computes, per frame (B frames, N sampled points each):
    xyz (B, N, 3), point_features (B, N, 128), cls_logits (B, N, C), box_codes (B, N, 8), boxes (B, N, 7)."""

    xyz: Tensor
    point_features: Tensor
    cls_logits: Tensor
    box_codes: Tensor
    boxes: Tensor

    def flat(self, name: str) -> Tensor:
        t = getattr(self, name)
        return t.reshape(-1, t.shape[-1])

    def batch_index(self) -> Tensor:
        b, n = self.xyz.shape[:2]
        return torch.arange(b, device=self.xyz.device).repeat_interleave(n)


class PointRCNNRPN(PredictAlone, nn.Module):
    """PointRCNN region proposal network (``RPN`` protocol).

    ``forward(points (N, 1 + F) [frame, x, y, z, feats...], batch_size, gt=None) -> RPNOutput``; with
    ``gt``, ``losses`` holds ``point_cls`` and ``point_box``. ``predict(points, batch_size)``: the RPN
    alone as a detector (eval mode, ``config.post_processing``). Submodule names (``backbone_3d``,
    ``point_head``) are OpenPCDet's: ``pointrcnn_rpn_from_openpcdet`` keeps their keys.
    """

    def __init__(self, config: PointRCNNConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or PointRCNNConfig()
        self.backbone_3d = PointNet2MSG(cfg.num_point_features - 3, cfg.backbone)
        self.point_head = PointHeadBox(self.backbone_3d.out_channels, cfg.head)
        self.proposal_layer = ProposalLayer(cfg.proposals)

    @property
    def feature_channels(self) -> dict[str, int]:
        return {"point_features": self.backbone_3d.out_channels, "point_scores": 1}

    @property
    def feature_strides(self) -> dict[str, int]:
        return {"point_features": 1, "point_scores": 1}

    # -- stages ----------------------------------------------------------------------------------
    def sample(self, points: Tensor, batch_size: int) -> Tensor:
        """(B, num_points, F) points (frame column dropped) sampled per frame."""
        cfg = self.config
        f = cfg.num_point_features
        if points.ndim != 2 or points.shape[1] != 1 + f or not points.is_floating_point():
            raise ValueError(f"points: expected a float (N, {1 + f}) tensor [frame, x, y, z, ...], got shape "
                             f"{tuple(points.shape)} dtype {points.dtype}")
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size: expected a positive int, got {batch_size!r}")
        frame = points[:, 0].long()
        if points.shape[0] and (int(frame.min()) < 0 or int(frame.max()) >= batch_size):
            raise ValueError(f"points[:, 0]: expected frame indices in [0, {batch_size}), got range "
                             f"[{int(frame.min())}, {int(frame.max())}]")
        s = cfg.sampling
        num = s.num_points_train if self.training else s.num_points_test
        out = []
        for b in range(batch_size):
            pts = points[frame == b, 1:]
            gen = None if self.training else torch.Generator().manual_seed(s.eval_seed)
            if pts.shape[0] == 0:
                raise ValueError(f"points: frame {b} of {batch_size} has no point")
            out.append(pts[sample_frame_points(pts, num, s.near_depth, gen)])
        return torch.stack(out)

    def run(self, points: Tensor | PointBatch, batch_size: int | None = None) -> PointRCNNForward:
        points, batch_size = packed_points(points, batch_size)
        sampled = self.sample(points, batch_size)
        xyz = sampled[..., :3].contiguous()
        extra = sampled[..., 3:].transpose(1, 2).contiguous() if sampled.shape[-1] > 3 else None
        feats = self.backbone_3d(xyz, extra).transpose(1, 2).contiguous()  # (B, N, C)
        b, n, c = feats.shape
        cls, codes = self.point_head(feats.reshape(b * n, c))
        boxes = self.point_head.decode(codes, xyz.reshape(b * n, 3), cls)
        return PointRCNNForward(xyz=xyz, point_features=feats, cls_logits=cls.reshape(b, n, -1),
                                box_codes=codes.reshape(b, n, -1), boxes=boxes.reshape(b, n, -1))

    def point_feature_maps(self, out: PointRCNNForward) -> dict[str, PointFeatures]:
        xyz, bi = out.flat("xyz"), out.batch_index()
        scores = torch.sigmoid(out.flat("cls_logits")).max(dim=1, keepdim=True).values
        return {"point_features": PointFeatures(xyz, out.flat("point_features"), bi, 1),
                "point_scores": PointFeatures(xyz, scores, bi, 1)}

    def losses(self, out: PointRCNNForward, gt: GroundTruth, batch_size: int) -> dict[str, Tensor]:
        if gt.boxes.shape[0] != batch_size:
            raise ValueError(f"gt: expected {batch_size} frames like batch_size, got {gt.boxes.shape[0]}")
        targets = self.point_head.targets(out.flat("xyz").detach(), out.batch_index(), gt)
        return self.point_head.loss(out.flat("cls_logits"), out.flat("box_codes"), targets)

    def forward(self, points: Tensor | PointBatch, batch_size: int | None = None,
                gt: GroundTruth | None = None) -> RPNOutput:
        points, batch_size = packed_points(points, batch_size)
        out = self.run(points, batch_size)
        losses = self.losses(out, gt, batch_size) if gt is not None else {}
        proposals = self.proposal_layer(out.boxes, out.cls_logits)
        return RPNOutput(proposals=proposals, features=self.point_feature_maps(out), losses=losses)

    def detections(self, out) -> list[Detections]:
        """A forward's dense boxes through ``config.post_processing`` (score threshold + NMS)."""
        return DetectionPostProcessor(self.config.post_processing)(out.boxes, out.cls_logits)


def pointrcnn_rpn_from_openpcdet(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The ``PointRCNNRPN`` state dict from a whole OpenPCDet PointRCNN ``model_state`` (or a
    checkpoint dict holding one): its ``backbone_3d.*`` and ``point_head.*`` entries, keys and
    layouts unchanged; ``roi_head.*`` and anything else are ignored."""
    sd = state_dict.get("model_state", state_dict) if isinstance(state_dict, Mapping) else state_dict
    if not isinstance(sd, Mapping):
        raise ValueError(f"state_dict: expected a mapping of names to tensors, got {type(state_dict).__name__}")
    out = {k: v for k, v in sd.items() if k.startswith(("backbone_3d.", "point_head."))}
    for prefix in ("backbone_3d.", "point_head."):
        if not any(k.startswith(prefix) for k in out):
            raise ValueError(f"state_dict: expected OpenPCDet PointRCNN keys starting with {prefix!r}, "
                             f"found none (first keys: {list(sd)[:5]})")
    return out
