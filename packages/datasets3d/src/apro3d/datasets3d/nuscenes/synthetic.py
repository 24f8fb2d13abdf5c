"""A small synthetic dataset in the official nuScenes layout, from the synthetic LiDAR world.

Each scene is one seeded street scene of :mod:`apro3d.datasets3d.synthetic` (the scene sampler and
its ray-cast LiDAR, reused as they are). The ego vehicle drives along the road at constant speed and
yaw rate; some road users move at constant velocity along their heading. A LIDAR_TOP (HDL-32E-like,
mounted as on the nuScenes car: 1.84 m up, x axis to the right) scans at 20 Hz; every
``sweeps_between + 1``-th scan is a key frame with annotations, the others are sweeps. The world is
placed in a random global frame (large coordinates, as in nuScenes). Written::

    OUT/samples/LIDAR_TOP/<log>__LIDAR_TOP__<us>.pcd.bin   key frames: float32 x, y, z, intensity, ring
    OUT/sweeps/LIDAR_TOP/<log>__LIDAR_TOP__<us>.pcd.bin    sweeps
    OUT/v1.0-mini/*.json                                   the 13 tables

Scenes take the v1.0-mini scene names, alternating so that two scenes give one of each split:
``mini_train[0]``, ``mini_val[0]``, the other ``mini_train`` names, then ``mini_val[1]`` (10 at
most). The scanner's minimum range (2.5 m) keeps every return
outside the reader's 1 m ego-body filter, and the ego body itself is not modelled.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._io import write_bytes_atomic, write_text_atomic
from ._geometry import yaw_to_quaternion
from .splits import split_scenes

__all__ = ["SyntheticNuScenes", "generate_nuscenes"]

VERSION = "v1.0-mini"
LIDAR_RATE_HZ = 20.0
#: LIDAR_TOP mounting on the ego vehicle (close to the real car's calibration): ego ← lidar.
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)
LIDAR_YAW = -np.pi / 2
_CATEGORY = {"car": "vehicle.car", "pedestrian": "human.pedestrian.adult", "cyclist": "vehicle.bicycle",
             "trailer": "vehicle.trailer"}
_ATTRIBUTES = ("vehicle.moving", "vehicle.parked", "vehicle.stopped", "pedestrian.moving",
               "pedestrian.standing", "pedestrian.sitting_lying_down", "cycle.with_rider",
               "cycle.without_rider")
_SPEEDS = {"car": (2.0, 9.0), "pedestrian": (0.8, 1.6), "cyclist": (2.5, 5.0)}


@dataclass(frozen=True)
class SyntheticNuScenes:
    """What the generator knows beyond the tables (for tests).

    root:       the dataset root; ``version`` its table folder.
    hit_ids:    sample_data token → (N,) int32 scene object hit by each point of that file (-1 ground).
    instances:  scene name → {object index: instance token} of the annotated objects.
    velocities: instance token → (3,) global velocity (m/s), zero for static objects.
    """

    root: Path
    version: str
    hit_ids: dict[str, np.ndarray]
    instances: dict[str, dict[int, str]]
    velocities: dict[str, np.ndarray]


def _token(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def _pose(yaw: float, translation) -> np.ndarray:
    m = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = translation
    return m


def _quaternion_of(m: np.ndarray) -> list[float]:
    """[w, x, y, z] of a rotation about z (all poses written here are yaw-only)."""
    return yaw_to_quaternion(np.arctan2(m[1, 0], m[0, 0])).tolist()


def _visibility(first: int, crossing: int) -> str:
    frac = first / crossing if crossing else 0.0
    return "4" if frac >= 0.8 else "3" if frac >= 0.6 else "2" if frac >= 0.4 else "1"


def generate_nuscenes(out: str | Path, scenes: int = 2, keyframes: int = 3, sweeps_between: int = 9,
                      seed: int = 0, *, ego_speed: float = 6.0, ego_yaw_rate: float = 0.15,
                      lidar_config=None, overwrite: bool = False) -> SyntheticNuScenes:
    """Write ``scenes`` scenes of ``keyframes`` annotated key frames each under ``out``.

    sweeps_between: sweeps between two key frames (9 as in nuScenes: key frames at 2 Hz of a 20 Hz
                    LiDAR); as many sweeps precede the first key frame.
    ego_speed, ego_yaw_rate: the ego vehicle's motion (m/s, rad/s).
    lidar_config:   a :class:`~apro3d.datasets3d.synthetic.LidarConfig` (default HDL-32E-like,
                    0.4° azimuth step, 2.5–70 m).
    An existing ``out/v1.0-mini`` is an error unless ``overwrite``.
    """
    from apro3d.datasets3d.synthetic.lidar import LidarConfig, TriangleScene, scan
    from apro3d.datasets3d.synthetic.scene import SceneConfig, sample_scene

    train_names, val_names = split_scenes("mini_train"), split_scenes("mini_val")
    names = (train_names[0], val_names[0], *train_names[1:], val_names[1])
    for key, value, lo, hi in (("scenes", scenes, 1, len(names)), ("keyframes", keyframes, 1, 1000),
                               ("sweeps_between", sweeps_between, 0, 100), ("seed", seed, 0, 2**63)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
            raise ValueError(f"{key}: expected an integer in [{lo}, {hi}], got {value!r}")
    out = Path(out)
    if (out / VERSION).exists() and not overwrite:
        raise ValueError(f"out: {out / VERSION} already exists (pass overwrite=True to replace it)")
    for sub in ("samples/LIDAR_TOP", "sweeps/LIDAR_TOP", VERSION):
        (out / sub).mkdir(parents=True, exist_ok=True)
    lidar = lidar_config or LidarConfig.hdl32e(azimuth_step_deg=0.4, min_range=2.5, max_range=70.0)
    elevations = np.deg2rad(np.asarray(lidar.elevations_deg))
    scene_cfg = SceneConfig(focus_region=(-10.0, -30.0, 50.0, 30.0), outside_fraction=0.1)

    t: dict[str, list[dict]] = {k: [] for k in (
        "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
        "sample_annotation", "sample_data", "scene", "sensor", "visibility")}
    t["sensor"].append({"token": _token("sensor", "LIDAR_TOP"), "channel": "LIDAR_TOP", "modality": "lidar"})
    t["attribute"] = [{"token": _token("attribute", a), "name": a, "description": ""} for a in _ATTRIBUTES]
    attr_token = {r["name"]: r["token"] for r in t["attribute"]}
    t["category"] = [{"token": _token("category", c), "name": c, "description": ""}
                     for c in _CATEGORY.values()]
    cat_token = {r["name"]: r["token"] for r in t["category"]}
    t["visibility"] = [{"token": str(i), "level": lvl, "description": ""}
                       for i, lvl in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"), start=1)]
    ego_from_lidar = _pose(LIDAR_YAW, LIDAR_TRANSLATION)
    cs_token = _token("calibrated_sensor", seed)
    t["calibrated_sensor"].append({"token": cs_token, "sensor_token": t["sensor"][0]["token"],
                                   "translation": list(LIDAR_TRANSLATION),
                                   "rotation": _quaternion_of(ego_from_lidar), "camera_intrinsic": []})
    hit_ids: dict[str, np.ndarray] = {}
    instances_out: dict[str, dict[int, str]] = {}
    velocities: dict[str, np.ndarray] = {}

    step = sweeps_between + 1
    n_scans = sweeps_between + (keyframes - 1) * step + 1
    for si in range(scenes):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 17, si]))
        scene = sample_scene(rng, scene_cfg)
        name = names[si]
        log = f"synthetic-{seed}-{si:02d}"
        log_token, scene_token = _token("log", seed, si), _token("scene", seed, si)
        t["log"].append({"token": log_token, "logfile": log, "vehicle": "synthetic",
                         "date_captured": "2026-01-01", "location": "synthetic"})
        global_from_world = _pose(rng.uniform(-np.pi, np.pi),
                                  (rng.uniform(300, 1800), rng.uniform(300, 1800), 0.0))
        # motion of each object: constant velocity along its heading for some road users
        vel_world = np.zeros((len(scene.objects), 3))
        for oi, obj in enumerate(scene.objects):
            if obj.kind in _SPEEDS and rng.random() < 0.5:
                speed = rng.uniform(*_SPEEDS[obj.kind])
                vel_world[oi, :2] = speed * np.cos(obj.box[6]), speed * np.sin(obj.box[6])
        base_meshes = scene.meshes()
        reflect = np.array([o.reflectivity for o in scene.objects])
        labelled = [oi for oi, o in enumerate(scene.objects) if o.kind in _CATEGORY]
        inst_tokens = {oi: _token("instance", seed, si, oi) for oi in labelled}
        instances_out[name] = inst_tokens
        for oi in labelled:
            velocities[inst_tokens[oi]] = global_from_world[:3, :3] @ vel_world[oi]
        t0 = 1_600_000_000_000_000 + si * 1_000_000_000
        sample_tokens = [_token("sample", seed, si, k) for k in range(keyframes)]
        ann_tokens = {(oi, k): _token("ann", seed, si, oi, k) for oi in labelled for k in range(keyframes)}
        sd_tokens = [_token("sample_data", seed, si, j) for j in range(n_scans)]
        for j in range(n_scans):
            time_s = j / LIDAR_RATE_HZ
            stamp = t0 + int(round(time_s * 1e6))
            meshes = []
            for oi, m in enumerate(base_meshes):
                if vel_world[oi].any():
                    m = m.copy()
                    m.apply_translation(vel_world[oi] * time_s)
                meshes.append(m)
            tri = TriangleScene.from_meshes(meshes, scene.ground)
            yaw = ego_yaw_rate * time_s
            if ego_yaw_rate:
                xy = (ego_speed / ego_yaw_rate * np.sin(yaw), ego_speed / ego_yaw_rate * (1 - np.cos(yaw)))
            else:
                xy = (ego_speed * time_s, 0.0)
            world_from_ego = _pose(yaw, (xy[0], xy[1], float(scene.ground_height(*xy))))
            points, hits, cast = scan(tri, world_from_ego @ ego_from_lidar, lidar, rng, reflect,
                                      scene.ground_reflectivity)
            elev = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
            ring = np.argmin(np.abs(elev[:, None] - elevations[None, :]), axis=1)
            data = np.empty((points.shape[0], 5), dtype="<f4")
            data[:, :3] = points[:, :3]
            data[:, 3] = np.round(points[:, 3] * 255.0)
            data[:, 4] = ring
            is_key = j >= sweeps_between and (j - sweeps_between) % step == 0
            k = (j - sweeps_between) // step if is_key else None
            folder = "samples" if is_key else "sweeps"
            filename = f"{folder}/LIDAR_TOP/{log}__LIDAR_TOP__{stamp}.pcd.bin"
            write_bytes_atomic(out / filename, data.tobytes())
            hit_ids[sd_tokens[j]] = hits
            ego_token = _token("ego_pose", seed, si, j)
            global_from_ego = global_from_world @ world_from_ego
            t["ego_pose"].append({"token": ego_token, "timestamp": stamp,
                                  "translation": global_from_ego[:3, 3].tolist(),
                                  "rotation": _quaternion_of(global_from_ego)})
            next_key = min(max(0, -(-(j - sweeps_between) // step)), keyframes - 1)
            t["sample_data"].append({
                "token": sd_tokens[j], "sample_token": sample_tokens[k if is_key else next_key],
                "ego_pose_token": ego_token, "calibrated_sensor_token": cs_token, "timestamp": stamp,
                "fileformat": "pcd", "is_key_frame": bool(is_key), "height": 0, "width": 0,
                "filename": filename, "prev": sd_tokens[j - 1] if j else "",
                "next": sd_tokens[j + 1] if j + 1 < n_scans else ""})
            if not is_key:
                continue
            t["sample"].append({"token": sample_tokens[k], "timestamp": stamp,
                                "prev": sample_tokens[k - 1] if k else "",
                                "next": sample_tokens[k + 1] if k + 1 < keyframes else "",
                                "scene_token": scene_token})
            counts = np.bincount(hits[hits >= 0], minlength=len(scene.objects))
            for oi in labelled:
                obj = scene.objects[oi]
                x, y, z, dx, dy, dz, heading = obj.box
                centre = global_from_world @ np.append(np.array([x, y, z]) + vel_world[oi] * time_s, 1.0)
                g_yaw = heading + np.arctan2(global_from_world[1, 0], global_from_world[0, 0])
                moving = bool(vel_world[oi].any())
                attribute = {"car": "vehicle.moving" if moving else "vehicle.parked",
                             "pedestrian": "pedestrian.moving" if moving else "pedestrian.standing",
                             "cyclist": "cycle.with_rider", "trailer": "vehicle.parked"}[obj.kind]
                t["sample_annotation"].append({
                    "token": ann_tokens[(oi, k)], "sample_token": sample_tokens[k],
                    "instance_token": inst_tokens[oi],
                    "visibility_token": _visibility(int(cast.first[oi]), int(cast.crossing[oi])),
                    "attribute_tokens": [attr_token[attribute]],
                    "translation": centre[:3].tolist(), "size": [float(dy), float(dx), float(dz)],
                    "rotation": yaw_to_quaternion(g_yaw).tolist(),
                    "prev": ann_tokens[(oi, k - 1)] if k else "",
                    "next": ann_tokens[(oi, k + 1)] if k + 1 < keyframes else "",
                    "num_lidar_pts": int(counts[oi]), "num_radar_pts": 0})
        for oi in labelled:
            t["instance"].append({"token": inst_tokens[oi],
                                  "category_token": cat_token[_CATEGORY[scene.objects[oi].kind]],
                                  "nbr_annotations": keyframes, "first_annotation_token": ann_tokens[(oi, 0)],
                                  "last_annotation_token": ann_tokens[(oi, keyframes - 1)]})
        t["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": keyframes,
                           "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                           "name": name, "description": f"synthetic street scene {si} of seed {seed}"})
    t["map"].append({"token": _token("map", seed), "log_tokens": [r["token"] for r in t["log"]],
                     "category": "semantic_prior", "filename": ""})
    for table, records in t.items():
        write_text_atomic(out / VERSION / f"{table}.json", json.dumps(records))
    return SyntheticNuScenes(out, VERSION, hit_ids, instances_out, velocities)
