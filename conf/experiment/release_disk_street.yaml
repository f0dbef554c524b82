# @package _global_
# Stage 2 of the release recipe of `dynamicglue-disk` (docs/models/dynamicglue-disk.md; tools/release/train_release.py):
# from the homography stages' best weights, DynamicGlue learns the street scenes' epipolar and
# time edge features and to refuse keypoints on moving objects (labels of datamodules/street.py).
#   python train.py experiment=release_disk_street init_from=logs/release/disk/1b_wallpapers/checkpoints/<best>.ckpt
defaults:
  - override /data: street
  - override /features: disk
  - override /model: dynamicglue_cpu

task_name: release
tags: [release, disk, street]

data:
  num_train_sequences: 20          # all of data=street's training sequences (1120 pairs)
  num_val_sequences: 4             # 224 pairs: 56 left the best step to noise (AUC@20 swung 0.875-0.928)
  moving:
    epipolar_px: 5.0               # the epipolar test of instances the Chamfer test leaves undecided
                                   # (dg_plugin.labels.moving): 2.4x the moving keypoints labelled
                                   # non-matchable in the training split, flag precision 0.98 (docs/street.md)
    mask_px: 2.0                   # the mask test of instances still undecided: +572 moving keypoints
                                   # labelled on 5 training sequences at precision 0.985 (docs/street.md)
  train_moving: gt                 # rendered data: refuse every truly moving keypoint (renderer truth), not
                                   # only the 63% the tests above flag; val K_mov 31.9% -> 26.6% (v4, docs/models/dynamicglue-disk.md).
                                   # The tests still make the labels of data without truth (tum4seasons, waymo)

model:
  matcher_conf:
    moving_loss_weight: 10.0       # moving keypoints weigh 10x in the unmatchable NLL terms; val
                                   # K_mov stayed near 40% with 1.0 (250 steps) and 10.0 alike (docs/models/dynamicglue-disk.md)
  optimizer:
    lr: 5.0e-4                     # half of stage 1's

trainer:
  max_epochs: -1
  max_steps: 700                   # 5 epochs of 140 steps: the first run went to 1400 and no validation
                                   # after step 559 (the best) beat it; 700 steps reproduce that checkpoint
                                   # bit for bit (docs/models/dynamicglue-disk.md)
  check_val_every_n_epoch: 1

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/2_street
