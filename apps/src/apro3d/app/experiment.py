"""The application's configuration tree and the builders that turn it into data and models.

Models are chosen from the explicit table ``architectures.ARCHITECTURES``, never from a registry
filled by import side effects. Every leaf config is the owning package's own frozen dataclass
(``SECONDConfig``, ``RoiFeatureEncoderConfig``, ...), so a YAML key means exactly what the package
documents.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn

from apro3d.roi_refiners.postprocess import PostProcessConfig as RefinedPostProcessConfig

from .architectures import ARCHITECTURES, get_architecture, resolve
from .config import ConfigError, apply_overrides, build, load_yaml, to_dict
from .optim import OptimConfig
from .trainer import TrainConfig

__all__ = [
    "AugmentConfig", "SyntheticDataConfig", "DataConfig", "ModelConfig", "AppConfig",
    "load_config", "build_model", "TrainingFrames", "collate_for_model", "model_loss", "ARCHITECTURES",
]


@dataclass(frozen=True)
class AugmentConfig:
    """Training-time augmentation (OpenPCDet's KITTI recipe by default).

    ``gt_limit_whole_scene``: GT sampling tops each class up to its count (True, OpenPCDet's
    ``kitti_dataset.yaml``) or pastes the count on top of the scene (False, APRO3D-Net's
    ``swh_kitti.yaml``); ``gt_drop_difficulties``: difficulty levels left out of the database (both
    official configs drop -1). ``shuffle_points``: shuffle each training frame's points before the
    voxel cap (OpenPCDet's ``shuffle_points``; evaluation never shuffles).
    """

    gt_sampling: Mapping[str, int] = field(default_factory=dict)  # class -> objects per frame; {} = off
    gt_min_points: int = 5
    gt_limit_whole_scene: bool = True
    gt_drop_difficulties: tuple[int, ...] = (-1,)
    shuffle_points: bool = True
    flip_x: bool = True
    rotation: tuple[float, float] | None = (-0.78539816, 0.78539816)
    scaling: tuple[float, float] | None = (0.95, 1.05)


@dataclass(frozen=True)
class SyntheticDataConfig:
    """How to generate the synthetic world when its folder does not exist yet."""

    frames: int = 120
    val_frames: int = 24
    seed: int = 0


@dataclass(frozen=True)
class NuScenesDataConfig:
    version: str = "v1.0-trainval"
    sweeps: int = 10
    cbgs: bool = True  # class-balanced grouping and sampling of the training split


@dataclass(frozen=True)
class DataConfig:
    kind: Literal["kitti", "synthetic", "nuscenes"]
    root: str  # relative paths are relative to the working directory
    classes: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
    train_split: str = "train"
    val_split: str = "val"
    fov_only: bool = True  # KITTI-format data: keep the camera-2 field of view only
    image_shapes: str | None = None  # KITTI without image_2: a JSON of image sizes (see datasets3d)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    synthetic: SyntheticDataConfig | None = None
    nuscenes: NuScenesDataConfig | None = None

    def __post_init__(self) -> None:
        if self.kind == "nuscenes":
            if self.nuscenes is None:
                raise ValueError("nuscenes: data.kind 'nuscenes' needs a nuscenes section (version, sweeps)")
            if self.augment.gt_sampling:
                raise ValueError("augment.gt_sampling: the ground-truth database is built from KITTI-format "
                                 "frames; set it to {} for nuScenes")
        elif self.nuscenes is not None:
            raise ValueError(f"nuscenes: only for data.kind 'nuscenes', not {self.kind!r}")


@dataclass(frozen=True)
class ModelConfig:
    """``architecture`` names an entry of ``ARCHITECTURES``; it decides the dataclass that ``rpn`` and
    ``refiner`` are read into (``SECONDConfig``, ``PartA2Config``, ``RoiFeatureEncoderConfig``, ...)."""

    architecture: str
    rpn: Any
    refiner: Any = None
    refined_post_processing: RefinedPostProcessConfig = field(default_factory=RefinedPostProcessConfig)

    @staticmethod
    def config_field_types(data: Mapping[str, Any], path: str = "") -> dict[str, Any]:
        """The strict loader's hook: the types of ``rpn`` / ``refiner`` follow ``architecture``."""
        name = data.get("architecture")
        where = f"{path}.architecture" if path else "architecture"
        if not isinstance(name, str) or name not in ARCHITECTURES:
            raise ConfigError(f"{where}: expected one of {sorted(ARCHITECTURES)}, got {name!r}")
        arch = ARCHITECTURES[name]
        types_ = {"rpn": resolve(arch.rpn_config)}
        if arch.refiner_config is not None:
            types_["refiner"] = resolve(arch.refiner_config)
        return types_

    def __post_init__(self) -> None:
        arch = get_architecture(self.architecture)
        rpn_cls = resolve(arch.rpn_config)
        if not isinstance(self.rpn, rpn_cls):
            raise ValueError(f"rpn: architecture {self.architecture!r} expects a {rpn_cls.__name__}, "
                             f"got {type(self.rpn).__name__}")
        if arch.refiner_config is None:
            if self.refiner is not None:
                raise ValueError(f"refiner: architecture {self.architecture!r} has no refiner; remove the key")
            return
        refiner_cls = resolve(arch.refiner_config)
        if self.refiner is None:
            raise ValueError(f"refiner: architecture {self.architecture!r} needs a {refiner_cls.__name__} "
                             f"section")
        if not isinstance(self.refiner, refiner_cls):
            raise ValueError(f"refiner: architecture {self.architecture!r} expects a {refiner_cls.__name__}, "
                             f"got {type(self.refiner).__name__}")


@dataclass(frozen=True)
class AppConfig:
    data: DataConfig
    model: ModelConfig
    train: TrainConfig = field(default_factory=TrainConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)

    def __post_init__(self) -> None:
        names = self.model.rpn.class_names
        if tuple(names) != tuple(self.data.classes):
            raise ValueError(f"model.rpn.head.classes {list(names)} must equal data.classes "
                             f"{list(self.data.classes)} (same order: labels are indices into it)")
        if self.model.refiner is not None and self.model.refiner.num_classes != len(names):
            raise ValueError(f"model.refiner.num_classes: expected {len(names)} like data.classes, "
                             f"got {self.model.refiner.num_classes}")


def load_config(path: str | os.PathLike, overrides: Sequence[str] = ()) -> AppConfig:
    """Read a YAML config (and its ``_base_`` chain), apply ``key=value`` overrides, validate strictly.
    The ``train`` and ``optim`` sections have defaults for every key: a key a YAML leaves out (e.g.
    ``train.freeze_rpn``) can still be ``--set``; a key of no section (a typo) is refused."""
    data = dict(load_yaml(path))
    for section, cls in (("train", TrainConfig), ("optim", OptimConfig)):
        given = data.get(section)
        if given is None or isinstance(given, Mapping):
            data[section] = {**to_dict(cls()), **(given or {})}
    data = apply_overrides(data, overrides)
    try:
        return build(AppConfig, data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


# --------------------------------------------------------------------------------------------------
# models


def build_model(cfg: ModelConfig) -> nn.Module:
    """The detector of ``cfg.architecture``: a single-stage module, or ``TwoStageDetector(rpn, refiner)``
    (which checks the refiner's feature maps against the RPN's at construction)."""
    arch = get_architecture(cfg.architecture)
    if arch.one_stage is not None:
        return resolve(arch.one_stage)(cfg.rpn)
    from .two_stage import TwoStageDetector

    rpn = resolve(arch.rpn)(cfg.rpn)
    refiner = resolve(arch.refiner)(cfg.refiner)
    return TwoStageDetector(rpn, refiner, cfg.refined_post_processing)


def model_loss(model: nn.Module, batch) -> dict[str, Tensor]:
    """The training losses of either architecture for a ``FrameBatch``."""
    out = model(batch.point_batch(), gt=batch.ground_truth())
    if not out.losses:
        raise RuntimeError("the model returned no losses in training mode")
    return dict(out.losses)


def collate_for_model(samples, device: torch.device):
    from apro3d.datasets3d.batching import collate_frames

    return collate_frames(samples).to(device)


# --------------------------------------------------------------------------------------------------
# data


def dataset_root(cfg: DataConfig) -> Path:
    return Path(os.path.expanduser(cfg.root))


def ensure_synthetic(cfg: DataConfig, *, log=print) -> Path:
    """Generate the synthetic dataset if its folder is absent (kind 'synthetic' only)."""
    root = dataset_root(cfg)
    if cfg.kind != "synthetic" or (root / "training").is_dir():
        return root
    from apro3d.datasets3d.synthetic import generate_dataset

    syn = cfg.synthetic or SyntheticDataConfig()
    log(f"generating the synthetic dataset ({syn.frames} frames, {syn.val_frames} for val, seed {syn.seed}) "
        f"in {root} ...")
    if root.is_dir() and any(root.iterdir()):  # a folder of the user's: write into it as asked
        generate_dataset(root, syn.frames, seed=syn.seed, val_frames=syn.val_frames)
        return root
    # Generated beside the target and renamed into place when complete, so that a reader (another run
    # started on the same folder, or this one after a kill) never takes half a dataset for a whole one.
    root.parent.mkdir(parents=True, exist_ok=True)
    partial = Path(tempfile.mkdtemp(prefix=f".{root.name}.partial-", dir=root.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(partial, 0o777 & ~umask)  # mkdtemp's 0700 would otherwise become the dataset's mode
    try:
        generate_dataset(partial, syn.frames, seed=syn.seed, val_frames=syn.val_frames)
        if root.is_dir() and not any(root.iterdir()):
            root.rmdir()
        try:
            os.rename(partial, root)
        except OSError:
            if not (root / "training").is_dir():
                raise
            log(f"{root} was completed by another process meanwhile; using it")
    finally:
        if partial.exists():
            shutil.rmtree(partial, ignore_errors=True)
    return root


class NuScenesFrames:
    """nuScenes frames as the detector trains on them: the configured classes with 0-based labels,
    boxes cut to the head's ``box_columns`` (7 for the official code-size-7 model: velocity is then
    not regressed), points and boxes cropped to the point-cloud range."""

    def __init__(self, dataset, classes: Sequence[str], box_columns: int,
                 point_cloud_range: Sequence[float] | None) -> None:
        self.dataset, self.classes, self.box_columns = dataset, tuple(classes), int(box_columns)
        self.range = None if point_cloud_range is None else tuple(point_cloud_range)
        self.frame_ids = [dataset.sample_tokens[int(i)] for i in dataset.indices]

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int):
        from apro3d.datasets3d.cropping import crop_to_range
        from apro3d.datasets3d.frame import Frame

        frame = self.dataset[index]
        frame = frame.select_boxes(np.isin(frame.names, self.classes))
        label = np.array([self.classes.index(n) for n in frame.names], dtype=np.int64)
        frame = Frame(frame.frame_id, frame.points, np.ascontiguousarray(frame.boxes[:, :self.box_columns]),
                      frame.names, frame.difficulty, frame.calib, frame.image_shape,
                      {**frame.annotations, "label": label}, frame.meta)
        return frame if self.range is None else crop_to_range(frame, self.range)


def open_split(cfg: DataConfig, split: str, point_cloud_range: Sequence[float] | None, *,
               box_columns: int = 7, training: bool = False):
    """Frames of one split: a ``KittiDataset`` for KITTI-format folders (the synthetic world is one),
    ``NuScenesFrames`` for nuScenes."""
    from apro3d.datasets3d.kitti.dataset import KittiDataset

    root = dataset_root(cfg)
    if not root.is_dir():
        raise ValueError(f"data.root: dataset folder {root} does not exist")
    if cfg.kind == "nuscenes":
        from apro3d.datasets3d.nuscenes.dataset import NuScenesDataset

        ns = cfg.nuscenes
        ds = NuScenesDataset(root, version=ns.version, split=split, sweeps=ns.sweeps, cbgs=training and ns.cbgs)
        return NuScenesFrames(ds, cfg.classes, box_columns, point_cloud_range)
    shapes: Any = cfg.image_shapes
    if shapes is None and (root / "image_shapes.json").is_file():
        shapes = root / "image_shapes.json"
    return KittiDataset(root, split=split, classes=cfg.classes, fov_only=cfg.fov_only,
                        image_shapes=shapes, point_cloud_range=point_cloud_range)


class TrainingFrames:
    """The trainer's dataset: frames of the train split, augmented with the per-sample generator."""

    def __init__(self, cfg: AppConfig) -> None:
        from apro3d.datasets3d.augment import (
            Compose,
            GTSampler,
            RandomFlipX,
            RandomRotation,
            RandomScaling,
            ShufflePoints,
            build_gt_database,
        )

        data = cfg.data
        self.range = tuple(cfg.model.rpn.point_cloud_range)
        # no range crop before augmentation: rotation and scaling move points in and out of it
        self.source = open_split(data, data.train_split, None, box_columns=cfg.model.rpn.box_size,
                                 training=True)
        steps = []
        aug = data.augment
        if aug.gt_sampling:
            database = build_gt_database(self.source, classes=list(aug.gt_sampling))
            steps.append(GTSampler(database, list(aug.gt_sampling), dict(aug.gt_sampling),
                                   min_points=aug.gt_min_points, limit_whole_scene=aug.gt_limit_whole_scene,
                                   drop_difficulties=aug.gt_drop_difficulties))
        if aug.flip_x:
            steps.append(RandomFlipX())
        if aug.rotation is not None:
            steps.append(RandomRotation(aug.rotation))
        if aug.scaling is not None:
            steps.append(RandomScaling(aug.scaling))
        self.augmentation = Compose(steps) if steps else None
        self.shuffle = ShufflePoints() if aug.shuffle_points else None

    def __len__(self) -> int:
        return len(self.source)

    def get(self, index: int, rng: np.random.Generator):
        return prepare_training_frame(self.source[index], self.augmentation, self.range, self.shuffle, rng)


def prepare_training_frame(frame, augmentation, point_cloud_range, shuffle, rng: np.random.Generator):
    """OpenPCDet's training order: augment, crop to the range, shuffle the points (the voxel cap
    then keeps a uniform sample of the voxels, pasted objects included)."""
    from apro3d.datasets3d.cropping import crop_to_range

    if augmentation is not None:
        frame = augmentation(frame, rng)
    frame = crop_to_range(frame, point_cloud_range)
    return frame if shuffle is None else shuffle(frame, rng)
