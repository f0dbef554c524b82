# @package _global_
# Fine-tuning recipe of `dynamicglue-xfeat` (docs/models/dynamicglue-xfeat.md): the same code
# and recipe as `dynamicglue-lg-disk` (release_lg_street_mixed.yaml), from the authors'
# LighterGlue weights for XFeat (model=dynamicglue_lg, weights=xfeat: 6 layers, 96-d, 1 head)
# on XFeat keypoints: the rendered street scenes with every truly moving keypoint labelled
# non-matchable (train_moving=gt) and, after every 4 street batches, one batch of real
# photographs under random homographies. XFeat's keypoints cost about a twentieth of DISK's,
# so the stage sees two epochs in the time of one of the DISK recipe.
#   python train.py experiment=release_xfeat_street_mixed      (resume: ckpt_path=last)
defaults:
  - override /data: mixed
  - override /features: xfeat
  - override /model: dynamicglue_lg

task_name: release
tags: [release, xfeat, lg, street, mixed]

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
    num_train_pairs: 270           # 6 view groups x 45 pairs, as the DISK recipe
    train_views: 10
    num_val_pairs: 20
    batch_size: 4

model:
  matcher_conf:
    weights: xfeat                 # the authors' LighterGlue (verlab/accelerated_features)
    depth_confidence: -1           # LighterGlue's own inference settings (its authors': no early exit)
    width_confidence: 0.95
    moving_loss_weight: 10.0       # as the DISK recipes
  optimizer:
    lr: 1.0e-4

trainer:
  max_epochs: -1
  max_steps: 700                   # two epochs of 280 street + 70 photograph batches;
                                   # validation and a checkpoint every 175 steps
  max_time: "00:02:30:00"          # the recipe's CPU budget; resumable (ckpt_path=last)
  val_check_interval: 175
  check_val_every_n_epoch: null

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/street_mixed
