"""The typed contract between a region proposal network and a refinement stage.

This module is the only part of ``box_ops`` that needs torch; it lives here so that both the RPN
package (``voxel_backbones``) and the refiner package (``roi_refiners``) can import it without
depending on each other.

Shapes (``B`` frames, ``K`` proposals per frame, ``M`` ground-truth boxes per frame, ``N`` points):

``PointFeatures``  xyz (N, 3) metres, features (N, C), batch_index (N,) int64, stride: int
``Proposals``      boxes (B, K, 7+), scores (B, K), labels (B, K) int64 0-based, valid (B, K) bool
``RPNOutput``      proposals, features: Mapping[str, PointFeatures], losses: dict[str, Tensor]
``GroundTruth``    boxes (B, M, 7+), labels (B, M) int64 0-based, valid (B, M) bool
``RefinerOutput``  boxes (B, K, 7+), scores (B, K), labels (B, K), valid (B, K), losses
``Detections``     one frame: boxes (n, 7+), scores (n,), labels (n,)

Padding is explicit: a slot whose ``valid`` is False carries no meaning, whatever its values.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = [
    "PointBatch",
    "packed_points",
    "PointFeatures",
    "Proposals",
    "RPNOutput",
    "GroundTruth",
    "RefinerOutput",
    "Detections",
    "FeatureSpec",
    "check_feature_specs",
    "RPNConfig",
    "RPN",
    "Refiner",
    "eval_mode",
]


def _fail(cls: str, name: str, want: str, got: Tensor) -> None:
    raise ValueError(f"{cls}.{name}: expected {want}, got shape {tuple(got.shape)} "
                     f"dtype {got.dtype} device {got.device}")


def _check_padded(cls: str, boxes: Tensor, scores: Tensor, labels: Tensor, valid: Tensor) -> None:
    if boxes.ndim != 3 or boxes.shape[-1] < 7 or not boxes.is_floating_point():
        _fail(cls, "boxes", "a float (B, K, >=7) tensor", boxes)
    bk = tuple(boxes.shape[:2])
    if tuple(scores.shape) != bk or not scores.is_floating_point():
        _fail(cls, "scores", f"a float tensor of shape {bk}", scores)
    if tuple(labels.shape) != bk or labels.dtype != torch.int64:
        _fail(cls, "labels", f"an int64 tensor of shape {bk}", labels)
    if tuple(valid.shape) != bk or valid.dtype != torch.bool:
        _fail(cls, "valid", f"a bool tensor of shape {bk}", valid)
    for name, t in (("scores", scores), ("labels", labels), ("valid", valid)):
        if t.device != boxes.device:
            _fail(cls, name, f"device {boxes.device} like boxes", t)


@dataclass(frozen=True)
class PointBatch:
    """An RPN's input: the raw points of ``batch_size`` frames, flat, with an integer frame index.

    ``points`` (N, F) float: x, y, z, then the point features; ``batch_index`` (N,) int64 in
    [0, batch_size). ``packed()`` is OpenPCDet's (N, 1 + F) layout with the index as column 0;
    ``from_packed`` reads that layout back, checking once that column 0 holds whole frame numbers.
    """

    points: Tensor
    batch_index: Tensor
    batch_size: int

    def __post_init__(self) -> None:
        if not isinstance(self.points, Tensor) or self.points.ndim != 2 or self.points.shape[1] < 3 \
                or not self.points.is_floating_point():
            if not isinstance(self.points, Tensor):
                raise ValueError(f"PointBatch.points: expected a float (N, >=3) tensor, got "
                                 f"{type(self.points).__name__}")
            _fail("PointBatch", "points", "a float (N, >=3) tensor", self.points)
        n = self.points.shape[0]
        if not isinstance(self.batch_index, Tensor) or tuple(self.batch_index.shape) != (n,) \
                or self.batch_index.dtype != torch.int64:
            if not isinstance(self.batch_index, Tensor):
                raise ValueError(f"PointBatch.batch_index: expected an int64 ({n},) tensor, got "
                                 f"{type(self.batch_index).__name__}")
            _fail("PointBatch", "batch_index", f"an int64 ({n},) tensor", self.batch_index)
        if self.batch_index.device != self.points.device:
            _fail("PointBatch", "batch_index", f"device {self.points.device} like points", self.batch_index)
        if isinstance(self.batch_size, bool) or not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ValueError(f"PointBatch.batch_size: expected a positive int, got {self.batch_size!r}")
        if n and (int(self.batch_index.min()) < 0 or int(self.batch_index.max()) >= self.batch_size):
            raise ValueError(f"PointBatch.batch_index: expected frame indices in [0, {self.batch_size}), got "
                             f"range [{int(self.batch_index.min())}, {int(self.batch_index.max())}]")

    @property
    def num_point_features(self) -> int:
        return int(self.points.shape[1])

    def packed(self) -> Tensor:
        """(N, 1 + F) in the points' dtype, the frame index as column 0."""
        return torch.cat([self.batch_index.to(self.points.dtype)[:, None], self.points], dim=1)

    @classmethod
    def from_packed(cls, points: Tensor, batch_size: int) -> PointBatch:
        """The batch of a (N, 1 + F) float tensor whose column 0 is the frame index."""
        if not isinstance(points, Tensor) or points.ndim != 2 or points.shape[1] < 4 or not points.is_floating_point():
            got = f"shape {tuple(points.shape)} dtype {points.dtype}" if isinstance(points, Tensor) \
                else type(points).__name__
            raise ValueError(f"points: expected a float (N, 1 + F) tensor [frame, x, y, z, ...], got {got}")
        frame = points[:, 0]
        if points.shape[0] and bool((frame != frame.round()).any()):
            raise ValueError("points[:, 0]: expected whole frame numbers, got fractions")
        return cls(points[:, 1:], frame.long(), batch_size)


