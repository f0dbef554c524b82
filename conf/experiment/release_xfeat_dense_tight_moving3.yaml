# @package _global_
# release_xfeat_dense_tight.yaml with the moving keypoints weighing 3x, not 10x, in the
# unmatchable terms: the tight recipe refuses moving objects with room to spare (M_mov and
# K_mov under a tenth of LighterGlue's at 0.3) while it keeps fewer matches on the objects that
# stand still, whose near matches fix a temporal pair's translation.
#   python train.py experiment=release_xfeat_dense_tight_moving3      (resume: ckpt_path=last)
defaults:
  - release_xfeat_dense_tight

tags: [release, xfeat, lg, cross-once, dense-self, street, mixed, photos-2048, tight-labels, moving-3x]

model:
  matcher_conf:
    moving_loss_weight: 3.0

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/dense_tight_moving3
