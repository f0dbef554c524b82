# @package _global_
# A variant of release_xfeat_dense_cosine.yaml (dense self attention, labels only, the cross
# graph built once, 5e-5 decayed to zero by a cosine) in which every other batch is a
# photograph batch (2048 XFeat keypoints), not every fourth: half the steps on real
# photographs, for LighterGlue's precision on them, half on the street scenes.
#   python train.py experiment=release_xfeat_dense_photos_half      (resume: ckpt_path=last)
defaults:
  - release_xfeat_dense_cosine

tags: [release, xfeat, lg, cross-once, dense-self, street, mixed, photos-2048, cosine, photos-half]

data:
  secondary_every: 1

trainer:
  max_steps: 560                   # one epoch of 280 street + 280 photograph batches;
  val_check_interval: 140          # validation and a checkpoint every 140 steps

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/dense_photos_half
