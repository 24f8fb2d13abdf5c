"""A spinning multi-beam LiDAR ray-cast against triangle meshes and a ground plane.

The kernel is a plain numba loop: for every ray, a slab test against each object's axis-aligned
bounding box culls the object, then Möller–Trumbore against its triangles. Scenes hold tens of
objects of at most a few hundred triangles, where this beats building a BVH per frame.

Besides the first hit of each ray, the kernel counts, per object, how many rays cross the object at
all and how many see it first; their ratio is the object's visible fraction (occlusion labels).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["LidarConfig", "RayCastResult", "TriangleScene", "cast_rays", "scan"]

GROUND_ID = -1
NO_HIT = -2


def _hdl64e_elevations() -> np.ndarray:
    # Upper block: 32 lasers from +2° down to −8.33° (≈1/3° apart); lower block: 32 from −8.83° to −24.8°.
    return np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])


@dataclass(frozen=True)
class LidarConfig:
    """A spinning LiDAR.

    elevations_deg:   (B,) beam elevation angles, degrees (positive up).
    azimuth_step_deg: horizontal angle between two firings of a beam.
    azimuth_range_deg: (start, stop) of the sweep, degrees counter-clockwise from the sensor's +x;
                      (-180, 180) is a full turn.
    min_range, max_range: returns outside (metres) are discarded.
    range_noise_std:  Gaussian noise on the measured range (metres).
    dropout:          probability that a return is lost, independent per ray.
    far_dropout:      extra loss probability that grows linearly to this value at ``max_range``.
    intensity_noise_std: additive Gaussian noise on the intensity in [0, 1].
    """

    elevations_deg: tuple[float, ...] = field(default_factory=lambda: tuple(_hdl64e_elevations().tolist()))
    azimuth_step_deg: float = 0.2
    azimuth_range_deg: tuple[float, float] = (-180.0, 180.0)
    min_range: float = 1.0
    max_range: float = 100.0
    range_noise_std: float = 0.015
    dropout: float = 0.03
    far_dropout: float = 0.25
    intensity_noise_std: float = 0.02

    def __post_init__(self) -> None:
        if len(self.elevations_deg) == 0:
            raise ValueError("elevations_deg: expected at least one beam, got none")
        if not self.azimuth_step_deg > 0:
            raise ValueError(f"azimuth_step_deg: expected > 0, got {self.azimuth_step_deg}")
        a0, a1 = self.azimuth_range_deg
        if not a1 > a0 or a1 - a0 > 360:
            raise ValueError(f"azimuth_range_deg: expected start < stop within one turn, got {(a0, a1)}")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError(f"min_range, max_range: expected 0 <= min < max, got "
                             f"{self.min_range}, {self.max_range}")
        for name in ("dropout", "far_dropout"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"{name}: expected a probability in [0, 1), got {getattr(self, name)}")
        for name in ("range_noise_std", "intensity_noise_std"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")

    @classmethod
    def hdl64e(cls, **overrides) -> LidarConfig:
        """Velodyne HDL-64E-like (KITTI): 64 beams from +2° to −24.8°."""
        return cls(**overrides)

    @classmethod
    def hdl32e(cls, **overrides) -> LidarConfig:
        """Velodyne HDL-32E-like (nuScenes): 32 beams evenly from +10.67° to −30.67°."""
        overrides.setdefault("elevations_deg", tuple(np.linspace(10.67, -30.67, 32).tolist()))
        overrides.setdefault("azimuth_step_deg", 0.33)
        overrides.setdefault("max_range", 70.0)
        return cls(**overrides)

    def directions(self) -> np.ndarray:
        """(B, A, 3) float64 unit ray directions in the sensor frame, beam-major."""
        elev = np.deg2rad(np.asarray(self.elevations_deg, dtype=np.float64))
        a0, a1 = self.azimuth_range_deg
        n_az = int(np.floor((a1 - a0) / self.azimuth_step_deg + 1e-9))
        if a1 - a0 < 360:
            n_az += 1  # a partial sweep includes its end
        az = np.deg2rad(a0 + self.azimuth_step_deg * np.arange(n_az))
        ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
        d = np.empty((elev.size, az.size, 3))
        d[..., 0] = ce * np.cos(az)[None, :]
        d[..., 1] = ce * np.sin(az)[None, :]
        d[..., 2] = np.broadcast_to(se, (elev.size, az.size))
        return d


@dataclass(frozen=True)
class TriangleScene:
    """Triangles of all objects, grouped per object, in one world frame.

    v0, e1, e2: (T, 3) float64 first vertex and two edge vectors of each triangle.
    starts:     (O + 1,) int64: the triangles of object ``o`` are ``starts[o]:starts[o + 1]``.
    lo, hi:     (O, 3) float64 bounds of each object.
    ground:     (3,) float64 ``(a, b, c)``: the ground is ``z = a x + b y + c`` (world frame).
    """

    v0: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    starts: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    ground: np.ndarray

    @classmethod
    def from_meshes(cls, meshes, ground=(0.0, 0.0, 0.0)) -> TriangleScene:
        """meshes: sequence of trimesh meshes in the world frame (object ``o`` = ``meshes[o]``)."""
        tris = [np.asarray(m.triangles, dtype=np.float64) for m in meshes]
        counts = [len(t) for t in tris]
        allt = np.concatenate(tris) if tris else np.zeros((0, 3, 3))
        starts = np.zeros(len(tris) + 1, dtype=np.int64)
        starts[1:] = np.cumsum(counts)
        lo = np.array([t.reshape(-1, 3).min(0) for t in tris]).reshape(-1, 3)
        hi = np.array([t.reshape(-1, 3).max(0) for t in tris]).reshape(-1, 3)
        return cls(np.ascontiguousarray(allt[:, 0]), np.ascontiguousarray(allt[:, 1] - allt[:, 0]),
                   np.ascontiguousarray(allt[:, 2] - allt[:, 0]), starts, lo, hi,
                   np.asarray(ground, dtype=np.float64))

    @property
    def num_objects(self) -> int:
        return int(self.starts.size - 1)


@dataclass(frozen=True)
class RayCastResult:
    """First hits of a (B, A) grid of rays.

    distance:  (B, A) float64 distance along the unit ray to the first hit (inf if none).
    hit_id:    (B, A) int32 object index, ``-1`` for the ground, ``-2`` for no hit within range.
    cos_incidence: (B, A) float64 |cos| of the angle between ray and surface normal (0 if no hit).
    crossing:  (O,) int64 rays that cross each object within range, whatever lies in front of it.
    first:     (O,) int64 rays that hit each object first (``first <= crossing``).
    """

    distance: np.ndarray
    hit_id: np.ndarray
    cos_incidence: np.ndarray
    crossing: np.ndarray
    first: np.ndarray




def cast_rays(scene: TriangleScene, origin: np.ndarray, directions: np.ndarray,
              max_range: float) -> RayCastResult:
    """First hits of rays ``origin + t * directions[b, a]`` (world frame), ``0 < t < max_range``.

    origin: (3,) float; directions: (B, A, 3) float unit vectors.
    """
    origin = np.asarray(origin, dtype=np.float64)
    directions = np.ascontiguousarray(directions, dtype=np.float64)
    if origin.shape != (3,):
        raise ValueError(f"origin: expected shape (3,), got {origin.shape}")
    if directions.ndim != 3 or directions.shape[2] != 3:
        raise ValueError(f"directions: expected shape (B, A, 3), got {directions.shape}")
    n_b, n_a = directions.shape[:2]
    n_obj = scene.num_objects
    out_t = np.empty((n_b, n_a))
    out_id = np.empty((n_b, n_a), dtype=np.int32)
    out_cos = np.empty((n_b, n_a))
    crossing = np.zeros((n_b, n_obj), dtype=np.int64)  # one row per beam: no races under prange
    first = np.zeros((n_b, n_obj), dtype=np.int64)
    lo = np.ascontiguousarray(scene.lo.reshape(-1, 3))
    hi = np.ascontiguousarray(scene.hi.reshape(-1, 3))
    from apro3d.datasets3d.synthetic._kernels import cast_first_hits

    cast_first_hits(origin, directions, scene.v0.reshape(-1, 3), scene.e1.reshape(-1, 3),
                    scene.e2.reshape(-1, 3), scene.starts, lo, hi, scene.ground, float(max_range),
                    out_t, out_id, out_cos, crossing, first)
    return RayCastResult(out_t, out_id, out_cos, crossing.sum(0), first.sum(0))


def scan(scene: TriangleScene, sensor_pose: np.ndarray, config: LidarConfig, rng: np.random.Generator,
         reflectivity: np.ndarray, ground_reflectivity: float = 0.25):
    """One sweep of ``config`` from ``sensor_pose`` with noise, dropout and intensity.

    sensor_pose: (4, 4) world ← sensor rigid transform.
    reflectivity: (O,) float albedo of each object in [0, 1].
    Returns ``(points, hit_id, cast)``: (N, 4) float32 ``x, y, z, intensity`` in the sensor frame,
    (N,) int32 object index of each point (-1 ground), and the noiseless :class:`RayCastResult`.
    """
    pose = np.asarray(sensor_pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"sensor_pose: expected a (4, 4) matrix, got {pose.shape}")
    reflectivity = np.asarray(reflectivity, dtype=np.float64)
    if reflectivity.shape != (scene.num_objects,):
        raise ValueError(f"reflectivity: expected shape ({scene.num_objects},), got {reflectivity.shape}")
    rot, origin = pose[:3, :3], pose[:3, 3]
    local = config.directions()
    # by columns: a (B*A, 3) @ (3, 3) product goes through BLAS, slow when its threads compete
    world_dirs = np.empty_like(local)
    for r in range(3):
        world_dirs[..., r] = local[..., 0] * rot[r, 0] + local[..., 1] * rot[r, 1] + local[..., 2] * rot[r, 2]
    res = cast_rays(scene, origin, world_dirs, config.max_range)

    hit = res.hit_id != NO_HIT
    dist = res.distance[hit]
    ids = res.hit_id[hit]
    cosi = res.cos_incidence[hit]
    dirs = local[hit]
    measured = dist
    if config.range_noise_std:
        measured = dist + rng.normal(0.0, config.range_noise_std, size=dist.shape)
    keep_p = 1.0 - config.dropout - config.far_dropout * np.clip(dist / config.max_range, 0.0, 1.0)
    # grazing returns are weak and are lost more often, as on a real sensor
    keep_p = keep_p * np.clip(cosi * 4.0, 0.0, 1.0) ** 0.5
    keep = (rng.random(dist.shape) < keep_p) & (measured > config.min_range) & (measured < config.max_range)
    albedo = np.where(ids >= 0, reflectivity[np.maximum(ids, 0)], ground_reflectivity)
    intensity = albedo * (0.35 + 0.65 * cosi) * (1.0 - 0.4 * dist / config.max_range)
    if config.intensity_noise_std:
        intensity = intensity + rng.normal(0.0, config.intensity_noise_std, size=dist.shape)
    intensity = np.clip(intensity, 0.0, 0.99)
    pts = np.empty((int(keep.sum()), 4), dtype=np.float32)
    pts[:, :3] = dirs[keep] * measured[keep, None]
    pts[:, 3] = intensity[keep]
    return pts, ids[keep].astype(np.int32), res
