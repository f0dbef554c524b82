# @package _global_
# Stage 1 of the release recipe of `dynamicglue-disk` (docs/models/dynamicglue-disk.md; tools/release/train_release.py
# chains both stages): DynamicGlue at its CPU size (128-d, 5 layer pairs) learns matching on
# DISK keypoints of real photographs under random homographies (SuperGlue / LightGlue-style
# pre-training). The scikit-image photographs of the train split (12 after the test and val
# photographs are held out), 10 views of 2 crops each: 240 DISK extractions give 1080 pairs.
# Edge features are computed as on street pairs: a homography's correct matches satisfy every
# F = [e']x H, so the weighted 8-point F still separates them from wrong ones; t1 - t0 is 0.
#   python train.py experiment=release_disk_homography
defaults:
  - override /data: homography
  - override /features: disk
  - override /model: dynamicglue_cpu

task_name: release
tags: [release, disk, homography]

data:
  num_train_pairs: 1080            # 24 view groups x 45 pairs
  train_views: 10
  num_val_pairs: 20

trainer:
  max_epochs: -1
  max_steps: 2000                  # ~15 epochs of 135 steps
  check_val_every_n_epoch: 2

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/1_homography  # fixed: stage 2 and `ckpt_path=last` find it
