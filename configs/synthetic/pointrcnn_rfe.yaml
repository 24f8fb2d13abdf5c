# PointRCNN's RPN + ROI Feature Encoder on the synthetic world, CPU-sized like synthetic/pointrcnn.yaml (RPN)
# and synthetic/apro3d.yaml (RFE: 2 repetitions): one source, point_features (128 channels) with 64 points per
# ROI instead of 256, 32 sampled ROIs per frame. The auxiliary point head is off (PointRCNN's own point head
# supervises these features).
data:
  kind: synthetic
  root: data/synthetic
  classes: [Car, Pedestrian, Cyclist]
  train_split: train
  val_split: val
  fov_only: true
  image_shapes: null
  augment:
    gt_sampling: {}
    gt_min_points: 5
    shuffle_points: true
    flip_x: true
    rotation: [-0.78539816, 0.78539816]
    scaling: [0.95, 1.05]
  synthetic: {frames: 120, val_frames: 24, seed: 0}
model:
  architecture: pointrcnn_rfe
  rpn:
    class_names: [Car, Pedestrian, Cyclist]
    point_cloud_range: [0.0, -25.6, -3.0, 51.2, 25.6, 1.0]
    num_point_features: 4
    sampling: {num_points_train: 4096, num_points_test: 4096, near_depth: 40.0, eval_seed: 0}
    backbone:
      npoints: [1024, 256, 64, 16]
      radii:
      - [0.1, 0.5]
      - [0.5, 1.0]
      - [1.0, 2.0]
      - [2.0, 4.0]
      nsamples:
      - [16, 32]
      - [16, 32]
      - [16, 32]
      - [16, 32]
      mlps:
      - - [16, 16, 32]
        - [32, 32, 64]
      - - [64, 64, 128]
        - [64, 96, 128]
      - - [128, 196, 256]
        - [128, 196, 256]
      - - [256, 256, 512]
        - [256, 384, 512]
      fp_mlps:
      - [128, 128]
      - [256, 256]
      - [512, 512]
      - [512, 512]
      use_xyz: true
    head:
      mean_sizes:
      - [3.9, 1.6, 1.56]
      - [0.8, 0.6, 1.73]
      - [1.76, 0.6, 1.73]
      cls_fc: [256, 256]
      reg_fc: [256, 256]
      gt_extra_width: [0.2, 0.2, 0.2]
      focal_alpha: 0.25
      focal_gamma: 2.0
      smooth_l1_beta: 0.1111111111111111
      code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      cls_weight: 1.0
      box_weight: 1.0
    proposals:
      train: {pre_max_size: 4096, post_max_size: 128, iou_threshold: 0.8}
      test: {pre_max_size: 4096, post_max_size: 50, iou_threshold: 0.85}
    post_processing:
      score_threshold: 0.1
      nms: {pre_max_size: 4096, post_max_size: 500, iou_threshold: 0.1}
  refiner:
    num_classes: 3
    sources:
    - {name: point_features, channels: 128, num_points: 64}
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
    targets: {rois_per_frame: 32, fg_ratio: 0.5, fg_iou: 0.55, bg_iou: 0.25, bg_iou_lo: 0.1, hard_bg_ratio: 0.8,
      cls_fg_iou: 0.75, cls_bg_iou: 0.25, reg_fg_iou: 0.55, add_gt_to_candidates: true, cls_score_type: roi_iou}
    loss:
      cls_weight: 1.0
      reg_weight: 1.0
      corner_weight: 1.0
      code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      smooth_l1_beta: 0.1111111111111111
      corner_loss: true
    auxiliary: null
  refined_post_processing: {score_threshold: 0.1, nms_iou: 0.1, max_before_nms: 4096, max_detections: 500}
train: {epochs: 4, batch_size: 2, seed: 0, max_minutes: null, max_steps: null, log_every: 1, tensorboard: false,
  progress: true}
optim:
  lr: 0.003
  weight_decay: 0.01
  momentums: [0.95, 0.85]
  pct_start: 0.4
  div_factor: 10.0
  final_div_factor: 10000.0
  grad_norm_clip: 10.0
