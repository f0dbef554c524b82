# @package _global_
# Stage 1b of the release recipe of `dynamicglue-disk` (docs/models/dynamicglue-disk.md; tools/release/train_release.py):
# from stage 1's best weights (init_from), more homography training with 16 more real
# photographs, from Debian's wallpaper packages (python tools/release/fetch_photos.py, a setup step
# that apt-get downloads mate-backgrounds and plasma-workspace-wallpapers), added to the train
# split only: val and test stay scikit-image's, as in stage 1. 28 train photographs, one view
# group of 10 views each: 280 DISK extractions give 1260 pairs.
#   python train.py experiment=release_disk_wallpapers init_from=logs/release/disk/1_homography/checkpoints/<best>.ckpt
defaults:
  - override /data: homography
  - override /features: disk
  - override /model: dynamicglue_cpu

task_name: release
tags: [release, disk, homography, wallpapers]

data:
  train_roots: ["${paths.cache_dir}/photos/wallpapers"]
  num_train_pairs: 1260            # 28 view groups x 45 pairs
  train_views: 10
  num_val_pairs: 20

model:
  optimizer:
    lr: 5.0e-4                     # half of stage 1's: it continues from stage 1's weights

trainer:
  max_epochs: -1
  max_steps: 1500                  # ~9.5 epochs of 158 steps
  check_val_every_n_epoch: 2

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/1b_wallpapers
