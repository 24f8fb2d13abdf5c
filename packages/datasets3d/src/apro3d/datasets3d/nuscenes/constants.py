"""nuScenes detection classes, attributes and the category → class mapping (as in the official devkit)."""

from __future__ import annotations

__all__ = [
    "ATTRIBUTE_NAMES",
    "BIKE_RACK_CATEGORY",
    "CATEGORY_TO_DETECTION_NAME",
    "CLASS_NAMES",
    "DETECTION_NAMES",
]

#: The 10 detection classes in the devkit's evaluation order (``detection_cvpr_2019`` class_range order).
DETECTION_NAMES: tuple[str, ...] = (
    "car", "truck", "bus", "trailer", "construction_vehicle",
    "pedestrian", "motorcycle", "bicycle", "traffic_cone", "barrier",
)

#: The same 10 classes in the order OpenPCDet / mmdetection3d configs use for labels 0..9.
CLASS_NAMES: tuple[str, ...] = (
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
)

#: The 8 attributes a detection may carry ('' = none, for cones and barriers).
ATTRIBUTE_NAMES: tuple[str, ...] = (
    "pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing",
    "cycle.with_rider", "cycle.without_rider",
    "vehicle.moving", "vehicle.parked", "vehicle.stopped",
)

#: General nuScenes category → detection class. Categories not listed (animals, emergency vehicles,
#: strollers, wheelchairs, debris, bike racks, ...) are not evaluated.
CATEGORY_TO_DETECTION_NAME: dict[str, str] = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}

#: Bicycles and motorcycles whose centre lies in a box of this category are not evaluated.
BIKE_RACK_CATEGORY = "static_object.bicycle_rack"
