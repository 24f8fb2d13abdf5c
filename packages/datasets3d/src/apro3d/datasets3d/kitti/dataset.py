"""The KITTI 3D object dataset in its official layout, read into typed :class:`Frame` objects.

Layout (``root``)::

    ImageSets/{train,val,test,...}.txt     one frame id per line
    training/ velodyne/*.bin  label_2/*.txt  calib/*.txt  [image_2/*.png]  [planes/*.txt]
                                                   (a plane goes to frame.meta["road_plane"])
    testing/  velodyne/*.bin                 calib/*.txt  [image_2/*.png]

The split ``"test"`` reads ``testing/``; every other split reads ``training/``. Labels are converted
to LiDAR boxes with ``apro3d.box_ops.camera_to_lidar``; DontCare lines become 2D regions in
``frame.meta["dontcare_bbox"]`` (kept for evaluation, never a training target).

Image sizes (for the camera-2 field-of-view crop) come, per frame, from the PNG header when
``image_2`` exists, else from ``image_shapes`` (a mapping or a JSON file; by default
``root/image_shapes.json`` when present), else from ``default_image_shape`` with a warning.
"""

from __future__ import annotations

import json
import os
import struct
import warnings
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from apro3d.datasets3d.cropping import check_point_cloud_range, crop_to_range
from apro3d.datasets3d.frame import Frame
from apro3d.datasets3d.kitti.calibration import Calibration
from apro3d.datasets3d.kitti.labels import KittiLabels, read_label_file

__all__ = ["KittiDataset", "KITTI_TYPES", "kitti_difficulty", "read_velodyne", "read_png_shape", "read_road_plane",
           "DEFAULT_IMAGE_SHAPE"]

DEFAULT_IMAGE_SHAPE = (375, 1242)  # (height, width) of most KITTI image_2 frames
DEFAULT_CLASSES = ("Car", "Pedestrian", "Cyclist")
#: the object types of the official KITTI devkit's label format
KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")

# The official difficulty levels: minimum 2D box height (px), maximum occlusion level and truncation.
_MIN_HEIGHT = (40.0, 25.0, 25.0)
_MAX_OCCLUSION = (0, 1, 2)
_MAX_TRUNCATION = (0.15, 0.3, 0.5)


def kitti_difficulty(bbox: np.ndarray, occluded: np.ndarray, truncated: np.ndarray) -> np.ndarray:
    """(n,) int8 official difficulty: 0 easy, 1 moderate, 2 hard, -1 none of them.

    bbox: (n, 4) ``left, top, right, bottom`` pixels; occluded: (n,) int; truncated: (n,) float.
    A level's conditions are 2D height >= 40/25/25 px, occlusion <= 0/1/2, truncation <= 0.15/0.3/0.5;
    an object gets the easiest level it satisfies.
    """
    bbox = np.asarray(bbox, dtype=np.float64).reshape(-1, 4)
    height = bbox[:, 3] - bbox[:, 1]
    occluded = np.asarray(occluded)
    truncated = np.asarray(truncated, dtype=np.float64)
    out = np.full(height.shape, -1, dtype=np.int8)
    for level in (2, 1, 0):  # easier levels overwrite harder ones
        ok = ((height >= _MIN_HEIGHT[level]) & (occluded <= _MAX_OCCLUSION[level])
              & (truncated <= _MAX_TRUNCATION[level]))
        out[ok] = level
    return out


