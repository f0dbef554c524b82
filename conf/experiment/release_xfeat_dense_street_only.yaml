# @package _global_
# A variant of release_xfeat_dense_street_mixed.yaml (the authors' LighterGlue, dense self
# attention, the cross graph built once, early exit and pruning at 0.95, labels only) without
# the photograph batches: one epoch on their labelled homographies alone costs LighterGlue
# 6 points of precision on held-out photographs (docs/profile.md), so this one learns the
# street scenes only, with the mixed recipe's street settings (20 sequences, the moving
# keypoints from the renderer's truth, weighed 10x).
#   python train.py experiment=release_xfeat_dense_street_only      (resume: ckpt_path=last)
defaults:
  - override /data: street
  - override /features: xfeat
  - override /model: dynamicglue_lg

task_name: release
tags: [release, xfeat, lg, cross-once, dense-self, street]

data:
  num_train_sequences: 20
  num_val_sequences: 4
  moving:
    epipolar_px: 5.0
    mask_px: 2.0
  train_moving: gt
  batch_size: 4

model:
  matcher_conf:
    weights: xfeat                 # the authors' LighterGlue (verlab/accelerated_features)
    self_graph: dense
    cross_graph: once
    depth_confidence: 0.95
    width_confidence: 0.95
    moving_loss_weight: 10.0
  optimizer:
    lr: 1.0e-4

trainer:
  max_epochs: -1
  max_steps: 560                   # two epochs of 280 street batches
  val_check_interval: 140
  check_val_every_n_epoch: null

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/dense_street_only
