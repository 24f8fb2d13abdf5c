"""Position encodings of pooled points relative to their ROI (paper Eq. 5-6).

All coordinates here are in the ROI's canonical frame (origin at the ROI centre, x along its heading).
A point ``p`` is described by ``e(p) = [p - k_0, p - k_1, ..., p - k_8]`` where ``k_0`` is the centre
and ``k_1..k_8`` the ROI's vertices (the official APRO3D-Net order, see :func:`roi_keypoints`).

What the position MLP ζ receives, per mode:

``none``                 nothing (ζ = 0).
``center``               ``e_c(key) - e_c(p) = -p`` (3-d, centre only).
``center_and_vertices``  ``e(key) - e(p)`` with the key at the centre: 27-d (the paper's encoding).
                         Because every term is ``(0 - k_i) - (p - k_i)``, it equals ``-p`` repeated nine
                         times: it carries no more information than ``center`` (tested).
``vertices``             ``e(p)`` itself (27-d): the only mode in which the ROI's size reaches ζ.

Points of an empty ROI have ``e(p) = 0`` (as in the official code), so for the two difference modes
the MLP sees ``e(key)``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "POSITION_ENCODINGS",
    "roi_keypoints",
    "point_encoding",
    "position_mlp_input",
    "position_mlp_terms",
    "position_input_dim",
]

POSITION_ENCODINGS = ("none", "center", "center_and_vertices", "vertices")

# Sign patterns of the centre and 8 vertices, times half the ROI size (official order).
_SIGNS = (
    (0, 1, 1, 1, 1, -1, -1, -1, -1),
    (0, -1, 1, 1, -1, -1, 1, 1, -1),
    (0, 1, 1, -1, -1, 1, 1, -1, -1),
)


def _check_mode(mode: str) -> None:
    if mode not in POSITION_ENCODINGS:
        raise ValueError(f"position_encoding: expected one of {POSITION_ENCODINGS}, got {mode!r}")


def position_input_dim(mode: str) -> int:
    """Width of the position MLP's input for ``mode`` (0 for ``none``)."""
    _check_mode(mode)
    return {"none": 0, "center": 3, "center_and_vertices": 27, "vertices": 27}[mode]


def roi_keypoints(sizes: Tensor) -> Tensor:
    """Centre and 8 vertices of ROIs in their canonical frame.

    sizes: (R, 3) float ``dx, dy, dz``. Returns (R, 9, 3).
    """
    signs = torch.tensor(_SIGNS, dtype=sizes.dtype, device=sizes.device).T  # (9, 3)
    return signs.unsqueeze(0) * (sizes.unsqueeze(1) / 2.0)


def point_encoding(points: Tensor, sizes: Tensor) -> Tensor:
    """The 27-d encoding ``[p - k_0, ..., p - k_8]`` of canonical points.

    points: (R, M, 3); sizes: (R, 3). Returns (R, M, 27).
    """
    kp = roi_keypoints(sizes)  # (R, 9, 3)
    return (points.unsqueeze(2) - kp.unsqueeze(1)).reshape(points.shape[0], points.shape[1], 27)


def position_mlp_input(points: Tensor, sizes: Tensor, empty: Tensor, mode: str) -> Tensor | None:
    """What the position MLP ζ is applied to, for every pooled point (see the module docstring).

    points: (R, M, 3) canonical; sizes: (R, 3); empty: (R,) bool. Returns (R, M, D) or None.
    """
    _check_mode(mode)
    if mode == "none":
        return None
    keep = (~empty).to(points.dtype).view(-1, 1, 1)
    if mode == "center":
        return -points * keep
    enc = point_encoding(points, sizes) * keep  # (R, M, 27), zero for empty ROIs
    if mode == "vertices":
        return enc
    key = (-roi_keypoints(sizes)).reshape(-1, 1, 27)  # e(centre) = 0 - k_i
    return key - enc


def position_mlp_terms(
    points: Tensor, sizes: Tensor, empty: Tensor, mode: str
) -> tuple[Tensor, int, Tensor | None] | None:
    """:func:`position_mlp_input` as ``tile(per_point, tile) + per_roi`` (None for ``none``).

    per_point: (R, M, 3); per_roi: (R, D) or None. The 27-d encodings are affine in the point with
    the same 3x3 block nine times: ``center_and_vertices`` = ``tile(-p, 9)`` (``-k`` for an empty ROI,
    whose points are zero), ``vertices`` = ``keep·(tile(p, 9) - k)``; ``center`` = ``-keep·p``.
    points: (R, M, 3) canonical (zero for empty ROIs, as pooling gives them); sizes: (R, 3); empty: (R,).
    """
    _check_mode(mode)
    if mode == "none":
        return None
    keep = (~empty).to(points.dtype)
    if mode == "center":
        return -points * keep.view(-1, 1, 1), 1, None
    corners = roi_keypoints(sizes).reshape(-1, 27)
    if mode == "vertices":
        return points * keep.view(-1, 1, 1), 9, -corners * keep.unsqueeze(1)
    per_roi = -corners * (1.0 - keep).unsqueeze(1) if bool(empty.any()) else None
    return -points * keep.view(-1, 1, 1), 9, per_roi
