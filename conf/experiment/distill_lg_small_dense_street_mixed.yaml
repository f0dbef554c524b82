# @package _global_
# Second stage of the small DynamicGlue-LG on DISK (tools/release/train_release.py --recipe
# lg-small-dense, which passes init_from = the best checkpoint of distill_lg_small_street_mixed):
# LightGlue's dense self attention in place of the sparse self graph (the cross graph stays
# built once), and twice the photographs: one homography batch after every street batch, from
# all 270 pairs of 6 view groups, still distilled from `dynamicglue-lg-disk`.
#   python train.py experiment=distill_lg_small_dense_street_mixed init_from=<stage 1 best>
defaults:
  - distill_lg_small_street_mixed

tags: [distill, disk, lg, small, cross-once, dense-self, street, mixed]

data:
  secondary_every: 1
  secondary:
    num_train_pairs: 270

model:
  matcher_conf:
    self_graph: dense
  optimizer:
    lr: 1.0e-4

trainer:
  max_steps: 350

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/lg_small_dense_distill
