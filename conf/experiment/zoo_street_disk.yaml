# @package _global_
# The learned matchers of the README's DISK table, trained on street data with DISK features
# (one command; a multirun by itself):
#   python train.py experiment=zoo_street_disk
# = `python train.py -m model=lightglue_finetune,lightglue,dynamicglue_cpu data=street
#   features=disk`: the authors' LightGlue fine-tuned, and LightGlue and DynamicGlue from scratch
# at the CPU size of model=dynamicglue_cpu (128-d, 5 layers), all for the same steps. Then
#   python eval.py experiment=compare_street_disk
# adds MNN and the pretrained LightGlue as shipped and writes comparison.md. The sweep folder is
# fixed so that compare_street_disk finds the checkpoints. Measured runtime: README "The zoo".
defaults:
  - override /data: street
  - override /features: disk

tags: [street, zoo, disk]

hydra:
  mode: MULTIRUN
  sweep:
    dir: logs/${task_name}/multiruns/zoo_street_disk  # relative: see conf/hydra/default.yaml
  sweeper:
    params:
      model: lightglue_finetune,lightglue,dynamicglue_cpu   # the swept matchers

data:
  num_train_sequences: 5           # DISK costs ~2 s per 640x320 frame on 2 CPU cores: 8 sequences in all

trainer:
  max_epochs: 4                    # 4 x 35 steps of 8 pairs, the same for every model

# Per-model settings (train.apply_model_overrides, exact name first, else the longest prefix):
# LightGlue from scratch at DynamicGlue's CPU size and learning rate; the fine-tuned one keeps
# the authors' architecture (the empty entry stops the `lightglue` prefix from applying).
model_overrides:
  lightglue_finetune: {}
  lightglue:
    matcher_conf: {descriptor_dim: 128, n_layers: 5, num_heads: 4}
    optimizer: {lr: 1.0e-3}