def packed_points(points: Tensor | PointBatch, batch_size: int | None) -> tuple[Tensor, int]:
    """An RPN's input as ``(packed (N, 1 + F) points, batch_size)``: a ``PointBatch`` (then
    ``batch_size`` is None or its own), or the packed layout with its ``batch_size``."""
    if isinstance(points, PointBatch):
        if batch_size is not None and batch_size != points.batch_size:
            raise ValueError(f"batch_size: expected None or the PointBatch's {points.batch_size}, got {batch_size!r}")
        return points.packed(), points.batch_size
    if batch_size is None:
        raise ValueError("batch_size: expected the number of frames with packed (N, 1 + F) points, got None")
    return points, batch_size


@dataclass(frozen=True)
class PointFeatures:
    """A feature map read as a point set.

    For a sparse voxel map, ``xyz`` are voxel centres in metres:
    ``((w, h, d) + 0.5) * voxel_size * stride + range_min``.
    """

    xyz: Tensor  # (N, 3) float
    features: Tensor  # (N, C) float
    batch_index: Tensor  # (N,) int64, frame of each point, in [0, B)
    stride: int  # down-sampling factor relative to the voxel grid (1 for raw points)

    def __post_init__(self) -> None:
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3 or not self.xyz.is_floating_point():
            _fail("PointFeatures", "xyz", "a float (N, 3) tensor", self.xyz)
        n = self.xyz.shape[0]
        if self.features.ndim != 2 or self.features.shape[0] != n or not self.features.is_floating_point():
            _fail("PointFeatures", "features", f"a float ({n}, C) tensor", self.features)
        if tuple(self.batch_index.shape) != (n,) or self.batch_index.dtype != torch.int64:
            _fail("PointFeatures", "batch_index", f"an int64 ({n},) tensor", self.batch_index)
        for name in ("features", "batch_index"):
            t = getattr(self, name)
            if t.device != self.xyz.device:
                _fail("PointFeatures", name, f"device {self.xyz.device} like xyz", t)
        if not isinstance(self.stride, int) or self.stride < 1:
            raise ValueError(f"PointFeatures.stride: expected a positive int, got {self.stride!r}")

    @property
    def channels(self) -> int:
        return int(self.features.shape[1])

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass(frozen=True)
class Proposals:
    boxes: Tensor  # (B, K, 7+)
    scores: Tensor  # (B, K)
    labels: Tensor  # (B, K) int64, 0-based
    valid: Tensor  # (B, K) bool

    def __post_init__(self) -> None:
        _check_padded("Proposals", self.boxes, self.scores, self.labels, self.valid)

    @property
    def batch_size(self) -> int:
        return int(self.boxes.shape[0])


@dataclass(frozen=True)
class GroundTruth:
    boxes: Tensor  # (B, M, 7+)
    labels: Tensor  # (B, M) int64, 0-based
    valid: Tensor  # (B, M) bool

    def __post_init__(self) -> None:
        _check_padded("GroundTruth", self.boxes, self.boxes.new_zeros(self.boxes.shape[:2]),
                      self.labels, self.valid)


@dataclass(frozen=True)
class RPNOutput:
    proposals: Proposals
    features: Mapping[str, PointFeatures]
    losses: dict[str, Tensor] = field(default_factory=dict)


