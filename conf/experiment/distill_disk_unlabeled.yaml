# @package _global_
# Distillation of `dynamicglue-lg-disk` into `dynamicglue-disk` on the labelled street scenes
# plus photograph pairs *without labels*: the recipe of distill_disk_street_mixed.yaml, with
# the homography pairs drawn from scikit-image's 12 training photographs and Debian's 16
# wallpaper photographs (tools/release/fetch_photos.py, a setup step) and marked unlabelled
# (data.secondary_labels=false): on them the student learns from the teacher's assignment
# alone; on the street pairs from the labels and the teacher. One photograph batch after every
# 2 street batches (twice the share of the labelled recipe: the photographs are what the
# teacher knows better). Validation and test: the street splits, as in the other recipes.
#   python tools/release/fetch_photos.py --sets wallpapers
#   python train.py experiment=distill_disk_unlabeled      (resume: ckpt_path=last)
defaults:
  - distill_disk_street_mixed

tags: [distill, disk, street, mixed, unlabeled]

data:
  secondary_every: 2
  secondary_labels: false
  secondary:
    train_roots: ["${paths.cache_dir}/photos/wallpapers"]
    num_train_pairs: 1260          # 28 view groups x 45 pairs (280 DISK extractions)
    train_views: 10

trainer:
  max_steps: 420                   # one epoch of 280 street + 140 photograph batches
  val_check_interval: 210

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/distill_unlabeled
