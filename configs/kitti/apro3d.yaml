# APRO3D-Net on KITTI: the paper's recipe (swh_kitti.yaml) — SECOND RPN + ROI Feature Encoder,
# 100 epochs, batch 24 in total (e.g. torchrun --nproc_per_node 8 with 3 frames per GPU), one-cycle lr 0.01.
_base_: second.yaml
data:
  augment:
    gt_sampling:  # swh_kitti.yaml SAMPLE_GROUPS, on top of the scene (LIMIT_WHOLE_SCENE: False)
      Car: 15
      Pedestrian: 10
      Cyclist: 10
    gt_limit_whole_scene: false
model:
  architecture: apro3d
  refiner:
    num_classes: 3
    sources:
    - name: x_conv4
      channels: 64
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
    repetitions: 3
    depth: 4
    max_drop_path: 0.3
    shared_fc: [256, 256]
    cls_fc: [256, 256]
    reg_fc: [256, 256]
    dropout: 0.3
    targets:
      rois_per_frame: 128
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
      sources: [[x_conv3, 64], [x_conv4, 64]]
      unified_dim: 64
      hidden: 128
      gt_extra_width: [0.2, 0.2, 0.2]
      mean_sizes: [[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]]
      cls_weight: 1.0
      part_weight: 1.0
      center_weight: 1.0
      focal_alpha: 0.25
      focal_gamma: 2.0
      smooth_l1_beta: 0.1111111111111111

train:
  epochs: 100
  batch_size: 24
optim:
  lr: 0.01
