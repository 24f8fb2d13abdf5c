# Part-A²'s U-Net RPN + ROI Feature Encoder on the synthetic world, CPU-sized like synthetic/apro3d.yaml: a quarter
# of the pooled points (up_x4 16, up_x3 32, up_x1 64), 2 repetitions, 64 sampled ROIs per frame. The auxiliary
# point head is off (Part-A²'s own point head supervises the U-Net).
# Everything but the refiner is parta2.yaml's (its RPN section included): the refiner section
# replaces that recipe's head whole (_delete_: true).
_base_: parta2.yaml
model:
  architecture: parta2_rfe
  refiner:
    _delete_: true
    num_classes: 3
    sources:
    - name: up_x4
      channels: 64
      num_points: 16
    - name: up_x3
      channels: 64
      num_points: 32
    - name: up_x1
      channels: 16
      num_points: 64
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
      rois_per_frame: 64
      fg_ratio: 0.5
      fg_iou: 0.55
      bg_iou: 0.25
      bg_iou_lo: 0.1
      hard_bg_ratio: 0.8
      cls_fg_iou: 0.75
      cls_bg_iou: 0.25
      reg_fg_iou: 0.55
      add_gt_to_candidates: true
      cls_score_type: roi_iou
    loss:
      cls_weight: 1.0
      reg_weight: 1.0
      corner_weight: 1.0
      code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      smooth_l1_beta: 0.1111111111111111
      corner_loss: true
    auxiliary: null
