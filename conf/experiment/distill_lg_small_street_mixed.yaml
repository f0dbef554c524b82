# @package _global_
# Recipe of the small DynamicGlue-LG on DISK, built for speed: the transformer of the authors'
# LighterGlue (6 layers, 96-d, 1 head; model.matcher_conf.weights=xfeat) with a new input
# projection from DISK's 128-d descriptors (new_input_projection), DynamicGlue's sparse graphs
# (the cross graph built once from the input descriptors, the sparse self graph), distilled
# from `dynamicglue-lg-disk` (the teacher, frozen) on the data of the lg recipe
# (release_lg_street_mixed.yaml: street scenes with every truly moving keypoint non-matchable,
# one batch of homography photographs after every 4 street batches): the student's own loss
# against the labels plus the soft NLL against the teacher's assignment on the same keypoints.
#   python train.py experiment=distill_lg_small_street_mixed      (resume: ckpt_path=last)
defaults:
  - release_lg_street_mixed

tags: [distill, disk, lg, small, cross-once, sparse-self, street, mixed]

model:
  teacher: dynamicglue-lg-disk     # zoo name or exported folder; frozen, eval mode
  distill_weight: 1.0
  label_weight: 1.0
  matcher_conf:
    weights: xfeat                 # LighterGlue's layers, heads and confidence classifiers
    new_input_projection: true     # a new 128 -> 96 input projection, learnt
    self_graph: knn_anchors        # 20 nearest + 128 anchors
    cross_graph: once              # from the input descriptors, restricted after pruning
    depth_confidence: 0.95         # early exit and pruning at LightGlue-DISK's settings
    width_confidence: 0.99
  optimizer:
    lr: 2.0e-4                     # the new input projection starts from random

trainer:
  max_steps: 700

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/lg_small_distill