@dataclass(frozen=True)
class RefinerOutput:
    boxes: Tensor  # (B, K, 7+)
    scores: Tensor  # (B, K)
    labels: Tensor  # (B, K) int64
    valid: Tensor  # (B, K) bool
    losses: dict[str, Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_padded("RefinerOutput", self.boxes, self.scores, self.labels, self.valid)


@dataclass(frozen=True)
class Detections:
    """Final detections of one frame."""

    boxes: Tensor  # (n, 7+)
    scores: Tensor  # (n,)
    labels: Tensor  # (n,) int64, 0-based

    def __post_init__(self) -> None:
        if self.boxes.ndim != 2 or self.boxes.shape[1] < 7:
            _fail("Detections", "boxes", "a float (n, >=7) tensor", self.boxes)
        n = self.boxes.shape[0]
        if tuple(self.scores.shape) != (n,):
            _fail("Detections", "scores", f"a ({n},) tensor", self.scores)
        if tuple(self.labels.shape) != (n,) or self.labels.dtype != torch.int64:
            _fail("Detections", "labels", f"an int64 ({n},) tensor", self.labels)

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


@dataclass(frozen=True)
class FeatureSpec:
    """What a refiner needs from one named feature map: its channel count."""

    name: str
    channels: int


def check_feature_specs(needed: list[FeatureSpec], offered: Mapping[str, int]) -> None:
    """Fail at model build time when an RPN does not offer the maps and channels a refiner needs.

    ``offered`` maps feature-map names to channel counts (an RPN's ``feature_channels``).
    """
    for spec in needed:
        if spec.name not in offered:
            raise ValueError(f"refiner needs feature map {spec.name!r} ({spec.channels} channels); "
                             f"the RPN offers {dict(offered)}")
        if offered[spec.name] != spec.channels:
            raise ValueError(f"refiner needs feature map {spec.name!r} with {spec.channels} channels; "
                             f"the RPN offers {offered[spec.name]} (all offered: {dict(offered)})")


# --------------------------------------------------------------------------------------------
# The two module protocols. They are documentation and static typing only (``typing.Protocol``);
# implementations are plain ``torch.nn.Module`` subclasses.
# --------------------------------------------------------------------------------------------

from typing import Protocol, runtime_checkable  # noqa: E402


@runtime_checkable
class RPNConfig(Protocol):
    """What every RPN's configuration offers the app (a two-stage detector reads these, never the
    RPN-specific fields)."""

    @property
    def class_names(self) -> tuple[str, ...]: ...  # the labels' names, label i = class_names[i]

    @property
    def point_cloud_range(self) -> tuple[float, ...]: ...  # (x0, y0, z0, x1, y1, z1) metres

    @property
    def num_point_features(self) -> int: ...  # F of the points (x, y, z and the rest)

    @property
    def box_size(self) -> int: ...  # box columns: 7, or 9 with velocity


@runtime_checkable
class RPN(Protocol):
    """A region proposal network.

    ``points``: (N, 1 + F) float, column 0 the frame index in [0, batch_size), then x, y, z, features.
    With ``gt`` given (training), ``RPNOutput.losses`` holds the RPN's own losses; proposals follow
    the module's train/eval NMS settings according to ``self.training``. ``predict`` is the RPN alone
    as a detector: eval mode (``eval_mode``), no gradient, its own post-processing.
    """

    #: names -> channel counts of the ``PointFeatures`` maps this RPN offers in ``RPNOutput.features``
    feature_channels: Mapping[str, int]
    config: RPNConfig

    def __call__(self, points: Tensor, batch_size: int, gt: GroundTruth | None = None) -> RPNOutput: ...

    def predict(self, points: Tensor, batch_size: int) -> list[Detections]: ...


@runtime_checkable
class Refiner(Protocol):
    """A second stage that refines an RPN's proposals from its feature maps."""

    #: the feature maps (names and channels) this refiner reads; checked against
    #: ``RPN.feature_channels`` by ``check_feature_specs`` when a detector is built
    required_features: list[FeatureSpec]

    def __call__(self, rpn_output: RPNOutput, gt: GroundTruth | None = None) -> RefinerOutput: ...


# --------------------------------------------------------------------------------------------
# running a module in eval mode
# --------------------------------------------------------------------------------------------

from collections.abc import Iterator  # noqa: E402
from contextlib import contextmanager  # noqa: E402


@contextmanager
def eval_mode(module: torch.nn.Module) -> Iterator[torch.nn.Module]:
    """``with eval_mode(model): ...`` runs ``model`` in eval mode and gives every submodule back the
    train/eval mode it had, also when the body raises."""
    modes = [(m, m.training) for m in module.modules()]
    module.eval()
    try:
        yield module
    finally:
        for m, training in modes:
            m.training = training
