# @package _global_
# A variant of release_xfeat_dense_street_mixed.yaml (dense self attention, the cross graph
# built once, early exit and pruning at 0.95): the photograph batches also learn the soft
# assignment of the authors' LighterGlue (the model it starts from), the street batches only
# their labels (`model.distill_moving_batches: false`), and the moving keypoints weigh 3x
# instead of 10x in the unmatchable NLL terms. Its aim: LighterGlue's precision on the
# photographs and more confident static street matches, with the moving-object gates kept.
#   python train.py experiment=release_xfeat_dense_photo_distill      (resume: ckpt_path=last)
defaults:
  - release_xfeat_dense_street_mixed

tags: [release, xfeat, lg, cross-once, dense-self, street, mixed, photos-2048, photo-distill]

model:
  teacher: lighterglue-xfeat       # the authors' LighterGlue, as shipped in the zoo
  distill_moving_batches: false    # the street batches learn from their labels alone
  distill_weight: 1.0
  label_weight: 1.0
  matcher_conf:
    moving_loss_weight: 3.0

hydra:
  run:
    dir: ${paths.log_dir}/release/xfeat/dense_photo_distill
