# @package _global_
# Candidate recipe of `dynamicglue-xfeat` v2 (docs/profile.md, "XFeat"): the authors'
# LighterGlue (6 layers, 96-d) with DynamicGlue's cross graph built once and dense self
# attention, early exit at LightGlue's 0.95, distilled from the authors' LighterGlue itself
# (model.teacher, frozen) with the keypoints that a street batch labels moving sent to the
# teacher's dustbin (teacher_refuses_moving): the teacher keeps the static matches, the labels
# and the refused teacher teach the moving objects. After every 2 street batches (512 XFeat
# keypoints), one batch of photographs at 2048 keypoints (12 view groups x 45 pairs); the
# learning rate decays to zero by a cosine.
#   python train.py experiment=distill_xfeat_street_mixed      (resume: ckpt_path=last)
defaults:
  - release_xfeat_street_mixed
  - /features@data.secondary.features: xfeat  # its own copy of the extractor config

tags: [distill, xfeat, lg, cross-once, dense-self, street, mixed, photos-2048, cosine]

data:
  secondary_every: 2
  secondary:
    num_train_pairs: 540
    features:
      max_keypoints: 2048

model:
  teacher: lighterglue-xfeat       # the authors' LighterGlue, as shipped in the zoo
  teacher_refuses_moving: true
  distill_weight: 1.0
  label_weight: 1.0
  matcher_conf:
    self_graph: dense
    cross_graph: once
    depth_confidence: 0.95
    width_confidence: 0.95
  optimizer:
    lr: 1.0e-4
  scheduler:
    _target_: torch.optim.lr_scheduler.CosineAnnealingLR
    _partial_: true
    T_max: ${trainer.max_steps}
  scheduler_interval: step

trainer:
  max_steps: 450
  val_check_interval: 150

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/distill
