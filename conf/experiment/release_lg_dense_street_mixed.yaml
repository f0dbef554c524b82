# @package _global_
# Fine-tuning recipe of `dynamicglue-lg-disk` v2 (docs/models/dynamicglue-lg-disk.md): the
# recipe of release_lg_street_mixed.yaml (the authors' LightGlue-DISK weights; street scenes with
# every truly moving keypoint non-matchable, one batch of homography photographs after every 4
# street batches) with LightGlue's dense self attention and DynamicGlue's sparse cross graph:
# after fine-tuning, the self graph that keeps the most on the validation splits.
#   python train.py experiment=release_lg_dense_street_mixed      (resume: ckpt_path=last)
defaults:
  - release_lg_street_mixed

tags: [release, disk, lg, dense-self, street, mixed]

model:
  matcher_conf:
    self_graph: dense              # the sparse graph stays on the cross edges (k_cross)

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/lg_street_mixed_dense_self
