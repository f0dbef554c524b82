# @package _global_
# The paper's Table 1 on the street benchmark data: MNN, LightGlue and DynamicGlue at the
# published sizes (256-d, 9 layers) and the four DynamicGlue ablations, each trained and tested,
# one table row per model:
#   python train.py experiment=paper_table1 trainer=gpu data.batch_size=32
# writes comparison.md / .csv and plots into logs/train/multiruns/paper_table1_<date>_<time>/.
# Expected runtime: far too long for a CPU (an extrapolation in docs/zoo.md gives days); run it
# on a GPU, or use experiment=paper_table1_small for a quick look.
defaults:
  - street_benchmark              # 16/3/5 street sequences of 40 frames, 1024 SIFT keypoints
  - _self_

tags: [street, paper_table1]

hydra:
  mode: MULTIRUN
  sweep:
    dir: logs/${task_name}/multiruns/paper_table1_${now:%Y-%m-%d}_${now:%H-%M-%S}
  sweeper:
    params:
      model: mnn,lightglue,dynamicglue,dynamicglue_no_edge_features,dynamicglue_no_time,dynamicglue_no_pair_norm,dynamicglue_iterative

trainer:
  max_epochs: 20                  # training epochs per learned model
