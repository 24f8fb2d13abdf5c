"""Point-cloud-range crop of a frame (torch-free, shared by the readers and the torch wrapper)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from apro3d.datasets3d.frame import Frame

__all__ = ["crop_to_range", "check_point_cloud_range"]


def check_point_cloud_range(point_cloud_range: Sequence[float]) -> np.ndarray:
    """(6,) float64 ``(x_min, y_min, z_min, x_max, y_max, z_max)``; ``ValueError`` unless max > min."""
    try:
        pcr = np.asarray(point_cloud_range, dtype=np.float64)
    except (TypeError, ValueError):
        pcr = np.zeros(0)
    if pcr.shape != (6,) or not np.all(pcr[3:] > pcr[:3]):
        raise ValueError(f"point_cloud_range: expected (x_min, y_min, z_min, x_max, y_max, z_max) with "
                         f"max > min, got {point_cloud_range}")
    return pcr


def crop_to_range(frame: Frame, point_cloud_range: Sequence[float]) -> Frame:
    """Points inside ``[min, max)`` of ``(x_min, y_min, z_min, x_max, y_max, z_max)``; boxes whose
    centre's x, y lie in that range (the box-centre rule of OpenPCDet's range mask)."""
    pcr = check_point_cloud_range(point_cloud_range)
    p = frame.points
    keep = np.all((p[:, :3] >= pcr[:3]) & (p[:, :3] < pcr[3:]), axis=1)
    c = frame.boxes[:, :2]
    boxes_kept = frame.select_boxes(np.all((c >= pcr[:2]) & (c < pcr[3:5]), axis=1))
    return boxes_kept.with_points(np.ascontiguousarray(p[keep]))
