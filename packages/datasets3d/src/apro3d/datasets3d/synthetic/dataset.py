"""Write seeded synthetic scenes as a complete KITTI-format dataset.

``generate_frame(seed, index)`` draws scene ``index`` of ``seed`` (independent of how many frames
are generated, so frame 7 of seed 0 is always the same), sweeps the LiDAR from the default pose and
labels what it sees; ``generate_dataset`` writes the KITTI layout::

    OUT/training/velodyne/000000.bin   float32 x, y, z, intensity
    OUT/training/label_2/000000.txt    KITTI labels (camera frame, 2 decimals, DontCare last)
    OUT/training/calib/000000.txt      a KITTI-like synthetic calibration
    OUT/training/planes/000000.txt     the ground plane (rect camera frame, KITTI's planes format)
    OUT/ImageSets/{train,val,trainval}.txt
    OUT/image_shapes.json              image size per frame (there are no images)
    OUT/synthetic.json                 seed and generator settings
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from apro3d.datasets3d._io import write_bytes_atomic, write_text_atomic
from apro3d.datasets3d.kitti.calibration import Calibration
from apro3d.datasets3d.kitti.labels import format_label_lines
from apro3d.datasets3d.synthetic.labelling import SyntheticLabels, label_objects, synthetic_calibration
from apro3d.datasets3d.synthetic.lidar import LidarConfig, scan
from apro3d.datasets3d.synthetic.scene import Scene, SceneConfig, sample_scene

__all__ = ["SyntheticFrame", "generate_frame", "render_scene", "generate_dataset", "IMAGE_SHAPE"]

IMAGE_SHAPE = (375, 1242)  # (height, width) of the synthetic camera 2


@dataclass(frozen=True)
class SyntheticFrame:
    """points: (N, 4) float32 LiDAR frame; hit_id: (N,) int32 scene object of each point (-1 ground);
    scene: the world; sensor_pose: (4, 4) world ← LiDAR; calib; labels: what the label file says."""

    points: np.ndarray
    hit_id: np.ndarray
    scene: Scene
    sensor_pose: np.ndarray
    calib: Calibration
    labels: SyntheticLabels


def _frame_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def generate_frame(seed: int, index: int, scene_config: SceneConfig | None = None,
                   lidar_config: LidarConfig | None = None,
                   image_shape: tuple[int, int] = IMAGE_SHAPE) -> SyntheticFrame:
    """Scene ``index`` of ``seed``, swept from the default sensor pose and labelled."""
    rng = _frame_rng(seed, index)
    scene = sample_scene(rng, scene_config)
    return render_scene(scene, rng, lidar_config, image_shape=image_shape)


def render_scene(scene: Scene, rng: np.random.Generator, lidar_config: LidarConfig | None = None,
                 sensor_pose: np.ndarray | None = None,
                 image_shape: tuple[int, int] = IMAGE_SHAPE) -> SyntheticFrame:
    """Sweep ``scene`` from ``sensor_pose`` (default: ``scene.default_sensor_pose()``; only a yaw
    rotation is supported for the labels) and label what the synthetic camera sees."""
    lidar = lidar_config or LidarConfig.hdl64e()
    pose = scene.default_sensor_pose() if sensor_pose is None else np.asarray(sensor_pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"sensor_pose: expected a (4, 4) matrix, got {pose.shape}")
    if not np.allclose(pose[2, :3], [0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError("sensor_pose: expected a level sensor (rotation about z only), got a tilted pose")
    points, hit_id, cast = scan(scene.triangles(), pose, lidar, rng,
                                np.array([o.reflectivity for o in scene.objects]), scene.ground_reflectivity)
    inv = np.linalg.inv(pose)
    boxes = np.array([o.box for o in scene.objects], dtype=np.float64).reshape(-1, 7)
    boxes_lidar = boxes.copy()
    boxes_lidar[:, :3] = boxes[:, :3] @ inv[:3, :3].T + inv[:3, 3]
    yaw = np.arctan2(pose[1, 0], pose[0, 0])
    boxes_lidar[:, 6] = (boxes[:, 6] - yaw + np.pi) % (2 * np.pi) - np.pi
    vertices = [np.asarray(m.vertices) @ inv[:3, :3].T + inv[:3, 3] for m in scene.meshes()]
    num_points = np.bincount(hit_id[hit_id >= 0], minlength=len(scene.objects))
    calib = synthetic_calibration(image_shape=image_shape)
    labels = label_objects(boxes_lidar, [o.label for o in scene.objects], vertices, num_points,
                           cast.crossing, cast.first, calib, image_shape)
    order = np.argsort(labels.labels.type == "DontCare", kind="stable")  # KITTI lists DontCare last
    labels = SyntheticLabels(labels.labels[order], labels.boxes[order], labels.object_index[order],
                             labels.num_points[order], labels.visible_fraction[order])
    return SyntheticFrame(points, hit_id, scene, pose, calib, labels)


def road_plane_rect(frame: SyntheticFrame) -> np.ndarray:
    """(4,) ``(a, b, c, d)``: the scene's ground as KITTI writes road planes, ``a x + b y + c z + d = 0``
    in the rectified camera frame, the normal pointing up (towards -y), as in KITTI's files."""
    ga, gb, gc = frame.scene.ground
    inv = np.linalg.inv(frame.sensor_pose)
    # the world plane n·p + e = 0 with n = (-a, -b, 1), e = -c, carried into LiDAR then rect coordinates
    n_world, e = np.array([-ga, -gb, 1.0]), -gc
    n_lidar = inv[:3, :3] @ n_world
    e_lidar = e - n_lidar @ inv[:3, 3]
    m = frame.calib.lidar_to_rect_matrix
    n_rect = np.linalg.inv(m[:3, :3]).T @ n_lidar  # normals map by the inverse transpose
    e_rect = e_lidar - n_rect @ m[:3, 3]
    plane = np.r_[n_rect, e_rect] / np.linalg.norm(n_rect)
    return plane if plane[1] < 0 else -plane


