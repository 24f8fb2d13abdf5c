"""Each shipped KITTI / nuScenes config against a table transcribed from the official YAML files.

Every row names our config key, the official value, the file it was read from and the key there.
Files (read from the repositories, not guessed):

* APRO3D-Net (quan-dao/APRO3D-Net): ``tools/cfgs/kitti_models/swh_kitti.yaml``,
  ``tools/cfgs/nuscenes_models/swh_nuscenes.yaml``, ``tools/cfgs/dataset_configs/nuscenes_dataset.yaml``,
  ``pcdet/models/roi_heads/second_roi_head.py`` (the drop-path schedule);
* OpenPCDet (open-mmlab/OpenPCDet): ``tools/cfgs/dataset_configs/kitti_dataset.yaml`` (the base of
  swh_kitti.yaml, second.yaml, PartA2.yaml and pointrcnn.yaml), ``tools/cfgs/kitti_models/second.yaml``,
  ``PartA2.yaml``, ``pointrcnn.yaml``, and ``ProposalTargetLayer.subsample_rois`` (the ROI sampler
  that APRO3D-Net's head inherits: foreground at IoU >= min(REG_FG_THRESH, CLS_FG_THRESH), hard
  background in [CLS_BG_THRESH_LO, REG_FG_THRESH), proposals only as candidates).

Values where a shipped config differs from its official file are not rows here: each is in the
deviation table of the README with its reason.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from apro3d.app.experiment import load_config

ROOT = Path(__file__).resolve().parents[1]

KITTI_DS = "OpenPCDet kitti_dataset.yaml"
SWH_KITTI = "APRO3D-Net swh_kitti.yaml"
SECOND = "OpenPCDet second.yaml"
PARTA2 = "OpenPCDet PartA2.yaml"
POINTRCNN = "OpenPCDet pointrcnn.yaml"
SWH_NUS = "APRO3D-Net swh_nuscenes.yaml"
NUS_DS = "APRO3D-Net nuscenes_dataset.yaml"
SAMPLER = "OpenPCDet ProposalTargetLayer.subsample_rois"
ROI_HEAD_PY = "APRO3D-Net second_roi_head.py"


def row(key, value, source, official_key):
    return (key, value, source, official_key)


def kitti_voxels():
    return [
        row("model.rpn.voxelizer.point_cloud_range", [0, -40, -3, 70.4, 40, 1], KITTI_DS, "POINT_CLOUD_RANGE"),
        row("model.rpn.voxelizer.voxel_size", [0.05, 0.05, 0.1], KITTI_DS, "transform_points_to_voxels.VOXEL_SIZE"),
        row("model.rpn.voxelizer.max_points_per_voxel", 5, KITTI_DS, "MAX_POINTS_PER_VOXEL"),
        row("model.rpn.voxelizer.max_voxels_train", 16000, KITTI_DS, "MAX_NUMBER_OF_VOXELS.train"),
        row("model.rpn.voxelizer.max_voxels_test", 40000, KITTI_DS, "MAX_NUMBER_OF_VOXELS.test"),
    ]


def kitti_data(source_aug):
    """The KITTI data rows; ``source_aug`` is the file whose DATA_AUGMENTOR applies."""
    top_up = source_aug == KITTI_DS
    counts = {"Car": 20, "Pedestrian": 15, "Cyclist": 15} if top_up else {"Car": 15, "Pedestrian": 10, "Cyclist": 10}
    return [
        row("data.fov_only", True, KITTI_DS, "FOV_POINTS_ONLY"),
        row("data.train_split", "train", KITTI_DS, "DATA_SPLIT.train"),
        row("data.val_split", "val", KITTI_DS, "DATA_SPLIT.test"),
        row("data.augment.gt_sampling", counts, source_aug, "gt_sampling.SAMPLE_GROUPS"),
        row("data.augment.gt_limit_whole_scene", top_up, source_aug, "gt_sampling.LIMIT_WHOLE_SCENE"),
        row("data.augment.gt_min_points", 5, source_aug, "PREPARE.filter_by_min_points (5 for each class)"),
        row("data.augment.gt_drop_difficulties", [-1], source_aug, "PREPARE.filter_by_difficulty"),
        row("data.augment.flip_x", True, source_aug, "random_world_flip.ALONG_AXIS_LIST ['x']"),
        row("data.augment.rotation", [-0.78539816, 0.78539816], source_aug, "random_world_rotation.WORLD_ROT_ANGLE"),
        row("data.augment.scaling", [0.95, 1.05], source_aug, "random_world_scaling.WORLD_SCALE_RANGE"),
        row("data.augment.shuffle_points", True, KITTI_DS, "shuffle_points.SHUFFLE_ENABLED.train"),
    ]


def anchors(source, bottoms):
    sizes = [[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]]
    thresholds = [(0.6, 0.45), (0.5, 0.35), (0.5, 0.35)]
    rows = []
    for i, name in enumerate(("Car", "Pedestrian", "Cyclist")):
        k, a = f"model.rpn.head.classes[{i}]", f"ANCHOR_GENERATOR_CONFIG[{name}]"
        rows += [
            row(f"{k}.name", name, source, f"{a}.class_name"),
            row(f"{k}.sizes", [sizes[i]], source, f"{a}.anchor_sizes"),
            row(f"{k}.rotations", [0, 1.57], source, f"{a}.anchor_rotations"),
            row(f"{k}.bottom_height", bottoms[i], source, f"{a}.anchor_bottom_heights"),
            row(f"{k}.matched_threshold", thresholds[i][0], source, f"{a}.matched_threshold"),
            row(f"{k}.unmatched_threshold", thresholds[i][1], source, f"{a}.unmatched_threshold"),
        ]
    return rows + anchor_head(source)


def anchor_head(source):
    return [
        row("model.rpn.head.feature_map_stride", 8, source, "ANCHOR_GENERATOR_CONFIG[*].feature_map_stride"),
        row("model.rpn.head.dir_offset", 0.78539, source, "DENSE_HEAD.DIR_OFFSET"),
        row("model.rpn.head.dir_limit_offset", 0.0, source, "DENSE_HEAD.DIR_LIMIT_OFFSET"),
        row("model.rpn.head.num_dir_bins", 2, source, "DENSE_HEAD.NUM_DIR_BINS"),
        row("model.rpn.head.cls_weight", 1.0, source, "DENSE_HEAD.LOSS_WEIGHTS.cls_weight"),
        row("model.rpn.head.loc_weight", 2.0, source, "DENSE_HEAD.LOSS_WEIGHTS.loc_weight"),
        row("model.rpn.head.dir_weight", 0.2, source, "DENSE_HEAD.LOSS_WEIGHTS.dir_weight"),
        row("model.rpn.head.code_weights", [1.0] * 7, source, "DENSE_HEAD.LOSS_WEIGHTS.code_weights"),
        row("model.rpn.bev.layer_nums", [5, 5], source, "BACKBONE_2D.LAYER_NUMS"),
        row("model.rpn.bev.layer_strides", [1, 2], source, "BACKBONE_2D.LAYER_STRIDES"),
        row("model.rpn.bev.num_filters", [128, 256], source, "BACKBONE_2D.NUM_FILTERS"),
        row("model.rpn.bev.upsample_strides", [1, 2], source, "BACKBONE_2D.UPSAMPLE_STRIDES"),
        row("model.rpn.bev.num_upsample_filters", [256, 256], source, "BACKBONE_2D.NUM_UPSAMPLE_FILTERS"),
    ]


def proposals(source, test=(1024, 100, 0.7)):
    return [
        row("model.rpn.proposals.train.pre_max_size", 9000, source, "ROI_HEAD.NMS_CONFIG.TRAIN.NMS_PRE_MAXSIZE"),
        row("model.rpn.proposals.train.post_max_size", 512, source, "ROI_HEAD.NMS_CONFIG.TRAIN.NMS_POST_MAXSIZE"),
        row("model.rpn.proposals.train.iou_threshold", 0.8, source, "ROI_HEAD.NMS_CONFIG.TRAIN.NMS_THRESH"),
        row("model.rpn.proposals.test.pre_max_size", test[0], source, "ROI_HEAD.NMS_CONFIG.TEST.NMS_PRE_MAXSIZE"),
        row("model.rpn.proposals.test.post_max_size", test[1], source, "ROI_HEAD.NMS_CONFIG.TEST.NMS_POST_MAXSIZE"),
        row("model.rpn.proposals.test.iou_threshold", test[2], source, "ROI_HEAD.NMS_CONFIG.TEST.NMS_THRESH"),
    ]


def rpn_detections(source, nms):
    """One-stage detections (SECOND alone, and each two-stage model's first stage)."""
    return [
        row("model.rpn.post_processing.score_threshold", 0.1, source, "POST_PROCESSING.SCORE_THRESH"),
        row("model.rpn.post_processing.nms.iou_threshold", nms, source, "POST_PROCESSING.NMS_CONFIG.NMS_THRESH"),
        row("model.rpn.post_processing.nms.pre_max_size", 4096, source, "POST_PROCESSING.NMS_CONFIG.NMS_PRE_MAXSIZE"),
        row("model.rpn.post_processing.nms.post_max_size", 500, source,
            "POST_PROCESSING.NMS_CONFIG.NMS_POST_MAXSIZE"),
    ]


def final_detections(source, nms):
    return [
        row("model.refined_post_processing.score_threshold", 0.1, source, "POST_PROCESSING.SCORE_THRESH"),
        row("model.refined_post_processing.nms_iou", nms, source, "POST_PROCESSING.NMS_CONFIG.NMS_THRESH"),
        row("model.refined_post_processing.max_before_nms", 4096, source,
            "POST_PROCESSING.NMS_CONFIG.NMS_PRE_MAXSIZE"),
        row("model.refined_post_processing.max_detections", 500, source,
            "POST_PROCESSING.NMS_CONFIG.NMS_POST_MAXSIZE"),
    ]


def targets(source, rois, cls_fg, cls_bg, reg_fg, score_type):
    t = "model.refiner.targets"
    return [
        row(f"{t}.rois_per_frame", rois, source, "TARGET_CONFIG.ROI_PER_IMAGE"),
        row(f"{t}.fg_ratio", 0.5, source, "TARGET_CONFIG.FG_RATIO"),
        row(f"{t}.fg_iou", min(reg_fg, cls_fg), SAMPLER, "min(REG_FG_THRESH, CLS_FG_THRESH)"),
        row(f"{t}.bg_iou", reg_fg, SAMPLER, "hard background < REG_FG_THRESH"),
        row(f"{t}.bg_iou_lo", 0.1, source, "TARGET_CONFIG.CLS_BG_THRESH_LO"),
        row(f"{t}.hard_bg_ratio", 0.8, source, "TARGET_CONFIG.HARD_BG_RATIO"),
        row(f"{t}.cls_fg_iou", cls_fg, source, "TARGET_CONFIG.CLS_FG_THRESH"),
        row(f"{t}.cls_bg_iou", cls_bg, source, "TARGET_CONFIG.CLS_BG_THRESH"),
        row(f"{t}.reg_fg_iou", reg_fg, source, "TARGET_CONFIG.REG_FG_THRESH"),
        row(f"{t}.cls_score_type", score_type, source, "TARGET_CONFIG.CLS_SCORE_TYPE"),
        row(f"{t}.add_gt_to_candidates", False, SAMPLER, "sample_rois_for_rcnn samples the proposals only"),
    ]


def refiner_loss(source):
    return [
        row("model.refiner.loss.cls_weight", 1.0, source, "ROI_HEAD.LOSS_WEIGHTS.rcnn_cls_weight"),
        row("model.refiner.loss.reg_weight", 1.0, source, "ROI_HEAD.LOSS_WEIGHTS.rcnn_reg_weight"),
        row("model.refiner.loss.corner_weight", 1.0, source, "ROI_HEAD.LOSS_WEIGHTS.rcnn_corner_weight"),
        row("model.refiner.loss.code_weights", [1.0] * 7, source, "ROI_HEAD.LOSS_WEIGHTS.code_weights"),
        row("model.refiner.loss.corner_loss", True, source, "ROI_HEAD.LOSS_CONFIG.CORNER_LOSS_REGULARIZATION"),
    ]


def rfe(source, repetitions):
    r = "model.refiner"
    return [
        row(f"{r}.pool_extra_width", [0.5, 0.5, 0.5], source, "ROI_POINT_POOL.POOL_EXTRA_WIDTH"),
        row(f"{r}.attention_dim", 128, source, "ATTENTION.DIM"),
        row(f"{r}.position_encoding", "center_and_vertices", source,
            "ATTENTION.POSITION_ENCODING_MODE center_and_corners_diff"),
        row(f"{r}.scheme", "sequential", source, "ATTENTION.SEQUENTIAL"),
        row(f"{r}.repetitions", repetitions, source, "ATTENTION.N_REPETITION"),
        row(f"{r}.max_drop_path", 0.3, ROI_HEAD_PY, "torch.linspace(0, 0.3, ...) drop-path probabilities"),
        row(f"{r}.shared_fc", [256, 256], source, "ROI_HEAD.SHARED_FC"),
        row(f"{r}.cls_fc", [256, 256], source, "ROI_HEAD.CLS_FC"),
        row(f"{r}.reg_fc", [256, 256], source, "ROI_HEAD.REG_FC"),
        row(f"{r}.dropout", 0.3, source, "ROI_HEAD.DP_RATIO"),
    ] + refiner_loss(source)


def second_sources(source, conv4_channels):
    r = "model.refiner.sources"
    return [
        row(f"{r}[0].name", "x_conv4", source, "ROI_POINT_POOL.POOL_SRC[0]"),
        row(f"{r}[0].channels", conv4_channels, source, "ROI_POINT_POOL.POOL_SRC_DIM[0]"),
        row(f"{r}[0].num_points", 64, source, "ROI_POINT_POOL.N_POINTS_PER_SRC[0]"),
        row(f"{r}[1].name", "x_conv3", source, "ROI_POINT_POOL.POOL_SRC[1]"),
        row(f"{r}[1].channels", 64, source, "ROI_POINT_POOL.POOL_SRC_DIM[1]"),
        row(f"{r}[1].num_points", 128, source, "ROI_POINT_POOL.N_POINTS_PER_SRC[1]"),
        row(f"{r}[2].name", "x_conv1", source, "ROI_POINT_POOL.POOL_SRC[2]"),
        row(f"{r}[2].channels", 16, source, "ROI_POINT_POOL.POOL_SRC_DIM[2]"),
        row(f"{r}[2].num_points", 256, source, "ROI_POINT_POOL.N_POINTS_PER_SRC[2]"),
    ]


def auxiliary(source, conv4_channels, hidden):
    a = "model.refiner.auxiliary"
    return [
        row(f"{a}.sources", [["x_conv3", 64], ["x_conv4", conv4_channels]], source,
            "POINT_HEAD.POINT_SRC / POINT_SRC_DIM"),
        row(f"{a}.unified_dim", 64, source, "POINT_HEAD.POINT_SRC_UNIFIED_DIM"),
        row(f"{a}.hidden", hidden, source, "POINT_HEAD.CLS_FC / PART_FC / REG_FC"),
        row(f"{a}.gt_extra_width", [0.2, 0.2, 0.2], source, "POINT_HEAD.TARGET_CONFIG.GT_EXTRA_WIDTH"),
        row(f"{a}.cls_weight", 1.0, source, "POINT_HEAD.LOSS_WEIGHTS.point_cls_weight"),
        row(f"{a}.part_weight", 1.0, source, "POINT_HEAD.LOSS_WEIGHTS.point_part_weight"),
        row(f"{a}.center_weight", 1.0, source, "POINT_HEAD.LOSS_WEIGHTS.point_box_weight"),
    ]


def optimiser(source, lr, epochs=None):
    rows = [
        row("optim.lr", lr, source, "OPTIMIZATION.LR"),
        row("optim.weight_decay", 0.01, source, "OPTIMIZATION.WEIGHT_DECAY"),
        row("optim.momentums", [0.95, 0.85], source, "OPTIMIZATION.MOMS"),
        row("optim.pct_start", 0.4, source, "OPTIMIZATION.PCT_START"),
        row("optim.div_factor", 10, source, "OPTIMIZATION.DIV_FACTOR"),
        row("optim.grad_norm_clip", 10, source, "OPTIMIZATION.GRAD_NORM_CLIP"),
    ]
    if epochs is not None:
        rows.append(row("train.epochs", epochs, source, "OPTIMIZATION.NUM_EPOCHS"))
    return rows


def parta2_rpn():
    return (kitti_voxels() + kitti_data(KITTI_DS) + anchors(PARTA2, [-1.78, -1.78, -1.78]) + proposals(PARTA2)
            + rpn_detections(PARTA2, 0.1) + final_detections(PARTA2, 0.1) + optimiser(PARTA2, 0.01) + [
                row("model.rpn.point_head.gt_extra_width", [0.2, 0.2, 0.2], PARTA2,
                    "POINT_HEAD.TARGET_CONFIG.GT_EXTRA_WIDTH"),
                row("model.rpn.point_head.cls_weight", 1.0, PARTA2, "POINT_HEAD.LOSS_WEIGHTS.point_cls_weight"),
                row("model.rpn.point_head.part_weight", 1.0, PARTA2, "POINT_HEAD.LOSS_WEIGHTS.point_part_weight"),
            ])


def pointrcnn_rpn():
    p = "model.rpn"
    return (kitti_data(KITTI_DS) + proposals(POINTRCNN, test=(9000, 100, 0.85)) + rpn_detections(POINTRCNN, 0.1)
            + final_detections(POINTRCNN, 0.1) + optimiser(POINTRCNN, 0.01, epochs=80) + [
                row(f"{p}.point_cloud_range", [0, -40, -3, 70.4, 40, 1], KITTI_DS, "POINT_CLOUD_RANGE"),
                row(f"{p}.sampling.num_points_train", 16384, POINTRCNN, "sample_points.NUM_POINTS.train"),
                row(f"{p}.sampling.num_points_test", 16384, POINTRCNN, "sample_points.NUM_POINTS.test"),
                row(f"{p}.backbone.npoints", [4096, 1024, 256, 64], POINTRCNN, "BACKBONE_3D.SA_CONFIG.NPOINTS"),
                row(f"{p}.backbone.radii", [[0.1, 0.5], [0.5, 1.0], [1.0, 2.0], [2.0, 4.0]], POINTRCNN,
                    "BACKBONE_3D.SA_CONFIG.RADIUS"),
                row(f"{p}.backbone.nsamples", [[16, 32]] * 4, POINTRCNN, "BACKBONE_3D.SA_CONFIG.NSAMPLE"),
                row(f"{p}.backbone.fp_mlps", [[128, 128], [256, 256], [512, 512], [512, 512]], POINTRCNN,
                    "BACKBONE_3D.FP_MLPS"),
                row(f"{p}.head.cls_fc", [256, 256], POINTRCNN, "POINT_HEAD.CLS_FC"),
                row(f"{p}.head.reg_fc", [256, 256], POINTRCNN, "POINT_HEAD.REG_FC"),
                row(f"{p}.head.gt_extra_width", [0.2, 0.2, 0.2], POINTRCNN, "POINT_HEAD.TARGET_CONFIG.GT_EXTRA_WIDTH"),
                row(f"{p}.head.mean_sizes", [[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]], POINTRCNN,
                    "POINT_HEAD.BOX_CODER_CONFIG.mean_size"),
                row(f"{p}.head.code_weights", [1.0] * 8, POINTRCNN, "POINT_HEAD.LOSS_WEIGHTS.code_weights"),
            ])


RECIPES = {
    "kitti/second.yaml": lambda: (
        kitti_voxels() + kitti_data(KITTI_DS) + anchors(SECOND, [-1.78, -0.6, -0.6]) + rpn_detections(SECOND, 0.01)
        + optimiser(SECOND, 0.003)),
    "kitti/apro3d.yaml": lambda: (
        kitti_voxels() + kitti_data(SWH_KITTI) + anchors(SWH_KITTI, [-1.78, -0.6, -0.6]) + proposals(SWH_KITTI)
        + final_detections(SWH_KITTI, 0.1) + targets(SWH_KITTI, 128, 0.75, 0.25, 0.55, "roi_iou")
        + rfe(SWH_KITTI, 3) + second_sources(SWH_KITTI, 64) + auxiliary(SWH_KITTI, 64, 128)
        + optimiser(SWH_KITTI, 0.01, epochs=100)),
    "kitti/parta2.yaml": lambda: (
        parta2_rpn() + targets(PARTA2, 128, 0.75, 0.25, 0.65, "roi_iou") + refiner_loss(PARTA2) + [
            row("model.refiner.pool_size", 12, PARTA2, "ROI_AWARE_POOL.POOL_SIZE"),
            row("model.refiner.num_features", 128, PARTA2, "ROI_AWARE_POOL.NUM_FEATURES"),
            row("model.refiner.max_points_per_voxel", 128, PARTA2, "ROI_AWARE_POOL.MAX_POINTS_PER_VOXEL"),
            row("model.refiner.seg_score_threshold", 0.3, PARTA2, "ROI_HEAD.SEG_MASK_SCORE_THRESH"),
            row("model.refiner.shared_fc", [256, 256, 256], PARTA2, "ROI_HEAD.SHARED_FC"),
            row("model.refiner.cls_fc", [256, 256], PARTA2, "ROI_HEAD.CLS_FC"),
            row("model.refiner.reg_fc", [256, 256], PARTA2, "ROI_HEAD.REG_FC"),
            row("model.refiner.dropout", 0.3, PARTA2, "ROI_HEAD.DP_RATIO"),
        ]),
    # the paper's RPN swap has no official config: the RPN's recipe, the RFE as swh_kitti.yaml
    "kitti/parta2_rfe.yaml": lambda: (
        parta2_rpn() + targets(SWH_KITTI, 128, 0.75, 0.25, 0.55, "roi_iou") + rfe(SWH_KITTI, 3)),
    "kitti/pointrcnn.yaml": lambda: (
        pointrcnn_rpn() + targets(POINTRCNN, 128, 0.6, 0.45, 0.55, "cls") + refiner_loss(POINTRCNN) + [
            row("model.refiner.num_points", 512, POINTRCNN, "ROI_POINT_POOL.NUM_SAMPLED_POINTS"),
            row("model.refiner.pool_extra_width", [0.0, 0.0, 0.0], POINTRCNN, "ROI_POINT_POOL.POOL_EXTRA_WIDTH"),
            row("model.refiner.depth_normalizer", 70.0, POINTRCNN, "ROI_POINT_POOL.DEPTH_NORMALIZER"),
            row("model.refiner.xyz_up_layer", [128, 128], POINTRCNN, "ROI_HEAD.XYZ_UP_LAYER"),
            row("model.refiner.sa_npoints", [128, 32, None], POINTRCNN, "ROI_HEAD.SA_CONFIG.NPOINTS (-1: all)"),
            row("model.refiner.sa_mlps", [[128, 128, 128], [128, 128, 256], [256, 256, 512]], POINTRCNN,
                "ROI_HEAD.SA_CONFIG.MLPS"),
            row("model.refiner.cls_fc", [256, 256], POINTRCNN, "ROI_HEAD.CLS_FC"),
            row("model.refiner.reg_fc", [256, 256], POINTRCNN, "ROI_HEAD.REG_FC"),
            row("model.refiner.dropout", 0.0, POINTRCNN, "ROI_HEAD.DP_RATIO"),
        ]),
    "kitti/pointrcnn_rfe.yaml": lambda: (
        pointrcnn_rpn() + targets(SWH_KITTI, 128, 0.75, 0.25, 0.55, "roi_iou") + rfe(SWH_KITTI, 3)),
    "nuscenes/apro3d.yaml": lambda: (
        nuscenes_rows() + proposals(SWH_NUS) + final_detections(SWH_NUS, 0.2)
        + targets(SWH_NUS, 300, 0.75, 0.25, 0.55, "roi_iou") + rfe(SWH_NUS, 2) + second_sources(SWH_NUS, 128)
        + auxiliary(SWH_NUS, 128, 32) + optimiser(SWH_NUS, 0.003, epochs=20)),
}

NUS_ANCHORS = [  # swh_nuscenes.yaml ANCHOR_GENERATOR_CONFIG: name, size, bottom height, matched, unmatched
    ("car", [4.63, 1.97, 1.74], -0.95, 0.6, 0.45),
    ("truck", [6.93, 2.51, 2.84], -0.6, 0.55, 0.4),
    ("construction_vehicle", [6.37, 2.85, 3.19], -0.225, 0.5, 0.35),
    ("bus", [10.5, 2.94, 3.47], -0.085, 0.55, 0.4),
    ("trailer", [12.29, 2.90, 3.87], 0.115, 0.5, 0.35),
    ("barrier", [0.50, 2.53, 0.98], -1.33, 0.55, 0.4),
    ("motorcycle", [2.11, 0.77, 1.47], -1.085, 0.5, 0.3),
    ("bicycle", [1.70, 0.60, 1.28], -1.18, 0.5, 0.35),
    ("pedestrian", [0.73, 0.67, 1.77], -0.935, 0.6, 0.4),
    ("traffic_cone", [0.41, 0.41, 1.07], -1.285, 0.6, 0.4),
]


def nuscenes_rows():
    rows = [
        row("data.classes", [a[0] for a in NUS_ANCHORS], SWH_NUS, "CLASS_NAMES"),
        row("data.nuscenes.version", "v1.0-trainval", NUS_DS, "VERSION"),
        row("data.nuscenes.sweeps", 10, NUS_DS, "MAX_SWEEPS"),
        row("data.nuscenes.cbgs", True, NUS_DS, "BALANCED_RESAMPLING"),
        row("data.augment.rotation", [-0.3925, 0.3925], NUS_DS, "random_world_rotation.WORLD_ROT_ANGLE"),
        row("data.augment.scaling", [0.95, 1.05], NUS_DS, "random_world_scaling.WORLD_SCALE_RANGE"),
        row("data.augment.shuffle_points", True, NUS_DS, "shuffle_points.SHUFFLE_ENABLED.train"),
        row("model.rpn.num_point_features", 5, NUS_DS, "used_feature_list (x, y, z, intensity, timestamp)"),
        row("model.rpn.backbone_3d", "VoxelResBackBone8x", SWH_NUS, "BACKBONE_3D.NAME"),
        row("model.rpn.voxelizer.point_cloud_range", [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0], NUS_DS,
            "POINT_CLOUD_RANGE"),
        row("model.rpn.voxelizer.voxel_size", [0.1, 0.1, 0.2], NUS_DS, "transform_points_to_voxels.VOXEL_SIZE"),
        row("model.rpn.voxelizer.max_points_per_voxel", 10, NUS_DS, "MAX_POINTS_PER_VOXEL"),
        row("model.rpn.voxelizer.max_voxels_train", 60000, NUS_DS, "MAX_NUMBER_OF_VOXELS.train"),
        row("model.rpn.voxelizer.max_voxels_test", 60000, NUS_DS, "MAX_NUMBER_OF_VOXELS.test"),
        row("model.refiner.num_classes", 10, SWH_NUS, "ROI_HEAD.N_CLASS"),
    ]
    for i, (name, size, bottom, matched, unmatched) in enumerate(NUS_ANCHORS):
        k, a = f"model.rpn.head.classes[{i}]", f"ANCHOR_GENERATOR_CONFIG[{name}]"
        rows += [
            row(f"{k}.name", name, SWH_NUS, f"{a}.class_name"),
            row(f"{k}.sizes", [size], SWH_NUS, f"{a}.anchor_sizes"),
            row(f"{k}.rotations", [0, 1.57], SWH_NUS, f"{a}.anchor_rotations"),
            row(f"{k}.bottom_height", bottom, SWH_NUS, f"{a}.anchor_bottom_heights"),
            row(f"{k}.matched_threshold", matched, SWH_NUS, f"{a}.matched_threshold"),
            row(f"{k}.unmatched_threshold", unmatched, SWH_NUS, f"{a}.unmatched_threshold"),
        ]
    return rows + anchor_head(SWH_NUS)


def resolve(cfg, dotted: str):
    value = cfg
    for part in dotted.split("."):
        m = re.fullmatch(r"(\w+)((?:\[\d+\])*)", part)
        assert m, dotted
        value = value[m.group(1)] if isinstance(value, dict) else getattr(value, m.group(1))
        for index in re.findall(r"\[(\d+)\]", m.group(2)):
            value = value[int(index)]
    return value


def same(ours, official) -> bool:
    if isinstance(official, dict):
        return isinstance(ours, dict) and ours.keys() == official.keys() and \
            all(same(ours[k], official[k]) for k in official)
    if isinstance(official, list):
        return isinstance(ours, (list, tuple)) and len(ours) == len(official) and \
            all(same(a, b) for a, b in zip(ours, official, strict=True))
    if isinstance(official, bool) or official is None or isinstance(official, str):
        return ours == official
    # DIR_OFFSET 0.78539 in the files is pi / 4 rounded; the others are exact
    return isinstance(ours, (int, float)) and not isinstance(ours, bool) and \
        math.isclose(float(ours), float(official), rel_tol=0, abs_tol=1e-5)


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_shipped_config_matches_the_official_recipe(name):
    cfg = load_config(ROOT / "configs" / name)
    wrong = []
    for key, official, source, official_key in RECIPES[name]():
        ours = resolve(cfg, key)
        if isinstance(ours, dict) or hasattr(ours, "items"):
            ours = dict(ours)
        if not same(ours, official):
            wrong.append(f"{key} = {ours!r}, {source} {official_key} = {official!r}")
    assert not wrong, "\n".join(wrong)


def test_every_shipped_kitti_and_nuscenes_config_has_a_recipe_table():
    shipped = {str(p.relative_to(ROOT / "configs")) for d in ("kitti", "nuscenes")
               for p in (ROOT / "configs" / d).glob("*.yaml")}
    assert shipped == set(RECIPES)


def test_the_comparison_catches_a_changed_value():
    cfg = load_config(ROOT / "configs" / "kitti/apro3d.yaml", ["model.refiner.targets.bg_iou=0.25"])
    key, official = "model.refiner.targets.bg_iou", 0.55
    assert not same(resolve(cfg, key), official)
    assert same(resolve(load_config(ROOT / "configs" / "kitti/apro3d.yaml"), key), official)
