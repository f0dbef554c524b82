# @package _global_
# Candidate recipe of `dynamicglue-xfeat` v2: the recipe of `dynamicglue-lg-disk` v2
# (release_lg_dense_street_mixed.yaml: the authors' weights, LightGlue's dense self attention,
# the street scenes with every truly moving keypoint non-matchable, real photographs under
# random homographies between the street batches, no teacher) on XFeat keypoints from the
# authors' LighterGlue (6 layers, 96-d), trained as it runs: the cross graph built once from the
# input descriptors and LightGlue's early exit (0.95) and pruning (0.95). The photographs at
# 2048 XFeat keypoints (12 view groups x 45 pairs), one batch after every 3 street batches,
# since the photograph gates count the correct matches at 2048 keypoints.
#   python train.py experiment=release_xfeat_dense_street_mixed      (resume: ckpt_path=last)
defaults:
  - release_xfeat_street_mixed
  - /features@data.secondary.features: xfeat  # its own copy of the extractor config

tags: [release, xfeat, lg, cross-once, dense-self, street, mixed, photos-2048]

data:
  secondary_every: 3
  secondary:
    num_train_pairs: 540
    features:
      max_keypoints: 2048

model:
  matcher_conf:
    self_graph: dense
    cross_graph: once
    depth_confidence: 0.95
    width_confidence: 0.95

trainer:
  max_steps: 700                   # two epochs; validation and a checkpoint every 175 steps
  val_check_interval: 175

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/street_mixed_dense_self
