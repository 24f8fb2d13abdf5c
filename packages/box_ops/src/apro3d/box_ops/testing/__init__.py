"""apro3d.box_ops.testing — property-test your own box geometry against exact references.

Install with ``pip install 'apro3d-box-ops[testing]'`` (pulls hypothesis). Three parts:

- :mod:`~apro3d.box_ops.testing.strategies` (needs hypothesis): ``boxes()``, ``box_pairs()``,
  ``point_clouds()``, ``scenes()``, with a ``degenerate=`` knob for the cases that break kernels
  (tiny, touching, nested, identical, nearly parallel, wrapped headings, huge offsets);
- :mod:`~apro3d.box_ops.testing.references` (numpy only): slow, obvious float64 references of
  every op — ``reference_iou_bev``, ``reference_iou_3d``, ``reference_nms``,
  ``reference_points_in_boxes``, the point ops — whose docstrings state the conventions a port
  must match;
- :func:`assert_matches`: compares an op with its reference and prints the first differing case.

Importing ``apro3d.box_ops`` never imports this package; importing this package imports hypothesis
only when a strategy is first used (the references work without it).
"""

from __future__ import annotations

from ..lazy import lazy_exports

_EXPORTS = {
    "assert_matches": "assertions",
    "DEGENERATE_CASES": "strategies",
    "Scene": "strategies",
    "boxes": "strategies",
    "box_pairs": "strategies",
    "point_clouds": "strategies",
    "scenes": "strategies",
    **{name: "references" for name in (
        "reference_iou_bev", "reference_iou_3d", "reference_iou_2d", "reference_intersection_area",
        "reference_nms", "reference_multiclass_nms", "reference_points_to_box_frame",
        "reference_points_in_boxes_mask", "reference_points_in_boxes", "reference_face_distance",
        "reference_squared_distances", "reference_farthest_point_sample", "reference_ball_query",
        "reference_group_points", "reference_three_nn", "reference_three_interpolate",
    )},
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
