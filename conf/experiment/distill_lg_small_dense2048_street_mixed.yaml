# @package _global_
# Third stage of the small DynamicGlue-LG on DISK (tools/release/train_release.py --recipe
# lg-small-dense, init_from = the best checkpoint of distill_lg_small_dense_street_mixed): the
# homography photographs at 2048 DISK keypoints per image (the street scenes stay at 512), one
# photograph batch after every 2 street batches, so that the model sees both densities; still
# distilled from `dynamicglue-lg-disk` on the same keypoints.
#   python train.py experiment=distill_lg_small_dense2048_street_mixed init_from=<stage 2 best>
defaults:
  - distill_lg_small_dense_street_mixed
  - /features@data.secondary.features: disk  # its own copy of the extractor config

tags: [distill, disk, lg, small, cross-once, dense-self, street, mixed, photos-2048]

data:
  secondary_every: 2
  secondary:
    features:
      max_keypoints: 2048

trainer:
  max_steps: 300

hydra:
  run:
    dir: ${paths.log_dir}/release/disk/lg_small_dense2048_distill
