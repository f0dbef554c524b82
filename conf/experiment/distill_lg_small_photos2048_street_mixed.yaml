# @package _global_
# A fourth stage of the small DynamicGlue-LG on DISK, after the three of train_release.py
# --recipe lg-small-dense (init_from = the best checkpoint of
# distill_lg_small_dense2048_street_mixed), not part of that recipe (docs/profile.md: at step
# 210 it traded precision for correct matches, 4 of 8 gates against stage 3's 5): twice the
# photographs at 2048 DISK keypoints of stage 3 (one batch after every street batch) from twice
# the view groups (12 x 45 pairs), with the learning rate decayed to zero over the stage by a
# cosine, still distilled from `dynamicglue-lg-disk` on the same keypoints.
#   python train.py experiment=distill_lg_small_photos2048_street_mixed init_from=<stage 3 best>
defaults:
  - distill_lg_small_dense2048_street_mixed

tags: [distill, disk, lg, small, cross-once, dense-self, street, mixed, photos-2048, cosine]

data:
  secondary_every: 1
  secondary:
    num_train_pairs: 540

model:
  optimizer:
    lr: 1.0e-4
  scheduler:
    _target_: torch.optim.lr_scheduler.CosineAnnealingLR
    _partial_: true
    T_max: ${trainer.max_steps}
  scheduler_interval: step

trainer:
  max_steps: 420
  val_check_interval: 210

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/lg_small_photos2048_distill
