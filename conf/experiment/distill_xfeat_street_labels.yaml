# @package _global_
# Second stage of the XFeat candidate (init_from = the best checkpoint of
# distill_xfeat_street_mixed): the teacher (the authors' LighterGlue) now teaches the
# photographs only (distill_moving_batches: false), and the street scenes learn from their
# labels alone, as `dynamicglue-xfeat` v1 did, so that the moving objects are refused as the
# labels say; the 2048-keypoint photographs keep their share (one batch after 2 street
# batches) and the learning rate is half of stage 1's, decayed to zero by a cosine.
#   python train.py experiment=distill_xfeat_street_labels init_from=<stage 1 best>
defaults:
  - distill_xfeat_street_mixed

tags: [distill, xfeat, lg, cross-once, dense-self, street, mixed, photos-2048, cosine, street-labels]

model:
  distill_moving_batches: false
  optimizer:
    lr: 5.0e-5

trainer:
  max_steps: 300
  val_check_interval: 150

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/distill_street_labels
