# PointRCNN's RPN + APRO3D-Net's ROI Feature Encoder on KITTI (the paper's RPN-swap ablation): the RFE pools
# one source, the PointNet++ backbone's final per-point features (point_features, 128 channels, 256 points per
# ROI); the RFE itself as configs/kitti/apro3d.yaml. Its auxiliary point head is off: PointRCNN's own point head
# already supervises foreground segmentation on exactly these features (the auxiliary head was designed to add
# that supervision to SECOND's sparse maps). Recipe as pointrcnn.yaml.
# Everything but the refiner is pointrcnn.yaml's (its RPN section included): the refiner section
# replaces that recipe's head whole (_delete_: true).
_base_: pointrcnn.yaml
model:
  architecture: pointrcnn_rfe
  refiner:
    _delete_: true
    num_classes: 3
    sources:
    - {name: point_features, channels: 128, num_points: 256}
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
    targets: {rois_per_frame: 128, fg_ratio: 0.5, fg_iou: 0.55, bg_iou: 0.55, bg_iou_lo: 0.1, hard_bg_ratio: 0.8,
      cls_fg_iou: 0.75, cls_bg_iou: 0.25, reg_fg_iou: 0.55, add_gt_to_candidates: false, cls_score_type: roi_iou}
    loss:
      cls_weight: 1.0
      reg_weight: 1.0
      corner_weight: 1.0
      code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      smooth_l1_beta: 0.1111111111111111
      corner_loss: true
    auxiliary: null
