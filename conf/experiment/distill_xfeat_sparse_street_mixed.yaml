# @package _global_
# The XFeat candidate of distill_xfeat_street_mixed with DynamicGlue's sparse self graph (20
# nearest + 128 anchors, as `dynamicglue-xfeat` v1) in place of dense self attention, for
# speed at 2048 keypoints: distilled from the authors' LighterGlue with the moving keypoints
# refused, 300 steps under the cosine decay.
#   python train.py experiment=distill_xfeat_sparse_street_mixed      (resume: ckpt_path=last)
defaults:
  - distill_xfeat_street_mixed

tags: [distill, xfeat, lg, cross-once, sparse-self, street, mixed, photos-2048, cosine]

model:
  matcher_conf:
    self_graph: knn_anchors

trainer:
  max_steps: 300
  val_check_interval: 150

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/distill_sparse
