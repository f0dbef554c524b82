# @package _global_
# Evaluate MNN and the checkpoints of experiment=zoo_street_small on the street test split and
# write comparison.md / comparison.csv / plots in the sweep folder (a multirun by itself):
#   python eval.py experiment=compare_street
# Other checkpoints: `ckpts.lightglue=<.ckpt or run folder>` (or `ckpt_path=<train multirun>`).
defaults:
  - override /data: street
  - override /features: sift

tags: [street, compare]

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model: mnn,lightglue,dynamicglue   # one table row each

# model name -> weights: a .ckpt, a training run folder, or a training multirun folder (whose
# <n>_<model> job folder is used).
ckpts:
  lightglue: ${paths.log_dir}/train/multiruns/zoo_street_small
  dynamicglue: ${paths.log_dir}/train/multiruns/zoo_street_small
