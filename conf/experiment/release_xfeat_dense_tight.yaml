# @package _global_
# Candidate recipe of `dynamicglue-xfeat` v2: release_xfeat_dense_street_mixed.yaml with the
# photographs' labels as tight as the metric that scores them. A keypoint of a photograph pair
# whose true warp has no keypoint of the other image within 3 px is non-matchable (the base
# recipe leaves 3-5 px unlabelled), as glue-factory's homography stage labels them. XFeat's
# wrong matches on the test photographs are mostly 3-10 px near misses.
#   python train.py experiment=release_xfeat_dense_tight      (resume: ckpt_path=last)
defaults:
  - release_xfeat_dense_street_mixed

tags: [release, xfeat, lg, cross-once, dense-self, street, mixed, photos-2048, tight-labels]

data:
  secondary:
    match_px: 3.0
    unmatchable_px: 3.0

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/dense_tight
