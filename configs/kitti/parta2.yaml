# Part-A² (anchor-based) on KITTI (3 classes): OpenPCDet's PartA2.yaml — sparse U-Net RPN with intra-object
# part supervision + its RoI-aware FC head (12^3 grid, 57.3 M parameters); recipe 80 epochs, Adam one-cycle lr 0.01,
# batch 4 per GPU (here batch_size is the total: 4 for one GPU, e.g. 32 with torchrun --nproc_per_node 8).
# Point the data root at an official KITTI folder (training/, testing/, ImageSets/).
data:
  kind: kitti
  root: data/kitti
  classes: [Car, Pedestrian, Cyclist]
  train_split: train
  val_split: val
  fov_only: true
  image_shapes: null
  augment:
    gt_sampling:  # kitti_dataset.yaml SAMPLE_GROUPS, topped up (LIMIT_WHOLE_SCENE: True)
      Car: 20
      Pedestrian: 15
      Cyclist: 15
    gt_min_points: 5
    gt_limit_whole_scene: true
    gt_drop_difficulties: [-1]
    shuffle_points: true
    flip_x: true
    rotation: [-0.78539816, 0.78539816]
    scaling: [0.95, 1.05]
model:
  architecture: parta2
  rpn:
    voxelizer:
      point_cloud_range: [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
      voxel_size: [0.05, 0.05, 0.1]
      max_points_per_voxel: 5
      max_voxels_train: 16000
      max_voxels_test: 40000
    head:
      classes:
      - name: Car
        sizes: [[3.9, 1.6, 1.56]]
        rotations: [0.0, 1.57]
        bottom_height: -1.78
        matched_threshold: 0.6
        unmatched_threshold: 0.45
      - name: Pedestrian
        sizes: [[0.8, 0.6, 1.73]]
        rotations: [0.0, 1.57]
        bottom_height: -1.78
        matched_threshold: 0.5
        unmatched_threshold: 0.35
      - name: Cyclist
        sizes: [[1.76, 0.6, 1.73]]
        rotations: [0.0, 1.57]
        bottom_height: -1.78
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
      code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      cls_weight: 1.0
      loc_weight: 2.0
      dir_weight: 0.2
    num_point_features: 4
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
        pre_max_size: 4096
        post_max_size: 500
        iou_threshold: 0.1
    point_head:
      gt_extra_width: [0.2, 0.2, 0.2]
      focal_alpha: 0.25
      focal_gamma: 2.0
      cls_weight: 1.0
      part_weight: 1.0
  refiner:
    num_classes: 3
    rpn_features: up_x1
    rpn_channels: 16
    part_features: point_parts
    pool_size: 12
    num_features: 128
    max_points_per_voxel: 128
    seg_score_threshold: 0.3
    shared_fc: [256, 256, 256]
    cls_fc: [256, 256]
    reg_fc: [256, 256]
    dropout: 0.3
    targets:
      rois_per_frame: 128
      fg_ratio: 0.5
      fg_iou: 0.65
      bg_iou: 0.65
      bg_iou_lo: 0.1
      hard_bg_ratio: 0.8
      cls_fg_iou: 0.75
      cls_bg_iou: 0.25
      reg_fg_iou: 0.65
      add_gt_to_candidates: false
      cls_score_type: roi_iou
    loss:
      cls_weight: 1.0
      reg_weight: 1.0
      corner_weight: 1.0
      code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      smooth_l1_beta: 0.1111111111111111
      corner_loss: true
    detach_pooled_features: false
  refined_post_processing:
    score_threshold: 0.1
    nms_iou: 0.1
    max_before_nms: 4096
    max_detections: 500
train:
  epochs: 80
  batch_size: 4
  seed: 0
  max_minutes: null
  max_steps: null
  log_every: 10
  tensorboard: false
  progress: true
optim:
  lr: 0.01
  weight_decay: 0.01
  momentums: [0.95, 0.85]
  pct_start: 0.4
  div_factor: 10.0
  final_div_factor: 10000.0
  grad_norm_clip: 10.0
