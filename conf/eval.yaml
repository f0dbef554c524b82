# Entry config of eval.py: `python eval.py model=<name> data=<name> [ckpt_path=...]`.
# Tests one matcher on the test split; a learned matcher needs weights (ckpt_path or ckpts).
defaults:
  - _self_
  - data: street          # dataset: conf/data/<name>.yaml (as conf/train.yaml)
  - model: mnn            # matcher: conf/model/<name>.yaml (its weights come from ckpt_path)
  - features: sift        # keypoints + descriptors of image datasets: conf/features/<name>.yaml
  - callbacks: eval       # metrics, match pictures, progress bar (no checkpoints)
  - logger: csv           # csv | tensorboard | wandb | many
  - trainer: default      # default | cpu | gpu | ddp
  - paths: default
  - hydra: default
  - experiment: null      # a preset overriding the above, e.g. experiment=compare_street
  - debug: null           # fast_dev_run

task_name: eval           # names the run folder under logs/
tags: [dev]               # free-form tags, passed to loggers that support them
seed: 42                  # seeds python, numpy and torch; null for none
# The weights of a learned matcher: a .ckpt file, a training run folder (its best checkpoint,
# else last.ckpt), or a training multirun folder (the job folder `<n>_<model>` of this model).
ckpt_path: ${oc.select:ckpts.${hydra:runtime.choices.model},null}
# model name -> checkpoint (or folder), used when ckpt_path is not given (`+ckpts.<name>=` for
# a model not listed here).
ckpts:
  lightglue: null
  lightglue_pretrained: null   # none needed: the authors' weights (a .ckpt here evaluates a fine-tuned one)
  lighterglue_pretrained: null
  lightglue_finetune: null
  superglue: null
  dynamicglue: null
  dynamicglue_cpu: null
  dynamicglue_disk: null        # none needed: the shipped release weights
  dynamicglue_no_edge_features: null
  dynamicglue_no_time: null
  dynamicglue_no_pair_norm: null
  dynamicglue_iterative: null
