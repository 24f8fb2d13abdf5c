"""A torch ``Dataset`` over any frame source, and the collate function that batches frames.

Batches follow DESIGN.md §2: points are flat with a batch index; boxes are padded ``(B, M, 7+)``
with a ``valid`` mask and 0-based labels (padding rows are zeros, never a magic value).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from apro3d.datasets3d.cropping import check_point_cloud_range, crop_to_range
from apro3d.datasets3d.frame import Frame

__all__ = ["FrameBatch", "TorchFrameDataset", "collate_frames", "frame_loader"]


@dataclass(frozen=True)
class FrameBatch:
    """B frames ready for a model.

    points:      (P, F) float32, all frames' points one after another.
    batch_index: (P,) int64, the frame of each point (non-decreasing).
    boxes:       (B, M, 7+) float32 LiDAR boxes, M the largest box count; padding rows are 0.
    labels:      (B, M) int64 0-based class labels; 0 where padded.
    valid:       (B, M) bool, which rows are boxes.
    frames:      the B source frames (ids, calibration, image shapes, DontCare regions, ...).
    """

    points: torch.Tensor
    batch_index: torch.Tensor
    boxes: torch.Tensor
    labels: torch.Tensor
    valid: torch.Tensor
    frames: tuple[Frame, ...]

    @property
    def batch_size(self) -> int:
        return len(self.frames)

    @property
    def frame_ids(self) -> tuple[str, ...]:
        return tuple(f.frame_id for f in self.frames)

    def points_with_batch_index(self) -> torch.Tensor:
        """(P, 1 + F) float32: the batch index as column 0 (OpenPCDet's layout), then the points."""
        return torch.cat([self.batch_index.to(self.points.dtype)[:, None], self.points], dim=1)

    def point_batch(self):
        """The points as ``apro3d.box_ops.structures.PointBatch`` (an RPN's typed input)."""
        from apro3d.box_ops.structures import PointBatch

        return PointBatch(points=self.points, batch_index=self.batch_index.to(torch.int64), batch_size=self.batch_size)

    def ground_truth(self):
        """The boxes as ``apro3d.box_ops.structures.GroundTruth``."""
        from apro3d.box_ops.structures import GroundTruth

        return GroundTruth(boxes=self.boxes, labels=self.labels, valid=self.valid)

    def to(self, device: torch.device | str) -> FrameBatch:
        return FrameBatch(self.points.to(device), self.batch_index.to(device), self.boxes.to(device),
                          self.labels.to(device), self.valid.to(device), self.frames)


def collate_frames(frames: Sequence[Frame]) -> FrameBatch:
    """Batch frames whose ``annotations["label"]`` holds 0-based labels (``KittiDataset[i]`` does).

    All frames must have the same number of point features and of box columns.
    """
    frames = tuple(frames)
    if not frames:
        raise ValueError("frames: expected at least one frame, got an empty sequence")
    n_feat = {f.points.shape[1] for f in frames}
    n_cols = {f.boxes.shape[1] for f in frames}
    if len(n_feat) != 1 or len(n_cols) != 1:
        raise ValueError(f"frames: expected the same point features and box columns in every frame, got "
                         f"point widths {sorted(n_feat)} and box widths {sorted(n_cols)}")
    for f in frames:
        if "label" not in f.annotations:
            raise ValueError(f"frames: frame {f.frame_id} has no annotations['label'] (0-based class "
                             f"labels); take frames from dataset[i], not read_frame")
    b, m, cols = len(frames), max(f.num_boxes for f in frames), n_cols.pop()
    boxes = np.zeros((b, m, cols), dtype=np.float32)
    labels = np.zeros((b, m), dtype=np.int64)
    valid = np.zeros((b, m), dtype=bool)
    for i, f in enumerate(frames):
        k = f.num_boxes
        boxes[i, :k] = f.boxes
        labels[i, :k] = f.annotations["label"]
        valid[i, :k] = True
    points = np.concatenate([f.points for f in frames]).astype(np.float32, copy=False)
    batch_index = np.repeat(np.arange(b, dtype=np.int64), [f.points.shape[0] for f in frames])
    return FrameBatch(torch.from_numpy(np.ascontiguousarray(points)), torch.from_numpy(batch_index),
                      torch.from_numpy(boxes), torch.from_numpy(labels), torch.from_numpy(valid), frames)


class TorchFrameDataset(torch.utils.data.Dataset):
    """A torch ``Dataset`` over a frame source (``KittiDataset``, or any sequence of prepared frames).

    source:       ``len(source)`` and ``source[i] -> Frame`` with ``annotations["label"]``.
    augmentation: optional ``augmentation(frame, rng) -> Frame`` (training only), e.g.
                  ``apro3d.datasets3d.augment.Compose([...])``.
    seed:         with :meth:`set_epoch`, each sample's generator is seeded by
                  ``(seed, epoch, index)``: augmentation is reproducible whatever the worker layout.
    point_cloud_range: a final crop after augmentation (rotation and scaling move points).

    Use :func:`frame_loader` (or a ``DataLoader`` with ``collate_fn=collate_frames``; with workers, a
    ``"spawn"`` or ``"forkserver"`` context — see :func:`frame_loader`).
    """

    def __init__(self, source, augmentation: Callable[[Frame, np.random.Generator], Frame] | None = None,
                 seed: int = 0, point_cloud_range: Sequence[float] | None = None) -> None:
        if not hasattr(source, "__len__") or not hasattr(source, "__getitem__"):
            raise ValueError(f"source: expected a frame source with len() and [i], "
                             f"got {type(source).__name__}")
        self.source = source
        self.augmentation = augmentation
        self.seed = int(seed)
        self.epoch = 0
        self.point_cloud_range = None if point_cloud_range is None else \
            tuple(check_point_cloud_range(point_cloud_range).tolist())

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int) -> Frame:
        frame = self.source[index]
        if self.augmentation is not None:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, int(index)]))
            frame = self.augmentation(frame, rng)
        if self.point_cloud_range is not None:
            frame = crop_to_range(frame, self.point_cloud_range)
        return frame


def frame_loader(dataset, batch_size: int, *, shuffle: bool = False, sampler=None, num_workers: int = 0,
                 drop_last: bool = False, multiprocessing_context: str | None = None,
                 persistent_workers: bool | None = None, **kwargs) -> torch.utils.data.DataLoader:
    """A ``DataLoader`` of :class:`FrameBatch` (``collate_fn=collate_frames``).

    With ``num_workers > 0`` the workers start by ``"spawn"`` unless told otherwise: numba's
    parallel kernels (ray casting, points-in-boxes, IoU) run on GNU OpenMP where numba picks it, and
    a process that forks after using GNU OpenMP kills its children at their first parallel call
    ("fork() called from a process already using GNU OpenMP"). Workers are kept between epochs by
    default, so the start-up cost is paid once. Other keyword arguments go to ``DataLoader``.
    """
    if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
        raise ValueError(f"batch_size: expected an integer >= 1, got {batch_size!r}")
    if num_workers and multiprocessing_context is None:
        multiprocessing_context = "spawn"
    if persistent_workers is None:
        persistent_workers = num_workers > 0
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=shuffle, sampler=sampler, num_workers=num_workers,
        collate_fn=collate_frames, drop_last=drop_last,
        multiprocessing_context=multiprocessing_context if num_workers else None,
        persistent_workers=persistent_workers, **kwargs)
