"""``NuScenesDataset``: multi-sweep LiDAR frames with the 10 detection classes, from the official layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..frame import Frame
from ._geometry import quaternion_to_matrix
from .cbgs import class_balanced_indices
from .constants import BIKE_RACK_CATEGORY, CATEGORY_TO_DETECTION_NAME, CLASS_NAMES
from .splits import SPLIT_VERSIONS, split_scenes
from .tables import NuScenesTables, TableError

__all__ = ["NuScenesDataset", "read_lidar_file"]

#: Sweep points closer than this to the sensor in x and y (the ego vehicle's own body) are removed.
EGO_RADIUS = 1.0
_TRAIN_SPLITS = ("train", "mini_train")


def read_lidar_file(path: str | Path) -> np.ndarray:
    """A nuScenes ``.pcd.bin`` scan as (N, 5) float32: x, y, z, intensity, ring index."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path: LiDAR file {path} not found")
    data = np.fromfile(path, dtype=np.float32)
    if data.size % 5:
        raise ValueError(f"path: {path} holds {data.size} float32 values, expected a multiple of 5 "
                         "(x, y, z, intensity, ring)")
    return data.reshape(-1, 5)


class NuScenesDataset:
    """nuScenes LiDAR frames in the key frame's LIDAR_TOP frame.

    root:     folder with ``samples/``, ``sweeps/`` and the ``<version>/`` tables.
    version:  ``"v1.0-trainval"``, ``"v1.0-mini"`` or ``"v1.0-test"``.
    split:    ``"train"``/``"val"`` (trainval), ``"test"``, ``"mini_train"``/``"mini_val"`` (mini):
              the official scene lists.
    sweeps:   scans per frame, key frame included (10 as usual). Earlier LIDAR_TOP scans are taken
              along the ``prev`` chain; near the start of a log fewer exist and only those are used
              (never duplicated). Each earlier scan loses its points within ``EGO_RADIUS`` (1 m) of its
              sensor in x and y (the ego vehicle's body), then is moved into the key frame's LiDAR frame
              through its calibration and ego pose.
    cbgs:     class-balanced grouping and sampling over the frames (training sets); ``len`` then
              counts the resampled list, drawn once with ``seed``.
    drop_empty_boxes: drop boxes with no LiDAR and no radar point; default True for the training
              splits and False otherwise (the metric filters evaluation boxes itself).

    Each item is a :class:`~apro3d.datasets3d.frame.Frame`:

    - ``points`` (N, 5) float32: x, y, z, intensity, time lag (s) = key frame time − scan time.
    - ``boxes`` (M, 9) float32: x, y, z (centre), dx (length), dy (width), dz (height), heading, vx, vy
      (m/s, LiDAR frame). Velocities the devkit cannot compute (single annotation, long gap) are 0 with
      ``annotations["velocity_valid"]`` False.
    - ``names`` (M,): one of the 10 detection classes; other categories are not returned.
    - ``annotations``: ``attributes`` ('' for none), ``num_lidar_pts``, ``num_radar_pts`` (int32),
      ``velocity_valid`` (bool), ``tokens`` (sample_annotation tokens).
    - ``meta``: ``sample_token``, ``scene_name``, ``timestamp`` (s), ``lidar_token``,
      ``lidar_to_ego`` / ``ego_to_global`` (4x4 float64), ``num_scans`` (scans accumulated),
      ``bike_racks`` (K, 7) float32 in the same LiDAR frame.
    """

    def __init__(self, root: str | Path, version: str = "v1.0-trainval", split: str = "train",
                 sweeps: int = 10, cbgs: bool = False, seed: int = 0,
                 drop_empty_boxes: bool | None = None) -> None:
        scenes = split_scenes(split)
        if not str(version).endswith(SPLIT_VERSIONS[split].split("-", 1)[1]):
            raise ValueError(f"split: {split!r} belongs to {SPLIT_VERSIONS[split]}, "
                             f"which does not match version {version!r}")
        if isinstance(sweeps, bool) or not isinstance(sweeps, int) or sweeps < 1:
            raise ValueError(f"sweeps: expected an integer >= 1 (scans per frame, key frame included), "
                             f"got {sweeps!r}")
        self.root = Path(root)
        self.tables = NuScenesTables(self.root, version)
        self.split = split
        self.sweeps = sweeps
        self.drop_empty_boxes = split in _TRAIN_SPLITS if drop_empty_boxes is None else bool(drop_empty_boxes)
        self.sample_tokens: list[str] = self.tables.samples_in_scenes(scenes)
        if not self.sample_tokens:
            raise ValueError(f"split: no sample of {version} under {self.root} belongs to a scene of "
                             f"split {split!r}")
        self.indices = np.arange(len(self.sample_tokens), dtype=np.int64)
        if cbgs:
            classes = [self._labels(token)[1] for token in self.sample_tokens]
            self.indices = class_balanced_indices(classes, CLASS_NAMES, np.random.default_rng(seed))

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    def __getitem__(self, index: int) -> Frame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} frames")
        return self.frame(self.sample_tokens[int(self.indices[index])])

    # ------------------------------------------------------------------ one frame
    def frame(self, sample_token: str) -> Frame:
        """The frame of one sample token."""
        t = self.tables
        sample = t.get("sample", sample_token)
        ref_sd = t.lidar_keyframe(sample_token)
        lidar_to_ego, ego_to_global = t.pose(ref_sd)
        global_to_ref = np.linalg.inv(ego_to_global @ lidar_to_ego)
        ref_time = 1e-6 * t.integer("sample_data", ref_sd, "timestamp")

        scans = [self._scan(ref_sd, None, 0.0)]
        sd = ref_sd
        while len(scans) < self.sweeps:
            if not t.string("sample_data", sd, "prev"):
                break
            sd = t.follow("sample_data", sd, "prev", "sample_data")
            sensor_to_ego, sweep_ego_to_global = t.pose(sd)
            ref_from_sweep = global_to_ref @ sweep_ego_to_global @ sensor_to_ego
            time_lag = ref_time - 1e-6 * t.integer("sample_data", sd, "timestamp")
            scans.append(self._scan(sd, ref_from_sweep, time_lag))
        points = np.concatenate(scans, axis=0)

        anns, names, racks = self._labels(sample_token)
        m = len(anns)
        boxes = np.zeros((m, 9), dtype=np.float64)
        velocity_valid = np.zeros(m, dtype=bool)
        rot = global_to_ref[:3, :3]
        for i, ann in enumerate(anns):
            boxes[i, :7] = _box_to_frame(t, ann, global_to_ref)
            v = rot @ t.box_velocity(ann)
            velocity_valid[i] = bool(np.all(np.isfinite(v[:2])))
            boxes[i, 7:9] = v[:2] if velocity_valid[i] else 0.0
        rack_boxes = np.array([_box_to_frame(t, r, global_to_ref) for r in racks],
                              dtype=np.float32).reshape(-1, 7)
        attributes = []
        for ann in anns:
            attr = t.attribute_names(ann)
            attributes.append(attr[0] if len(attr) == 1 else "")
        annotations = {
            "attributes": np.array(attributes, dtype=object).astype(str).reshape(m),
            "num_lidar_pts": np.array([t.integer("sample_annotation", a, "num_lidar_pts") for a in anns],
                                      dtype=np.int32).reshape(m),
            "num_radar_pts": np.array([t.integer("sample_annotation", a, "num_radar_pts") for a in anns],
                                      dtype=np.int32).reshape(m),
            "velocity_valid": velocity_valid,
            "tokens": np.array([a["token"] for a in anns], dtype=object).astype(str).reshape(m),
        }
        meta = {
            "sample_token": sample_token,
            "scene_name": t.scene_name(sample),
            "timestamp": t.sample_timestamp(sample),
            "lidar_token": ref_sd["token"],
            "lidar_to_ego": lidar_to_ego,
            "ego_to_global": ego_to_global,
            "num_scans": len(scans),
            "bike_racks": rack_boxes,
        }
        return Frame(frame_id=sample_token, points=points, boxes=boxes.astype(np.float32),
                     names=np.array(names, dtype=object).astype(str).reshape(m),
                     annotations=annotations, meta=meta)

    def _scan(self, sd: dict, ref_from_sweep: np.ndarray | None, time_lag: float) -> np.ndarray:
        filename = self.tables.string("sample_data", sd, "filename")
        raw = read_lidar_file(self.root / filename)
        if ref_from_sweep is not None:
            near = (np.abs(raw[:, 0]) < EGO_RADIUS) & (np.abs(raw[:, 1]) < EGO_RADIUS)
            raw = raw[~near]
        out = np.empty((raw.shape[0], 5), dtype=np.float32)
        if ref_from_sweep is None:
            out[:, :3] = raw[:, :3]
        else:
            xyz = raw[:, :3].astype(np.float64) @ ref_from_sweep[:3, :3].T + ref_from_sweep[:3, 3]
            out[:, :3] = xyz
        out[:, 3] = raw[:, 3]
        out[:, 4] = time_lag
        return out

    def _labels(self, sample_token: str) -> tuple[list[dict], list[str], list[dict]]:
        """(kept annotations, their class names, bike-rack annotations) of a sample."""
        t = self.tables
        anns, names, racks = [], [], []
        for ann in t.sample_annotations(sample_token):
            category = t.category_name(ann)
            if category == BIKE_RACK_CATEGORY:
                racks.append(ann)
            name = CATEGORY_TO_DETECTION_NAME.get(category)
            if name is None:
                continue
            if self.drop_empty_boxes and (t.integer("sample_annotation", ann, "num_lidar_pts")
                                          + t.integer("sample_annotation", ann, "num_radar_pts")) == 0:
                continue
            anns.append(ann)
            names.append(name)
        return anns, names, racks


def _box_to_frame(t: NuScenesTables, ann: dict, global_to_ref: np.ndarray) -> np.ndarray:
    """A global nuScenes box (translation, size [w, l, h], rotation) → [x, y, z, dx, dy, dz, heading]."""
    centre = t.vector("sample_annotation", ann, "translation", 3)
    w, length, h = t.vector("sample_annotation", ann, "size", 3)
    if not (w > 0 and length > 0 and h > 0):
        raise TableError(f"nuScenes table 'sample_annotation' token {ann['token']!r}: field 'size': "
                         f"expected positive [w, l, h], got {[w, length, h]}")
    rot = global_to_ref[:3, :3] @ quaternion_to_matrix(t.rotation("sample_annotation", ann))
    xyz = global_to_ref[:3, :3] @ centre + global_to_ref[:3, 3]
    heading = np.arctan2(rot[1, 0], rot[0, 0])
    return np.array([xyz[0], xyz[1], xyz[2], length, w, h, heading])
