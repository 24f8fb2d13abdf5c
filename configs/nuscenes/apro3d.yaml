# APRO3D-Net on nuScenes (10 classes): the official swh_nuscenes.yaml model — VoxelResBackBone8x
# (F4 128 channels) on 10 accumulated sweeps (x, y, z, intensity, time lag), range [-51.2, -51.2, -5,
# 51.2, 51.2, 3] at [0.1, 0.1, 0.2], 10-class anchors, the RFE with 2 repetitions — 9,210,299 parameters.
# Like the official model it regresses 7-dof boxes (code size 7), so velocities are not predicted.
# Recipe: 20 epochs with class-balanced sampling; batch 32 in total (4 per GPU on 8 GPUs) and lr 0.003
# follow OpenPCDet's nuScenes SECOND configs. Set data.root to a folder with samples/, sweeps/, v1.0-*/.
data:
  kind: nuscenes
  root: data/nuscenes
  classes: [car, truck, construction_vehicle, bus, trailer, barrier, motorcycle, bicycle, pedestrian, traffic_cone]
  train_split: train
  val_split: val
  augment:
    gt_sampling: {}
    gt_min_points: 5
    shuffle_points: true
    flip_x: true
    rotation: [-0.3925, 0.3925]
    scaling: [0.95, 1.05]
  nuscenes:
    version: v1.0-trainval
    sweeps: 10
    cbgs: true
model:
  architecture: apro3d
  rpn:
    voxelizer:
      point_cloud_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
      voxel_size: [0.1, 0.1, 0.2]
      max_points_per_voxel: 10
      max_voxels_train: 60000
      max_voxels_test: 60000
    head:
      classes:
      - name: car
        sizes: [[4.63, 1.97, 1.74]]
        rotations: [0.0, 1.57]
        bottom_height: -0.95
        matched_threshold: 0.6
        unmatched_threshold: 0.45
      - name: truck
        sizes: [[6.93, 2.51, 2.84]]
        rotations: [0.0, 1.57]
        bottom_height: -0.6
        matched_threshold: 0.55
        unmatched_threshold: 0.4
      - name: construction_vehicle
        sizes: [[6.37, 2.85, 3.19]]
        rotations: [0.0, 1.57]
        bottom_height: -0.225
        matched_threshold: 0.5
        unmatched_threshold: 0.35
      - name: bus
        sizes: [[10.5, 2.94, 3.47]]
        rotations: [0.0, 1.57]
        bottom_height: -0.085
        matched_threshold: 0.55
        unmatched_threshold: 0.4
      - name: trailer
        sizes: [[12.29, 2.9, 3.87]]
        rotations: [0.0, 1.57]
        bottom_height: 0.115
        matched_threshold: 0.5
        unmatched_threshold: 0.35
      - name: barrier
        sizes: [[0.5, 2.53, 0.98]]
        rotations: [0.0, 1.57]
        bottom_height: -1.33
        matched_threshold: 0.55
        unmatched_threshold: 0.4
      - name: motorcycle
        sizes: [[2.11, 0.77, 1.47]]
        rotations: [0.0, 1.57]
        bottom_height: -1.085
        matched_threshold: 0.5
        unmatched_threshold: 0.3
      - name: bicycle
        sizes: [[1.7, 0.6, 1.28]]
        rotations: [0.0, 1.57]
        bottom_height: -1.18
        matched_threshold: 0.5
        unmatched_threshold: 0.35
      - name: pedestrian
        sizes: [[0.73, 0.67, 1.77]]
        rotations: [0.0, 1.57]
        bottom_height: -0.935
        matched_threshold: 0.6
        unmatched_threshold: 0.4
      - name: traffic_cone
        sizes: [[0.41, 0.41, 1.07]]
        rotations: [0.0, 1.57]
        bottom_height: -1.285
        matched_threshold: 0.6
        unmatched_threshold: 0.4
      feature_map_stride: 8
      box_size: 7
      dir_offset: 0.7853981633974483
      dir_limit_offset: 0.0
      num_dir_bins: 2
      focal_alpha: 0.25
      focal_gamma: 2.0
      smooth_l1_beta: 0.1111111111111111
      code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      cls_weight: 1.0
      loc_weight: 2.0
      dir_weight: 0.2
    num_point_features: 5
    backbone_3d: VoxelResBackBone8x
    bev:
      layer_nums: [5, 5]
      layer_strides: [1, 2]
      num_filters: [128, 256]
      upsample_strides: [1, 2]
      num_upsample_filters: [256, 256]
    proposals:
      train:
        pre_max_size: 9000
        post_max_size: 512
        iou_threshold: 0.8
      test:
        pre_max_size: 1024
        post_max_size: 100
        iou_threshold: 0.7
    post_processing:
      score_threshold: 0.1
      nms:
        pre_max_size: 1000
        post_max_size: 83
        iou_threshold: 0.2
  refiner:
    num_classes: 10
    sources:
    - name: x_conv4
      channels: 128
      num_points: 64
    - name: x_conv3
      channels: 64
      num_points: 128
    - name: x_conv1
      channels: 16
      num_points: 256
    pool_extra_width: [0.5, 0.5, 0.5]
    detach_pooled_features: true
    attention_dim: 128
    hidden_dim: 256
    attention: vector
    heads: 4
    position_encoding: center_and_vertices
    scheme: sequential
    repetitions: 2
    depth: 4
    max_drop_path: 0.3
    shared_fc: [256, 256]
    cls_fc: [256, 256]
    reg_fc: [256, 256]
    dropout: 0.3
    targets:
      rois_per_frame: 300
      fg_ratio: 0.5
      fg_iou: 0.55
      bg_iou: 0.55
      bg_iou_lo: 0.1
      hard_bg_ratio: 0.8
      cls_fg_iou: 0.75
      cls_bg_iou: 0.25
      reg_fg_iou: 0.55
      add_gt_to_candidates: false
    loss:
      cls_weight: 1.0
      reg_weight: 1.0
      corner_weight: 1.0
      code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      smooth_l1_beta: 0.1111111111111111
      corner_loss: true
    auxiliary:
      sources: [[x_conv3, 64], [x_conv4, 128]]
      unified_dim: 64
      hidden: 32
      gt_extra_width: [0.2, 0.2, 0.2]
      mean_sizes: [[4.63, 1.97, 1.74], [6.93, 2.51, 2.84], [6.37, 2.85, 3.19], [10.5, 2.94, 3.47], [12.29, 2.9,
          3.87], [0.5, 2.53, 0.98], [2.11, 0.77, 1.47], [1.7, 0.6, 1.28], [0.73, 0.67, 1.77], [0.41, 0.41, 1.07]]
      cls_weight: 1.0
      part_weight: 1.0
      center_weight: 1.0
      focal_alpha: 0.25
      focal_gamma: 2.0
      smooth_l1_beta: 0.1111111111111111
  refined_post_processing:  # swh_nuscenes.yaml POST_PROCESSING: the final detections
    score_threshold: 0.1
    nms_iou: 0.2
    max_before_nms: 4096
    max_detections: 500
train:
  epochs: 20
  batch_size: 32
  seed: 0
  max_minutes: null
  max_steps: null
  log_every: 10
  tensorboard: false
  progress: true
optim:
  lr: 0.003
  weight_decay: 0.01
  momentums: [0.95, 0.85]
  pct_start: 0.4
  div_factor: 10.0
  final_div_factor: 10000.0
  grad_norm_clip: 10.0
