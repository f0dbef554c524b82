# @package _global_
# Distillation of `dynamicglue-lg-disk` (the warm-started LightGlue, the teacher) into the fast
# 128-d `dynamicglue-disk` (the student, from its shipped weights): the data of the lg recipe
# (release_lg_street_mixed.yaml: street scenes with every truly moving keypoint non-matchable,
# and one batch of homography photographs after every 4 street batches), the student's own loss
# against the labels plus the soft NLL against the teacher's assignment on the same keypoints
# (dg_plugin.losses.distillation_loss). model.label_weight=0 learns from the teacher alone.
#   python train.py experiment=distill_disk_street_mixed      (resume: ckpt_path=last)
defaults:
  - release_lg_street_mixed
  - override /model: dynamicglue_disk

tags: [distill, disk, street, mixed]

model:
  teacher: dynamicglue-lg-disk     # zoo name or exported folder; frozen, eval mode
  distill_weight: 1.0
  label_weight: 1.0
  matcher_conf:
    filter_threshold: 0.1          # training validates at 0.1, as the other recipes
  optimizer:
    lr: 1.0e-4

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/distill_street_mixed
