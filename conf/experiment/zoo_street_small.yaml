# @package _global_
# Train small LightGlue and DynamicGlue on the default street data, test them, and write the
# comparison table (one command; it is a multirun by itself):
#   python train.py experiment=zoo_street_small
# which is `python train.py -m model=lightglue,dynamicglue data=street` with small models and
# short training. Then compare against MNN with the checkpoints it leaves in
# logs/train/multiruns/zoo_street_small/<n>_<model>/checkpoints/:
#   python eval.py experiment=compare_street
# The sweep folder is fixed so that compare_street finds the checkpoints; delete it before
# retraining with other models (old job folders would join the table).
# Measured runtime: see docs/zoo.md.
defaults:
  - override /data: street
  - override /features: sift

tags: [street, zoo, small]

hydra:
  mode: MULTIRUN
  sweep:
    dir: logs/${task_name}/multiruns/zoo_street_small  # relative: see conf/hydra/default.yaml
  sweeper:
    params:
      model: lightglue,dynamicglue   # the swept matchers

data:
  num_train_sequences: 5           # the size the measured tables in docs/zoo.md used

trainer:
  max_epochs: 3                      # 3 x 35 steps of 8 pairs

# Per-model settings (train.apply_model_overrides): small widths. input_dim follows
# data.descriptor_dim (128 for SIFT).
model_overrides:
  lightglue:
    matcher_conf: {descriptor_dim: 64, n_layers: 3, num_heads: 2}
    optimizer: {lr: 1.0e-3}
  dynamicglue:
    matcher_conf: {descriptor_dim: 64, n_layers: 3, num_heads: 2}
    optimizer: {lr: 1.0e-3}
  superglue:
    matcher_conf: {descriptor_dim: 64, num_heads: 2,
                   gnn_layers: [self, cross, self, cross, self, cross],
                   keypoint_encoder: [32, 64], sinkhorn_iterations: 50}
    optimizer: {lr: 1.0e-3}
