"""Ready configurations: KITTI (3 classes), nuScenes (10 classes, residual backbone), and the synthetic world.

Values are OpenPCDet's / APRO3D-Net's (``second.yaml``, ``swh_kitti.yaml``, nuScenes SECOND configs);
anchor rotations are ``[0, 1.57]`` exactly as there (not pi/2), since released checkpoints regress
headings relative to those anchors.
"""

from __future__ import annotations

from .anchor_generator import AnchorClassConfig
from .anchor_head import AnchorHeadConfig
from .post_processing import PostProcessConfig
from .proposal_layer import NMSConfig
from .second import SECONDConfig
from .voxelizer import VoxelizerConfig

__all__ = ["KITTI_CLASSES", "NUSCENES_CLASSES", "KITTI", "NUSCENES", "SYNTHETIC", "PRESETS"]

_ROT = (0.0, 1.57)

#: KITTI's three classes; anchor bottoms for a LiDAR 1.73 m above the road
KITTI_CLASSES = (
    AnchorClassConfig("Car", ((3.9, 1.6, 1.56),), _ROT, -1.78, 0.6, 0.45),
    AnchorClassConfig("Pedestrian", ((0.8, 0.6, 1.73),), _ROT, -0.6, 0.5, 0.35),
    AnchorClassConfig("Cyclist", ((1.76, 0.6, 1.73),), _ROT, -0.6, 0.5, 0.35),
)

NUSCENES_CLASSES = (
    AnchorClassConfig("car", ((4.63, 1.97, 1.74),), _ROT, -0.95, 0.6, 0.45),
    AnchorClassConfig("truck", ((6.93, 2.51, 2.84),), _ROT, -0.6, 0.55, 0.4),
    AnchorClassConfig("construction_vehicle", ((6.37, 2.85, 3.19),), _ROT, -0.225, 0.5, 0.35),
    AnchorClassConfig("bus", ((10.5, 2.94, 3.47),), _ROT, -0.085, 0.55, 0.4),
    AnchorClassConfig("trailer", ((12.29, 2.90, 3.87),), _ROT, 0.115, 0.5, 0.35),
    AnchorClassConfig("barrier", ((0.50, 2.53, 0.98),), _ROT, -1.33, 0.55, 0.4),
    AnchorClassConfig("motorcycle", ((2.11, 0.77, 1.47),), _ROT, -1.085, 0.5, 0.3),
    AnchorClassConfig("bicycle", ((1.70, 0.60, 1.28),), _ROT, -1.18, 0.5, 0.35),
    AnchorClassConfig("pedestrian", ((0.73, 0.67, 1.77),), _ROT, -0.935, 0.6, 0.4),
    AnchorClassConfig("traffic_cone", ((0.41, 0.41, 1.07),), _ROT, -1.285, 0.6, 0.4),
)

KITTI = SECONDConfig(
    voxelizer=VoxelizerConfig(point_cloud_range=(0.0, -40.0, -3.0, 70.4, 40.0, 1.0),
                              voxel_size=(0.05, 0.05, 0.1), max_points_per_voxel=5,
                              max_voxels_train=16000, max_voxels_test=40000),
    head=AnchorHeadConfig(classes=KITTI_CLASSES),
    num_point_features=4,
)

#: nuScenes: x, y, z, intensity, time lag of the sweep; 10 points per voxel and 60000 voxels as in OpenPCDet
NUSCENES = SECONDConfig(
    voxelizer=VoxelizerConfig(point_cloud_range=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0),
                              voxel_size=(0.1, 0.1, 0.2), max_points_per_voxel=10,
                              max_voxels_train=60000, max_voxels_test=60000),
    head=AnchorHeadConfig(classes=NUSCENES_CLASSES),
    num_point_features=5,
    backbone_3d="VoxelResBackBone8x",
    post_processing=PostProcessConfig(score_threshold=0.1, nms=NMSConfig(1000, 83, 0.2)),
)

#: the synthetic KITTI-like world: a 51.2 x 51.2 m range at 0.1 m (grid 512 x 512 x 40) so CPU training is practical
SYNTHETIC = SECONDConfig(
    voxelizer=VoxelizerConfig(point_cloud_range=(0.0, -25.6, -3.0, 51.2, 25.6, 1.0),
                              voxel_size=(0.1, 0.1, 0.1), max_points_per_voxel=5,
                              max_voxels_train=16000, max_voxels_test=40000),
    head=AnchorHeadConfig(classes=KITTI_CLASSES),
    num_point_features=4,
)

#: name -> preset (for the app's config loader and the CLI)
PRESETS = {"kitti": KITTI, "nuscenes": NUSCENES, "synthetic": SYNTHETIC}
