"""Quaternions ([w, x, y, z], as nuScenes writes them) and rigid transforms, float64, vectorised."""

from __future__ import annotations

import numpy as np

__all__ = [
    "quaternion_multiply",
    "quaternion_to_matrix",
    "quaternion_yaw",
    "transform_matrix",
    "yaw_to_quaternion",
]


def _as_quaternions(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternion: expected [..., 4] values (w, x, y, z), got shape {q.shape}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~(norm > 0)):
        raise ValueError("quaternion: expected non-zero finite quaternions, got a zero or NaN one")
    return q / norm


def quaternion_to_matrix(q) -> np.ndarray:
    """(..., 4) [w, x, y, z] → (..., 3, 3) rotation matrices; quaternions are normalised first."""
    w, x, y, z = np.moveaxis(_as_quaternions(q), -1, 0)
    m = np.empty(w.shape + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - w * z)
    m[..., 0, 2] = 2 * (x * z + w * y)
    m[..., 1, 0] = 2 * (x * y + w * z)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - w * x)
    m[..., 2, 0] = 2 * (x * z - w * y)
    m[..., 2, 1] = 2 * (y * z + w * x)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def quaternion_yaw(q) -> np.ndarray:
    """Yaw of (..., 4) quaternions: the heading of the rotated x axis projected onto the xy plane.

    This is the devkit's ``quaternion_yaw`` (it ignores pitch and roll rather than decomposing Euler
    angles), which the metric's orientation error is defined with.
    """
    w, x, y, z = np.moveaxis(_as_quaternions(q), -1, 0)
    return np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def yaw_to_quaternion(yaw) -> np.ndarray:
    """(...,) yaw (rad, counter-clockwise about +z) → (..., 4) [w, x, y, z]."""
    yaw = np.asarray(yaw, dtype=np.float64)
    q = np.zeros(yaw.shape + (4,))
    q[..., 0] = np.cos(yaw / 2)
    q[..., 3] = np.sin(yaw / 2)
    return q


def quaternion_multiply(a, b) -> np.ndarray:
    """Hamilton product a ⊗ b of (..., 4) [w, x, y, z] quaternions (rotation b first, then a)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def transform_matrix(translation, rotation, inverse: bool = False) -> np.ndarray:
    """4x4 homogeneous transform ``x -> R x + t`` (or its inverse) from a translation and a quaternion."""
    r = quaternion_to_matrix(rotation)
    t = np.asarray(translation, dtype=np.float64)
    m = np.eye(4)
    if inverse:
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ t
    else:
        m[:3, :3] = r
        m[:3, 3] = t
    return m
