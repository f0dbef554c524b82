# @package _global_
# MNN vs LightGlue vs DynamicGlue on the graded street VO sequences, with the checkpoints
# written by the training commands of docs/vo.md:
#   python vo.py -m experiment=vo_compare model=mnn,lightglue,dynamicglue_cpu
# Writes vo_comparison.md into the sweep folder (logs/vo/multiruns/<date>_<time>/).
defaults:
  - override /data: street
  - override /features: sift

tags: [vo, street]

ckpts:                          # model choice -> checkpoint (paths relative to the repository)
  lightglue: logs/train/vo_lightglue/checkpoints/last.ckpt
  dynamicglue_cpu: logs/train/vo_dynamicglue/checkpoints/last.ckpt
  dynamicglue: logs/train/vo_dynamicglue_full/checkpoints/last.ckpt
