# @package _global_
# Candidate recipe of `dynamicglue-xfeat` v2 that keeps the authors' LighterGlue transformer as
# it is: release_xfeat_dense_street_mixed.yaml (dense self attention, the cross graph once,
# labels only, photographs at 2048 keypoints after every 3 street batches) with the input
# projection, the positional encoding and every layer's self and cross block frozen. Only the
# assignment heads (similarity projection, matchability), the confidence classifiers of the
# early exit and the epipolar / time edge projections learn, at a higher rate, since they are
# a twentieth of the weights.
#   python train.py experiment=release_xfeat_dense_heads      (resume: ckpt_path=last)
defaults:
  - release_xfeat_dense_street_mixed

tags: [release, xfeat, lg, cross-once, dense-self, street, mixed, photos-2048, frozen-layers]

model:
  freeze: ["input_projection.*", "positional_encoding.*", "layers.*"]
  optimizer:
    lr: 5.0e-4

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/dense_heads
