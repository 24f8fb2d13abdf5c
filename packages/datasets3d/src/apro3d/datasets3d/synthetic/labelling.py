"""Honest KITTI labels for a ray-cast scene, seen through a synthetic camera.

Every labelled object that projects into the image gets its 2D box from its mesh vertices (clipped
to the image), a truncation from how much of that box falls outside, and an occlusion level from
its visible fraction: the rays that reach it first over the rays that cross it at all. An object
that no LiDAR return reached is written as a DontCare region, as KITTI's annotators did.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apro3d.datasets3d.kitti.calibration import Calibration
from apro3d.datasets3d.kitti.labels import KittiLabels

__all__ = ["SyntheticLabels", "label_objects", "synthetic_calibration", "occlusion_level",
           "lidar_boxes_to_kitti"]


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


def synthetic_calibration(focal: float = 720.0, image_shape: tuple[int, int] = (375, 1242)) -> Calibration:
    """A KITTI-like calibration (our own numbers): four cameras on a 0.54 m stereo rig, a LiDAR
    8 cm above and 27 cm behind camera 0, and small residual rotations so that ``R0_rect`` and
    ``Tr_velo_to_cam`` are not trivial."""
    height, width = image_shape
    k = np.array([[focal, 0.0, width / 2 - 0.5], [0.0, focal, 0.47 * height], [0.0, 0.0, 1.0]])

    def projection(t):
        return k @ np.hstack([np.eye(3), np.asarray(t, dtype=np.float64)[:, None]])

    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # LiDAR → camera axes
    velo_to_cam = np.hstack([_rotation(0.002, -0.003, 0.001) @ axes, [[0.0], [-0.08], [-0.27]]])
    return Calibration(
        P0=projection([0.0, 0.0, 0.0]),
        P1=projection([-0.54, 0.0, 0.0]),
        P2=projection([0.06, -0.0004, 0.005]),
        P3=projection([-0.47, 0.002, 0.003]),
        R0_rect=_rotation(0.004, -0.002, 0.003),
        Tr_velo_to_cam=velo_to_cam,
        Tr_imu_to_velo=np.hstack([_rotation(0.0, 0.002, 0.001), [[-0.81], [0.32], [-0.8]]]),
    )


def occlusion_level(visible_fraction: np.ndarray) -> np.ndarray:
    """KITTI occlusion levels from the visible fraction: 0 (>= 0.8), 1 (>= 0.4), 2 (< 0.4)."""
    v = np.asarray(visible_fraction, dtype=np.float64)
    return np.where(v >= 0.8, 0, np.where(v >= 0.4, 1, 2)).astype(np.int64)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def lidar_boxes_to_kitti(boxes: np.ndarray, calib: Calibration):
    """(M, 7) LiDAR boxes → (dimensions (M, 3) h w l, location (M, 3) rect bottom centre,
    rotation_y (M,), alpha (M,)) in KITTI's label convention (``ry = -heading - pi/2``)."""
    from apro3d.box_ops import lidar_to_camera

    cam = lidar_to_camera(np.asarray(boxes, dtype=np.float64).reshape(-1, 7), calib)  # x y z l h w ry
    loc = cam[:, :3]
    ry = _wrap(cam[:, 6])
    alpha = _wrap(ry - np.arctan2(loc[:, 0], loc[:, 2]))
    dims = cam[:, [4, 5, 3]]
    return dims, loc, ry, alpha


@dataclass(frozen=True)
class SyntheticLabels:
    """The label file's objects and, beside them, what the generator knows about each.

    labels:      the KITTI label lines (DontCare regions included), camera frame.
    boxes:       (n, 7) LiDAR boxes of the same objects (NaN rows for DontCare).
    object_index: (n,) index into ``scene.objects`` of each line.
    num_points:  (n,) LiDAR returns on each object (whole sweep).
    visible_fraction: (n,) rays that hit the object first over rays that cross it.
    """

    labels: KittiLabels
    boxes: np.ndarray
    object_index: np.ndarray
    num_points: np.ndarray
    visible_fraction: np.ndarray


def label_objects(
    boxes: np.ndarray,
    names: list[str | None],
    vertices: list[np.ndarray],
    num_points: np.ndarray,
    crossing: np.ndarray,
    first: np.ndarray,
    calib: Calibration,
    image_shape: tuple[int, int],
) -> SyntheticLabels:
    """KITTI labels for objects in the LiDAR frame.

    boxes: (O, 7) LiDAR boxes; names: (O,) KITTI class or None (clutter, never labelled);
    vertices: O arrays (V_o, 3) of mesh vertices in the LiDAR frame; num_points: (O,) returns per
    object; crossing, first: (O,) ray counts from the ray caster; image_shape: (height, width).
    """
    height, width = image_shape
    rows = {k: [] for k in ("type", "truncated", "occluded", "bbox", "box", "index", "points", "visible")}
    for o, name in enumerate(names):
        if name is None:
            continue
        uv, depth = calib.lidar_to_image(vertices[o])
        front = depth > 0.1
        if not front.any():
            continue
        lo, hi = uv[front].min(0), uv[front].max(0)
        clipped = np.array([max(lo[0], 0.0), max(lo[1], 0.0),
                            min(hi[0], width - 1.0), min(hi[1], height - 1.0)])
        if clipped[2] <= clipped[0] or clipped[3] <= clipped[1]:
            continue  # outside the image
        full_area = (hi[0] - lo[0]) * (hi[1] - lo[1])
        area = (clipped[2] - clipped[0]) * (clipped[3] - clipped[1])
        visible = first[o] / crossing[o] if crossing[o] else 0.0
        straddles = not front.all()  # partly behind the image plane: no honest 3D label in view
        dont_care = num_points[o] == 0 or straddles
        rows["type"].append("DontCare" if dont_care else name)
        rows["truncated"].append(-1.0 if dont_care else float(np.clip(1.0 - area / full_area, 0.0, 1.0)))
        rows["occluded"].append(-1 if dont_care else int(occlusion_level(visible)))
        rows["bbox"].append(clipped)
        rows["box"].append(np.full(7, np.nan) if dont_care else boxes[o])
        rows["index"].append(o)
        rows["points"].append(int(num_points[o]))
        rows["visible"].append(float(visible))
    n = len(rows["type"])
    box_arr = np.array(rows["box"], dtype=np.float64).reshape(n, 7)
    dims, loc, ry, alpha = lidar_boxes_to_kitti(np.nan_to_num(box_arr, nan=1.0), calib)
    care = np.array([t != "DontCare" for t in rows["type"]], dtype=bool)
    dims[~care], loc[~care] = -1.0, -1000.0
    ry[~care], alpha[~care] = -10.0, -10.0
    labels = KittiLabels(
        type=np.array(rows["type"], dtype=str).reshape(n),
        truncated=np.array(rows["truncated"], dtype=np.float64).reshape(n),
        occluded=np.array(rows["occluded"], dtype=np.int64).reshape(n),
        alpha=alpha, bbox=np.array(rows["bbox"], dtype=np.float64).reshape(n, 4),
        dimensions=dims, location=loc, rotation_y=ry, score=np.full(n, np.nan),
    )
    return SyntheticLabels(labels, box_arr, np.array(rows["index"], dtype=np.int64).reshape(n),
                           np.array(rows["points"], dtype=np.int64).reshape(n),
                           np.array(rows["visible"], dtype=np.float64).reshape(n))
