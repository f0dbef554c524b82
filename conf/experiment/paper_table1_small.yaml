# @package _global_
# A quick look at the paper's Table 1 on the default street data: MNN, LightGlue, DynamicGlue and
# the four DynamicGlue ablations, small models (64-d, 3 layers) and 3 short epochs each:
#   python train.py experiment=paper_table1_small
# trains every learned model, tests each, and writes comparison.md / .csv and plots into
# logs/train/multiruns/paper_table1_small_<date>_<time>/. Expected runtime: docs/zoo.md.
defaults:
  - zoo_street_small              # data, small per-model sizes (model_overrides), epochs
  - _self_

tags: [street, paper_table1, small]

hydra:
  sweep:
    dir: logs/${task_name}/multiruns/paper_table1_small_${now:%Y-%m-%d}_${now:%H-%M-%S}
  sweeper:
    params:
      model: mnn,lightglue,dynamicglue,dynamicglue_no_edge_features,dynamicglue_no_time,dynamicglue_no_pair_norm,dynamicglue_iterative