def read_velodyne(path: str | os.PathLike) -> np.ndarray:
    """(N, 4) float32 ``x, y, z, reflectance`` of a KITTI ``.bin`` scan.

    A file whose size is not a multiple of 16 bytes (4 float32 per point) is truncated or not a scan:
    ``ValueError`` naming the file and its size.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI velodyne scan not found: {path}")
    data = path.read_bytes()
    if len(data) % 16:
        raise ValueError(f"{path}: expected a KITTI velodyne scan of float32 x, y, z, reflectance "
                         f"(a multiple of 16 bytes), got {len(data)} bytes (truncated or corrupt file; "
                         f"{len(data) % 16} stray bytes after point {len(data) // 16})")
    return np.frombuffer(data, dtype="<f4").reshape(-1, 4).astype(np.float32)


def read_road_plane(path: str | os.PathLike) -> np.ndarray:
    """(4,) float64 ``(a, b, c, d)`` of a KITTI ``planes/*.txt`` road plane ``a x + b y + c z + d = 0``
    in the rectified camera frame (the file's last non-comment line; ``Width``/``Height`` lines skipped)."""
    path = Path(path)
    values = None
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#") or tokens[0] in ("Width", "Height"):
            continue
        try:
            numbers = np.array([float(t) for t in tokens])
        except ValueError:
            raise ValueError(f"{path}, line {lineno}: expected 4 numbers (a b c d), got {line!r}") from None
        if numbers.shape != (4,) or not np.isfinite(numbers).all() or not np.any(numbers[:3]):
            raise ValueError(f"{path}, line {lineno}: expected 4 finite numbers (a b c d) with a non-zero "
                             f"normal, got {line!r}")
        values = numbers
    if values is None:
        raise ValueError(f"{path}: expected a road plane line 'a b c d', found none")
    return values


def read_png_shape(path: str | os.PathLike) -> tuple[int, int]:
    """(height, width) from a PNG file's IHDR header (the pixels are not read)."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise ValueError(f"{path}: expected a PNG image (signature and IHDR header), got "
                         f"{len(head)} bytes that are not one")
    width, height = struct.unpack(">II", head[16:24])
    return int(height), int(width)


def _shape_from_entry(value, where: str) -> tuple[int, int]:
    if isinstance(value, Mapping):
        if "width_height" in value:
            w, h = value["width_height"]
            return int(h), int(w)
        if "height" in value and "width" in value:
            return int(value["height"]), int(value["width"])
        raise ValueError(f"{where}: expected {{'width_height': [w, h]}} or {{'height', 'width'}}, "
                         f"got keys {sorted(value)}")
    if isinstance(value, Sequence) and len(value) == 2:
        return int(value[0]), int(value[1])
    raise ValueError(f"{where}: expected an image shape (height, width), got {value!r}")


class KittiDataset:
    """A KITTI split: ``len()``, ``dataset[i]`` (training-ready frames) and ``read_frame(frame_id)``.

    root:        dataset root (the folder holding ``ImageSets``, ``training``, ``testing``).
    split:       ``"train"``, ``"val"``, ``"test"``, ``"trainval"`` or the name of any
                 ``ImageSets`` file (``"sample"`` or ``"sample.txt"``); ``"test"`` reads ``testing/``.
    classes:     class names trained on; ``dataset[i]`` keeps these boxes only and labels them with
                 their 0-based index in ``classes`` (``frame.annotations["label"]``).
    fov_only:    ``dataset[i]`` keeps only points that project into the camera-2 image.
    image_shapes: None, a mapping ``frame_id`` (or ``"training/<id>"``) → ``(height, width)`` or
                 ``{"width_height": [w, h]}``, or the path of such a JSON file.
    point_cloud_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)``: ``dataset[i]`` keeps points in
                 ``[min, max)`` and boxes whose centre's x, y lie in that range.
    velodyne:    the point folder: ``"velodyne"`` (full scans) or ``"velodyne_reduced"``.
    default_image_shape: used, with a warning, where no image size is known.
    """

    def __init__(self, root: str | os.PathLike, split: str = "train",
                 classes: Sequence[str] = DEFAULT_CLASSES, fov_only: bool = True,
                 image_shapes: Mapping | str | os.PathLike | None = None,
                 point_cloud_range: Sequence[float] | None = None, velodyne: str = "velodyne",
                 default_image_shape: tuple[int, int] = DEFAULT_IMAGE_SHAPE) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise ValueError(f"root: expected a KITTI dataset folder, got {self.root} (not a directory)")
        if not isinstance(split, str) or not split:
            raise ValueError(f"split: expected a split name such as 'train', got {split!r}")
        self.split = split[:-4] if split.endswith(".txt") else split
        self.folder = self.root / ("testing" if self.split == "test" else "training")
        set_file = self.root / "ImageSets" / f"{self.split}.txt"
        if not set_file.is_file():
            available = sorted(p.stem for p in (self.root / "ImageSets").glob("*.txt"))
            raise ValueError(f"split: expected an ImageSets file {set_file}, not found "
                             f"(available: {', '.join(available) or 'none'})")
        self.frame_ids = self._read_ids(set_file)
        classes = tuple(classes)
        if not classes or not all(isinstance(c, str) and c for c in classes) or "DontCare" in classes:
            raise ValueError(f"classes: expected non-empty class names other than 'DontCare', got {classes}")
        if len(set(classes)) != len(classes):
            raise ValueError(f"classes: expected distinct names, got {classes}")
        self.classes = classes
        self.fov_only = bool(fov_only)
        self.point_cloud_range = None if point_cloud_range is None else \
            check_point_cloud_range(point_cloud_range)
        if velodyne not in ("velodyne", "velodyne_reduced"):
            raise ValueError(f"velodyne: expected 'velodyne' or 'velodyne_reduced', got {velodyne!r}")
        self.velodyne = velodyne
        self.default_image_shape = _shape_from_entry(default_image_shape, "default_image_shape")
        self._image_shapes = self._load_image_shapes(image_shapes)
        self._warned_default = False
        self._unknown_by_frame: dict[str, Counter] = {}

    @property
    def unknown_classes(self) -> Counter:
        """Objects of a type that is neither a KITTI type nor one of ``classes``, per type name, over the
        distinct frames read so far (they are not trained on; the metric does not score them)."""
        total: Counter = Counter()
        for counts in self._unknown_by_frame.values():
            total.update(counts)
        return total

    # ---------------------------------------------------------------- set-up
    @staticmethod
    def _read_ids(set_file: Path) -> list[str]:
        ids = []
        for lineno, line in enumerate(set_file.read_text().splitlines(), start=1):
            token = line.strip()
            if not token:
                continue
            if not token.isdigit() or len(token.split()) != 1:
                raise ValueError(f"{set_file}, line {lineno}: expected a frame id of digits, got {line!r}")
            ids.append(token)
        return ids

    def _load_image_shapes(self, image_shapes) -> dict[str, tuple[int, int]]:
        source = "image_shapes"
        if image_shapes is None:
            default = self.root / "image_shapes.json"
            if not default.is_file():
                return {}
            image_shapes = default
        if isinstance(image_shapes, (str, os.PathLike)):
            source = str(image_shapes)
            try:
                image_shapes = json.loads(Path(image_shapes).read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ValueError(f"image_shapes: cannot read JSON file {source}: {exc}") from exc
        if not isinstance(image_shapes, Mapping):
            raise ValueError(f"image_shapes: expected a mapping, a JSON file or None, "
                             f"got {type(image_shapes).__name__}")
        return {str(k): _shape_from_entry(v, f"{source}[{k!r}]") for k, v in image_shapes.items()}

    # ---------------------------------------------------------------- access
    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, index: int) -> Frame:
        """The training-ready frame: trained classes only (0-based ``annotations["label"]``), points
        cropped to the camera-2 FOV (``fov_only``) and to ``point_cloud_range``."""
        if not isinstance(index, (int, np.integer)):
            raise ValueError(f"index: expected an integer, got {type(index).__name__}")
        if not -len(self) <= index < len(self):
            raise IndexError(f"index: expected -{len(self)} <= index < {len(self)}, got {index}")
        frame = self.read_frame(self.frame_ids[int(index)])
        return self.prepare(frame)

    def prepare(self, frame: Frame) -> Frame:
        """Class filter, FOV crop and range crop of a frame from :meth:`read_frame`."""
        keep = np.isin(frame.names, self.classes)
        frame = frame.select_boxes(keep)
        label = np.array([self.classes.index(n) for n in frame.names], dtype=np.int64)
        frame = Frame(frame.frame_id, frame.points, frame.boxes, frame.names, frame.difficulty, frame.calib,
                      frame.image_shape, {**frame.annotations, "label": label}, frame.meta)
        points = frame.points
        if self.fov_only:
            points = points[frame.calib.fov_mask(points, frame.image_shape)]
        frame = frame.with_points(np.ascontiguousarray(points))
        if self.point_cloud_range is not None:
            frame = crop_to_range(frame, self.point_cloud_range)
        return frame

    def image_shape(self, frame_id: str) -> tuple[int, int]:
        """(height, width) of the frame's camera-2 image (PNG header, mapping, or the default)."""
        png = self.folder / "image_2" / f"{frame_id}.png"
        if png.is_file():
            return read_png_shape(png)
        for key in (f"{self.folder.name}/{frame_id}", frame_id):
            if key in self._image_shapes:
                return self._image_shapes[key]
        if not self._warned_default:
            warnings.warn(f"KittiDataset: no image_2 PNG and no image_shapes entry for frame {frame_id} "
                          f"(and possibly others) under {self.folder}; using the default image shape "
                          f"{self.default_image_shape} (height, width) for the camera FOV", stacklevel=2)
            self._warned_default = True
        return self.default_image_shape

    def read_frame(self, frame_id: str) -> Frame:
        """The frame as stored: all points, every labelled object but DontCare (LiDAR boxes, official
        difficulty, the label fields in ``annotations``), DontCare 2D boxes in
        ``meta["dontcare_bbox"]`` (D, 4), the road plane (rect frame) in ``meta["road_plane"]`` where
        ``planes/`` has one. No augmentation, no crop."""
        frame_id = str(frame_id)
        scan = self.folder / self.velodyne / f"{frame_id}.bin"
        points = read_velodyne(scan)
        finite = np.isfinite(points).all(axis=1)
        if not finite.all():
            warnings.warn(f"{scan}: {int((~finite).sum())} of {len(points)} points have NaN or inf values; "
                          "they are dropped", stacklevel=2)
            points = points[finite]
        if len(points) == 0:
            warnings.warn(f"{scan}: empty scan (no points with finite values); the frame has no detections",
                          stacklevel=2)
        calib = Calibration.from_file(self.folder / "calib" / f"{frame_id}.txt")
        label_file = self.folder / "label_2" / f"{frame_id}.txt"
        if label_file.is_file():
            labels = read_label_file(label_file)
        elif self.split == "test":
            labels = KittiLabels.empty()
        else:
            raise FileNotFoundError(f"KITTI label file not found: {label_file}")
        self._count_unknown_classes(frame_id, labels, label_file)
        care = labels.type != "DontCare"
        dont_care = labels[~care]
        labels = labels[care]
        boxes = self._lidar_boxes(labels, calib, label_file)
        annotations = {
            "truncated": labels.truncated.astype(np.float32),
            "occluded": labels.occluded.astype(np.int8),
            "alpha": labels.alpha.astype(np.float32),
            "bbox": labels.bbox.astype(np.float32),
        }
        return Frame(
            frame_id=frame_id, points=points, boxes=boxes, names=labels.type,
            difficulty=kitti_difficulty(labels.bbox, labels.occluded, labels.truncated),
            calib=calib, image_shape=self.image_shape(frame_id), annotations=annotations,
            meta=self._meta(frame_id, dont_care, label_file),
        )

    def _count_unknown_classes(self, frame_id: str, labels: KittiLabels, label_file: Path) -> None:
        unknown = ~np.isin(labels.type, KITTI_TYPES + self.classes)
        if not unknown.any():
            return
        counts = Counter(str(t) for t in labels.type[unknown])
        if not self._unknown_by_frame:
            names = ", ".join(f"{n!r} ({c})" for n, c in sorted(counts.items()))
            warnings.warn(f"{label_file}: objects of unknown class {names}: neither a KITTI type nor one "
                          f"of classes {list(self.classes)}; they are neither trained on nor scored (counted in "
                          "KittiDataset.unknown_classes; further files are not warned about)", stacklevel=3)
        self._unknown_by_frame[frame_id] = counts

    def _meta(self, frame_id: str, dont_care: KittiLabels, label_file: Path) -> dict:
        meta = {"dontcare_bbox": dont_care.bbox.astype(np.float32), "label_file": str(label_file)}
        plane_file = self.folder / "planes" / f"{frame_id}.txt"
        if plane_file.is_file():
            meta["road_plane"] = read_road_plane(plane_file)
        return meta

    @staticmethod
    def _lidar_boxes(labels: KittiLabels, calib: Calibration, label_file: Path) -> np.ndarray:
        if len(labels) == 0:
            return np.zeros((0, 7), dtype=np.float32)
        dims = labels.dimensions
        bad = np.nonzero(~(dims > 0).all(axis=1))[0]
        if bad.size:
            # name the line: count non-blank lines, the parser's numbering skips nothing
            lines = [i for i, line in enumerate(label_file.read_text().splitlines(), 1) if line.strip()
                     and line.split()[0] != "DontCare"]
            lineno = lines[bad[0]] if bad[0] < len(lines) else "?"
            raise ValueError(f"{label_file}, line {lineno}: {labels.type[bad[0]]}: expected positive "
                             f"dimensions h, w, l, got {dims[bad[0]].tolist()}")
        from apro3d.box_ops import camera_to_lidar

        cam = np.concatenate([labels.location, dims[:, [2, 0, 1]], labels.rotation_y[:, None]], axis=1)
        return np.asarray(camera_to_lidar(cam, calib), dtype=np.float32)
