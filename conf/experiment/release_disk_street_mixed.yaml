# @package _global_
# Stage 2 of the release recipe with the homography photographs kept in view (data=mixed,
# datamodules/mixed.py): the street batches of `release_disk_street` (same sequences, labels,
# loss and learning rate), and after every 4 of them one batch of stage 1b's homography pairs.
# 700 street steps + 175 photograph steps.
#   python train.py experiment=release_disk_street_mixed init_from=logs/release/disk/1b_wallpapers/checkpoints/<best>.ckpt
defaults:
  - override /data: mixed
  - override /features: disk
  - override /model: dynamicglue_cpu

task_name: release
tags: [release, disk, street, mixed]

data:
  secondary_every: 4
  primary:                         # = release_disk_street's data
    num_train_sequences: 20
    num_val_sequences: 4
    moving:
      epipolar_px: 5.0
      mask_px: 2.0
    train_moving: gt
  secondary:                       # = release_disk_wallpapers' training pairs
    train_roots: ["${paths.cache_dir}/photos/wallpapers"]
    num_train_pairs: 1260
    train_views: 10
    num_val_pairs: 20

model:
  matcher_conf:
    moving_loss_weight: 10.0
  optimizer:
    lr: 5.0e-4

trainer:
  max_epochs: -1
  max_steps: 875                   # 5 epochs of 140 street + 35 photograph batches
  check_val_every_n_epoch: 1

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/2_street_mixed
