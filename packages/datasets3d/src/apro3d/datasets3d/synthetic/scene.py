"""Seeded random street scenes: a ground plane, labelled road users and unlabelled clutter.

A :class:`Scene` is a plain description — object kinds, boxes in the world frame, albedos and the
ground plane — from which :meth:`Scene.meshes` builds trimesh meshes and
:meth:`Scene.triangles` the ray caster's input. The world frame has z up and the ground through
the origin's footprint (``z = a x + b y``); the default sensor sits at ``(0, 0, sensor_height)``
looking along +x. Other adapters (nuScenes) place their own sensor poses in the same scenes.

Layout: a straight road (random direction and width) through the scene, the ego vehicle in one of
its lanes; cars drive in lanes or park at the kerb (some stand at random angles, as in car parks);
cyclists ride near the kerb; pedestrians walk on the pavements or cross; walls, poles, bushes and
parked trailers line the pavements. No two objects overlap (rotated footprints with a margin).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["SceneConfig", "SceneObject", "Scene", "sample_scene", "LABELLED_KINDS"]

# kind → KITTI class written in the labels (None: clutter, not labelled)
LABELLED_KINDS = {"car": "Car", "pedestrian": "Pedestrian", "cyclist": "Cyclist", "trailer": "Misc"}


@dataclass(frozen=True)
class SceneConfig:
    """Ranges the scene sampler draws from (counts are inclusive ``(min, max)``).

    focus_region: ``(x_min, y_min, x_max, y_max)`` in the sensor's ground frame where most road
                  users are placed (the synthetic detector's point-cloud range by default).
    outside_fraction: share of road users placed anywhere else (behind the sensor, further away).
    """

    cars: tuple[int, int] = (5, 14)
    pedestrians: tuple[int, int] = (1, 4)
    cyclists: tuple[int, int] = (0, 3)
    trailers: tuple[int, int] = (0, 1)
    poles: tuple[int, int] = (2, 8)
    bushes: tuple[int, int] = (0, 5)
    max_slope: float = 0.02
    sensor_height: float = 1.73
    focus_region: tuple[float, float, float, float] = (0.0, -25.6, 51.2, 25.6)
    outside_fraction: float = 0.15
    placement_tries: int = 40
    margin: float = 0.3

    def __post_init__(self) -> None:
        for name in ("cars", "pedestrians", "cyclists", "trailers", "poles", "bushes"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name}: expected 0 <= min <= max, got {(lo, hi)}")
        x0, y0, x1, y1 = self.focus_region
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"focus_region: expected (x_min, y_min, x_max, y_max) with max > min, "
                             f"got {self.focus_region}")
        if not 0 <= self.outside_fraction <= 1:
            raise ValueError(f"outside_fraction: expected a value in [0, 1], got {self.outside_fraction}")
        if not 0 <= self.max_slope < 0.2:
            raise ValueError(f"max_slope: expected a gentle slope in [0, 0.2), got {self.max_slope}")


@dataclass(frozen=True)
class SceneObject:
    """kind: a key of ``meshes.MESH_KINDS``; box: (7,) world box ``x, y, z, dx, dy, dz, heading``
    (z at the centre); reflectivity: albedo in [0, 1]; mesh_seed: seeds the shape variety."""

    kind: str
    box: np.ndarray
    reflectivity: float
    mesh_seed: int

    @property
    def label(self) -> str | None:
        return LABELLED_KINDS.get(self.kind)


@dataclass(frozen=True)
class Scene:
    objects: tuple[SceneObject, ...]
    ground: np.ndarray  # (3,) a, b, c of z = a x + b y + c
    ground_reflectivity: float
    sensor_height: float

    def ground_height(self, x, y):
        a, b, c = self.ground
        return a * np.asarray(x) + b * np.asarray(y) + c

    def meshes(self) -> list:
        """trimesh meshes of the objects in the world frame, ``meshes()[o]`` for ``objects[o]``."""
        return self._world_meshes

    def triangles(self):
        """The ray caster's :class:`~apro3d.datasets3d.synthetic.lidar.TriangleScene`."""
        return self._triangle_scene

    # built on first use; cached_property writes the instance __dict__, which a frozen dataclass allows
    @cached_property
    def _world_meshes(self) -> list:
        import trimesh

        from apro3d.datasets3d.synthetic.meshes import build_mesh

        out = []
        for obj in self.objects:
            x, y, z, dx, dy, dz, heading = (float(v) for v in obj.box)
            m = build_mesh(obj.kind, (dx, dy, dz), np.random.default_rng(obj.mesh_seed))
            t = trimesh.transformations.rotation_matrix(heading, [0, 0, 1])
            t[:3, 3] = (x, y, z - dz / 2)
            m.apply_transform(t)
            out.append(m)
        return out

    @cached_property
    def _triangle_scene(self):
        from apro3d.datasets3d.synthetic.lidar import TriangleScene

        return TriangleScene.from_meshes(self._world_meshes, self.ground)

    def default_sensor_pose(self) -> np.ndarray:
        """(4, 4) world ← sensor: at the origin, ``sensor_height`` above the ground, level, facing +x."""
        pose = np.eye(4)
        pose[2, 3] = self.ground_height(0.0, 0.0) + self.sensor_height
        return pose


# ---------------------------------------------------------------------------------------- sampling
_SIZES = {  # mean, std, clip-low, clip-high of (dx, dy, dz); KITTI-like statistics
    "car": ((3.9, 1.62, 1.53), (0.35, 0.09, 0.12), (3.2, 1.4, 1.3), (4.9, 1.95, 1.9)),
    "pedestrian": ((0.8, 0.62, 1.74), (0.15, 0.1, 0.1), (0.45, 0.4, 1.45), (1.2, 0.9, 1.98)),
    "cyclist": ((1.76, 0.6, 1.74), (0.12, 0.08, 0.08), (1.45, 0.45, 1.5), (2.05, 0.8, 1.95)),
    "trailer": ((4.5, 2.1, 2.4), (1.0, 0.2, 0.4), (2.8, 1.6, 1.6), (7.0, 2.6, 3.3)),
}
_ALBEDO = {"car": (0.05, 0.6), "pedestrian": (0.15, 0.5), "cyclist": (0.2, 0.5), "trailer": (0.3, 0.7),
           "wall": (0.15, 0.5), "pole": (0.3, 0.7), "bush": (0.3, 0.6)}


def _footprint(box) -> np.ndarray:
    x, y, _, dx, dy, _, h = box[:7]
    c, s = np.cos(h), np.sin(h)
    local = np.array([[dx, dy], [dx, -dy], [-dx, -dy], [-dx, dy]]) / 2
    return local @ np.array([[c, s], [-s, c]]) + (x, y)


def _overlap(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    """Separating-axis test of two convex footprints (4, 2), each grown by ``margin``."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]]) / np.hypot(*edge)
            pa, pb = a @ axis, b @ axis
            if pa.max() + margin < pb.min() or pb.max() + margin < pa.min():
                return False
    return True


class _Placer:
    def __init__(self, scene_ground, margin: float):
        self.footprints: list[np.ndarray] = []
        self.ground = scene_ground
        self.margin = margin
        # the ego vehicle: nothing may stand where the sensor's own car is
        self.footprints.append(_footprint(np.array([0.0, 0.0, 0.0, 4.8, 2.0, 1.5, 0.0])))

    def try_add(self, x, y, size, heading) -> np.ndarray | None:
        """The box at ``(x, y)`` resting on the ground, or None where it would overlap another."""
        dx, dy, dz = size
        fp = _footprint(np.array([x, y, 0.0, dx, dy, dz, heading]))
        if any(_overlap(fp, other, self.margin) for other in self.footprints):
            return None
        self.footprints.append(fp)
        # rest the box on the highest ground point under its footprint, so no ground point is inside
        z0 = float(np.max(self.ground(fp[:, 0], fp[:, 1])))
        return np.array([x, y, z0 + dz / 2, dx, dy, dz, heading])


def _size(kind: str, rng: np.random.Generator):
    mean, std, lo, hi = (np.array(v) for v in _SIZES[kind])
    return tuple(np.clip(rng.normal(mean, std), lo, hi))


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def sample_scene(rng: np.random.Generator, config: SceneConfig | None = None) -> Scene:
    """Draw one scene; the same generator state gives the same scene."""
    cfg = config or SceneConfig()
    a, b = rng.uniform(-cfg.max_slope, cfg.max_slope, size=2)
    ground = np.array([a, b, 0.0])
    scene_ground = lambda x, y: a * x + b * y  # noqa: E731
    placer = _Placer(scene_ground, cfg.margin)
    theta = rng.normal(0.0, 0.12)  # road direction
    half_width = rng.uniform(5.0, 8.5)
    offset = rng.uniform(-half_width + 2.0, half_width - 2.0)  # the ego car's lateral position
    ct, st = np.cos(theta), np.sin(theta)
    to_world = lambda s, l: (s * ct - (l - offset) * st, s * st + (l - offset) * ct)  # noqa: E731
    x0, y0, x1, y1 = cfg.focus_region
    objects: list[SceneObject] = []

    def add(kind: str, sampler) -> None:
        for _ in range(cfg.placement_tries):
            x, y, heading = sampler()
            box = placer.try_add(x, y, _size(kind, rng), _wrap(heading))
            if box is not None:
                objects.append(SceneObject(kind, box, float(rng.uniform(*_ALBEDO[kind])),
                                           int(rng.integers(2**31))))
                return

    def road_point(lateral_lo, lateral_hi, sides=(-1, 1)):
        """(x, y, along-road heading) in the focus region (or outside it, sometimes)."""
        side = sides[int(rng.integers(len(sides)))]
        lat = side * rng.uniform(lateral_lo, lateral_hi)
        if rng.random() < cfg.outside_fraction:
            s = rng.uniform(-45.0, -4.0) if rng.random() < 0.7 else rng.uniform(x1, x1 + 25.0)
        else:
            s = rng.uniform(max(x0, 3.0), x1)
        x, y = to_world(s, lat)
        return x, y, side

    def free_point():
        if rng.random() < cfg.outside_fraction:
            return rng.uniform(-45.0, -4.0), rng.uniform(-30.0, 30.0)
        return rng.uniform(max(x0, 3.0), x1), rng.uniform(y0, y1)

    def car():
        mode = rng.random()
        if mode < 0.2:  # car park: anywhere, any angle
            x, y = free_point()
            return x, y, rng.uniform(-np.pi, np.pi)
        if mode < 0.55:  # parked at the kerb
            x, y, side = road_point(half_width - 1.3, half_width - 0.9)
        else:  # driving: lanes to the right go forward
            x, y, side = road_point(0.9, half_width - 1.5)
        forward = side < 0 if rng.random() < 0.85 else side > 0
        return x, y, theta + (0.0 if forward else np.pi) + rng.normal(0.0, 0.05)

    def pedestrian():
        if rng.random() < 0.25:  # crossing the road
            x, y, _ = road_point(0.0, half_width - 0.5)
            return x, y, theta + np.pi / 2 * rng.choice([-1, 1]) + rng.normal(0, 0.2)
        x, y, _ = road_point(half_width + 0.5, half_width + 3.0)
        return x, y, rng.uniform(-np.pi, np.pi)

    def cyclist():
        x, y, side = road_point(half_width - 1.6, half_width - 0.6)
        forward = side < 0 if rng.random() < 0.8 else side > 0
        return x, y, theta + (0.0 if forward else np.pi) + rng.normal(0.0, 0.08)

    def trailer():
        x, y, side = road_point(half_width - 1.5, half_width - 1.2)
        return x, y, theta + rng.choice([0.0, np.pi]) + rng.normal(0.0, 0.03)

    for _ in range(int(rng.integers(cfg.cars[0], cfg.cars[1] + 1))):
        add("car", car)
    for _ in range(int(rng.integers(cfg.pedestrians[0], cfg.pedestrians[1] + 1))):
        add("pedestrian", pedestrian)
    for _ in range(int(rng.integers(cfg.cyclists[0], cfg.cyclists[1] + 1))):
        add("cyclist", cyclist)
    for _ in range(int(rng.integers(cfg.trailers[0], cfg.trailers[1] + 1))):
        add("trailer", trailer)

    # clutter: free-size objects, placed with the same collision check
    def add_clutter(kind: str, size, x, y, heading) -> None:
        box = placer.try_add(x, y, size, _wrap(heading))
        if box is not None:
            objects.append(SceneObject(kind, box, float(rng.uniform(*_ALBEDO[kind])),
                                       int(rng.integers(2**31))))

    for side in (-1, 1):  # building fronts and garden walls behind the pavement
        if rng.random() < 0.75:
            s = rng.uniform(-45.0, -20.0)
            while s < 75.0:
                length = rng.uniform(6.0, 30.0)
                lat = side * (half_width + 3.5 + rng.uniform(0.0, 6.0))
                x, y = to_world(s + length / 2, lat)
                height = rng.uniform(1.2, 2.0) if rng.random() < 0.3 else rng.uniform(3.0, 9.0)
                add_clutter("wall", (length, rng.uniform(0.3, 1.0), height), x, y, theta)
                s += length + rng.uniform(1.0, 12.0)
    for _ in range(int(rng.integers(cfg.poles[0], cfg.poles[1] + 1))):
        x, y, _ = road_point(half_width + 0.3, half_width + 0.6)
        size = (rng.uniform(0.2, 1.8), rng.uniform(0.16, 0.7), rng.uniform(3.0, 8.0))
        add_clutter("pole", size, x, y, theta)
    for _ in range(int(rng.integers(cfg.bushes[0], cfg.bushes[1] + 1))):
        x, y, _ = road_point(half_width + 2.0, half_width + 4.0)
        d = rng.uniform(0.6, 2.5)
        size = (d * rng.uniform(0.8, 1.6), d, rng.uniform(0.5, 1.8))
        add_clutter("bush", size, x, y, rng.uniform(-np.pi, np.pi))

    return Scene(tuple(objects), ground, float(rng.uniform(0.15, 0.3)), cfg.sensor_height)
