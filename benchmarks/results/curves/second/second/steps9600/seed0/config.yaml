data:
  kind: synthetic
  root: data/synthetic_val120
  classes:
  - Car
  - Pedestrian
  - Cyclist
  train_split: train
  val_split: val
  fov_only: true
  image_shapes: null
  augment:
    gt_sampling: {}
    gt_min_points: 5
    gt_limit_whole_scene: true
    gt_drop_difficulties:
    - -1
    shuffle_points: true
    flip_x: true
    rotation:
    - -0.78539816
    - 0.78539816
    scaling:
    - 0.95
    - 1.05
  synthetic:
    frames: 216
    val_frames: 120
    seed: 0
  nuscenes: null
model:
  architecture: second
  rpn:
    voxelizer:
      point_cloud_range:
      - 0.0
      - -25.6
      - -3.0
      - 51.2
      - 25.6
      - 1.0
      voxel_size:
      - 0.16
      - 0.16
      - 0.1
      max_points_per_voxel: 5
      max_voxels_train: 16000
      max_voxels_test: 40000
    head:
      classes:
      - name: Car
        sizes:
        - - 3.9
          - 1.6
          - 1.56
        rotations:
        - 0.0
        - 1.57
        bottom_height: -1.78
        matched_threshold: 0.6
        unmatched_threshold: 0.45
      - name: Pedestrian
        sizes:
        - - 0.8
          - 0.6
          - 1.73
        rotations:
        - 0.0
        - 1.57
        bottom_height: -0.6
        matched_threshold: 0.5
        unmatched_threshold: 0.35
      - name: Cyclist
        sizes:
        - - 1.76
          - 0.6
          - 1.73
        rotations:
        - 0.0
        - 1.57
        bottom_height: -0.6
        matched_threshold: 0.5
        unmatched_threshold: 0.35
      feature_map_stride: 8
      box_size: 7
      dir_offset: 0.7853981633974483
      dir_limit_offset: 0.0
      num_dir_bins: 2
      focal_alpha: 0.25
      focal_gamma: 2.0
      smooth_l1_beta: 0.1111111111111111
      code_weights:
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      cls_weight: 1.0
      loc_weight: 2.0
      dir_weight: 0.2
    num_point_features: 4
    backbone_3d: VoxelBackBone8x
    bev:
      layer_nums:
      - 3
      - 3
      layer_strides:
      - 1
      - 2
      num_filters:
      - 64
      - 128
      upsample_strides:
      - 1
      - 2
      num_upsample_filters:
      - 128
      - 128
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
        pre_max_size: 4096
        post_max_size: 500
        iou_threshold: 0.01
  refiner: null
  refined_post_processing:
    score_threshold: 0.1
    nms_iou: 0.1
    max_before_nms: 4096
    max_detections: 500
train:
  epochs: 200
  batch_size: 2
  seed: 0
  max_minutes: null
  max_steps: 9600
  log_every: 1
  tensorboard: false
  progress: false
  keep_checkpoints: 5
optim:
  lr: 0.003
  weight_decay: 0.01
  momentums:
  - 0.95
  - 0.85
  pct_start: 0.4
  div_factor: 10.0
  final_div_factor: 10000.0
  grad_norm_clip: 10.0
