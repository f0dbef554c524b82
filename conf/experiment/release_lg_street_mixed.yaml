# @package _global_
# Fine-tuning recipe of `dynamicglue-lg-disk` (docs/models/dynamicglue-lg-disk.md): from the
# authors' LightGlue-DISK weights (model=dynamicglue_lg), the rendered street scenes with every
# truly moving keypoint labelled non-matchable (train_moving=gt), and after every 4 street
# batches one batch of real photographs under random homographies (all pairs of 10 views of a
# crop of one of scikit-image's training photographs), so that the sparse graph keeps the
# static matches.
#   python train.py experiment=release_lg_street_mixed      (resume: ckpt_path=last)
defaults:
  - override /data: mixed
  - override /features: disk
  - override /model: dynamicglue_lg

task_name: release
tags: [release, disk, lg, street, mixed]

data:
  secondary_every: 4
  primary:
    num_train_sequences: 20
    num_val_sequences: 4
    moving:
      epipolar_px: 5.0
      mask_px: 2.0
    train_moving: gt
    batch_size: 4
  secondary:
    num_train_pairs: 270           # 6 view groups x 45 pairs: 60 DISK extractions (two new images
    train_views: 10                # per pair would cost 2 per pair); each pair is seen about twice
    num_val_pairs: 20
    batch_size: 4

model:
  matcher_conf:
    moving_loss_weight: 10.0       # as the DISK release: moving keypoints are a few % of the non-matchable ones
  optimizer:
    lr: 1.0e-4

trainer:
  max_epochs: -1
  max_steps: 350                   # one epoch of 280 street + 70 photograph batches (32 min on 2 CPU
                                   # cores); validation and a checkpoint every 175 steps
  max_time: "00:02:30:00"          # the recipe's CPU budget; resumable (ckpt_path=last)
  val_check_interval: 175
  check_val_every_n_epoch: null

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/lg_street_mixed
