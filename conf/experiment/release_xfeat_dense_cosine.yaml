# @package _global_
# A variant of release_xfeat_dense_street_mixed.yaml (dense self attention, labels only, the
# cross graph built once, early exit and pruning at 0.95) with half the learning rate, 5e-5,
# decayed to zero by a cosine over the 700 steps: it moves the authors' LighterGlue less far
# from where it starts, for its precision on the photographs.
#   python train.py experiment=release_xfeat_dense_cosine      (resume: ckpt_path=last)
defaults:
  - release_xfeat_dense_street_mixed

tags: [release, xfeat, lg, cross-once, dense-self, street, mixed, photos-2048, cosine]

model:
  optimizer:
    lr: 5.0e-5
  scheduler:
    _target_: torch.optim.lr_scheduler.CosineAnnealingLR
    _partial_: true
    T_max: ${trainer.max_steps}
  scheduler_interval: step

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/dense_cosine
