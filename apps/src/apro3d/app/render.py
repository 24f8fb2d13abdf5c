"""Pictures of a frame: a bird's-eye-view PNG (Pillow) and a 3D ``.glb`` scene (trimesh).

Pillow and trimesh are well-kept libraries that write valid PNG and glTF-binary files; writing
either format by hand would buy nothing.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from apro3d.box_ops import bev_corners, corners

from ._io import atomic_write

__all__ = ["render_bev", "render_glb"]

GT_COLOUR = (60, 220, 90)
PRED_COLOUR = (255, 70, 60)


def render_bev(
    path: str | os.PathLike,
    points: np.ndarray,
    *,
    gt_boxes: np.ndarray | None = None,
    pred_boxes: np.ndarray | None = None,
    pred_scores: np.ndarray | None = None,
    extent: Sequence[float] = (0.0, -40.0, 70.4, 40.0),
    pixels_per_metre: float = 10.0,
    title: str | None = None,
) -> Path:
    """Draw points (grey by height), GT boxes (green) and predictions (red, with scores) from above.

    ``extent`` = (x_min, y_min, x_max, y_max) in metres; +x points up in the picture, +y left.
    """
    from PIL import Image, ImageDraw

    x0, y0, x1, y1 = (float(v) for v in extent)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"extent: expected (x_min, y_min, x_max, y_max) with max > min, got {extent}")
    width = int(round((y1 - y0) * pixels_per_metre))
    height = int(round((x1 - x0) * pixels_per_metre))
    image = Image.new("RGB", (width, height), (12, 12, 16))
    draw = ImageDraw.Draw(image)

    def to_px(xy: np.ndarray) -> np.ndarray:
        u = (y1 - xy[..., 1]) * pixels_per_metre
        v = (x1 - xy[..., 0]) * pixels_per_metre
        return np.stack([u, v], axis=-1)

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points: expected shape (N, >=3), got {pts.shape}")
    keep = (pts[:, 0] >= x0) & (pts[:, 0] < x1) & (pts[:, 1] >= y0) & (pts[:, 1] < y1)
    pts = pts[keep]
    if len(pts):
        px = to_px(pts[:, :2]).astype(np.int64)
        px[:, 0] = np.clip(px[:, 0], 0, width - 1)
        px[:, 1] = np.clip(px[:, 1], 0, height - 1)
        z = np.clip((pts[:, 2] + 2.5) / 3.5, 0.0, 1.0)
        shade = (70 + 185 * z).astype(np.uint8)
        canvas = np.asarray(image).copy()
        canvas[px[:, 1], px[:, 0]] = shade[:, None]
        image = Image.fromarray(canvas)
        draw = ImageDraw.Draw(image)

    def draw_boxes(boxes: np.ndarray, colour, scores=None) -> None:
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, np.shape(boxes)[-1] if np.ndim(boxes) else 7)
        if not len(boxes):
            return
        quads = to_px(bev_corners(boxes[:, :7]))
        # heading tick: from the centre to the middle of the front face
        half = boxes[:, 3] / 2
        front = to_px(boxes[:, :2] + np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], 1) * half[:, None])
        centre = to_px(boxes[:, :2])
        for i, quad in enumerate(quads):
            poly = [tuple(p) for p in quad]
            draw.line(poly + [poly[0]], fill=colour, width=2)
            draw.line([tuple(centre[i]), tuple(front[i])], fill=colour, width=1)
            if scores is not None:
                draw.text((float(quad[:, 0].max()) + 2, float(quad[:, 1].min())), f"{scores[i]:.2f}",
                          fill=colour)

    if gt_boxes is not None:
        draw_boxes(gt_boxes, GT_COLOUR)
    if pred_boxes is not None:
        draw_boxes(pred_boxes, PRED_COLOUR, None if pred_scores is None else np.asarray(pred_scores))
    if title:
        draw.text((6, 6), title, fill=(235, 235, 235))
    out = Path(path)
    atomic_write(out, lambda tmp: image.save(tmp, format="PNG"))
    return out


_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]])


def render_glb(
    path: str | os.PathLike,
    points: np.ndarray,
    *,
    gt_boxes: np.ndarray | None = None,
    pred_boxes: np.ndarray | None = None,
) -> Path:
    """Write a glTF-binary scene: the point cloud plus box wireframes (GT green, predictions red)."""
    import trimesh

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points: expected shape (N, >=3), got {pts.shape}")
    scene = trimesh.Scene()
    if len(pts):
        grey = np.tile([200, 200, 200, 255], (len(pts), 1))
        scene.add_geometry(trimesh.PointCloud(pts[:, :3], colors=grey),
                           node_name="points")
    for name, boxes, colour in (("gt", gt_boxes, GT_COLOUR), ("pred", pred_boxes, PRED_COLOUR)):
        if boxes is None or len(boxes) == 0:
            continue
        cs = corners(np.asarray(boxes, dtype=np.float64)[:, :7])
        segments = cs[:, _EDGES].reshape(-1, 2, 3)
        path3d = trimesh.load_path(segments)
        path3d.colors = np.tile([*colour, 255], (len(path3d.entities), 1))
        scene.add_geometry(path3d, node_name=f"{name}_boxes")
    out = Path(path)
    atomic_write(out, lambda tmp: scene.export(tmp, file_type="glb"))
    return out
