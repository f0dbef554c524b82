# @package _global_
# MNN vs LightGlue vs DynamicGlue on the graded street VO sequences, with the checkpoints of the
# zoo's training sweep (`python train.py experiment=zoo_street_small`, which writes
# logs/train/multiruns/zoo_street_small/<n>_<model>/checkpoints/last.ckpt):
#   python vo.py -m experiment=vo_compare model=mnn,lightglue,dynamicglue
# Writes vo_comparison.md into the sweep folder (logs/vo/multiruns/<date>_<time>/).
# Other checkpoints: ckpts.<model choice>=<file.ckpt> (wins over ckpt_sweep), see docs/vo.md.
defaults:
  - override /data: street
  - override /features: sift

tags: [vo, street]

ckpt_sweep: logs/train/multiruns/zoo_street_small  # jobs *_<model>/checkpoints/last.ckpt
