# @package _global_
# Third stage of the XFeat candidate (init_from = the best checkpoint of
# distill_xfeat_street_mixed): stage 1 with the moving keypoints' weight in the unmatchable NLL
# terms cut from 10 to 2. Stage 1 refuses the moving objects twice (the labels at 10x and the
# refused teacher) and learns to refuse the static cars and people of the same look as well:
# on the street test split it keeps 58% of LighterGlue's matches on static objects in the
# temporal pairs (85% of the background's), which costs the pose AUC (docs/profile.md). Half
# of stage 1's learning rate, decayed to zero by a cosine.
#   python train.py experiment=distill_xfeat_static_objects init_from=<stage 1 best>
defaults:
  - distill_xfeat_street_mixed

tags: [distill, xfeat, lg, cross-once, dense-self, street, mixed, photos-2048, cosine, static-objects]

model:
  matcher_conf:
    moving_loss_weight: 2.0
  optimizer:
    lr: 5.0e-5

trainer:
  max_steps: 240
  val_check_interval: 120

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/distill_static_objects