def _check_count(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def generate_dataset(out: str | os.PathLike, frames: int, seed: int = 0, val_frames: int = 0, *,
                     scene_config: SceneConfig | None = None, lidar_config: LidarConfig | None = None,
                     overwrite: bool = False) -> Path:
    """Write ``frames`` synthetic frames in the KITTI layout under ``out``; return ``out``.

    The last ``val_frames`` frames form ``ImageSets/val.txt``, the others ``train.txt``.
    An existing ``out/training`` is an error unless ``overwrite``: then its frames are replaced and
    frame files beyond the new count are removed, so the folder holds exactly the new dataset.
    """
    frames = _check_count(frames, "frames", 1)
    val_frames = _check_count(val_frames, "val_frames", 0)
    seed = _check_count(seed, "seed", 0)
    if val_frames > frames:
        raise ValueError(f"val_frames: expected at most frames={frames}, got {val_frames}")
    out = Path(out)
    if (out / "training").exists() and not overwrite:
        raise ValueError(f"out: {out / 'training'} already exists (pass overwrite=True to replace it)")
    dirs = {k: out / "training" / k for k in ("velodyne", "label_2", "calib", "planes")}
    for d in (*dirs.values(), out / "ImageSets"):
        d.mkdir(parents=True, exist_ok=True)
    lidar = lidar_config or LidarConfig.hdl64e()
    scene_cfg = scene_config or SceneConfig()
    ids = [f"{i:06d}" for i in range(frames)]
    shapes = {}
    for i, frame_id in enumerate(ids):
        f = generate_frame(seed, i, scene_cfg, lidar)
        write_bytes_atomic(dirs["velodyne"] / f"{frame_id}.bin",
                           np.ascontiguousarray(f.points, "<f4").tobytes())
        lines = format_label_lines(f.labels.labels)
        write_text_atomic(dirs["label_2"] / f"{frame_id}.txt", "".join(line + "\n" for line in lines))
        f.calib.write(dirs["calib"] / f"{frame_id}.txt")
        a, b, c, d = road_plane_rect(f)
        write_text_atomic(dirs["planes"] / f"{frame_id}.txt",
                          f"# Plane\nWidth 4\nHeight 1\n{a:.6e} {b:.6e} {c:.6e} {d:.6e}\n")
        shapes[f"training/{frame_id}"] = {"source": "synthetic camera 2",
                                          "width_height": [IMAGE_SHAPE[1], IMAGE_SHAPE[0]]}
    if overwrite:
        keep = set(ids)
        for d in dirs.values():
            for stale in d.iterdir():
                if stale.is_file() and stale.suffix in (".bin", ".txt") and stale.stem not in keep:
                    stale.unlink()
    n_train = frames - val_frames
    for name, part in (("train", ids[:n_train]), ("val", ids[n_train:]), ("trainval", ids)):
        write_text_atomic(out / "ImageSets" / f"{name}.txt", "".join(i + "\n" for i in part))
    write_text_atomic(out / "image_shapes.json", json.dumps(shapes, indent=1) + "\n")
    meta = {"generator": "apro3d.datasets3d.synthetic", "seed": seed, "frames": frames,
            "val_frames": val_frames, "scene_config": asdict(scene_cfg), "lidar_config": asdict(lidar)}
    write_text_atomic(out / "synthetic.json", json.dumps(meta, indent=1) + "\n")
    return out
