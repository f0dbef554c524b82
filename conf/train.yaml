# Entry config of train.py: `python train.py model=<name> data=<name> [key=value ...]`.
defaults:
  - _self_
  - data: street          # dataset: conf/data/<name>.yaml (street renders + labels; points is in-memory)
  - model: dynamicglue_cpu  # matcher: conf/model/<name>.yaml (dynamicglue = paper size)
  - features: sift        # keypoints + descriptors of image datasets: conf/features/<name>.yaml
  - callbacks: default
  - logger: csv           # csv | tensorboard | wandb | many
  - trainer: default      # default | cpu | gpu | ddp
  - paths: default
  - hydra: default
  - experiment: null      # a preset overriding the above, e.g. experiment=release_disk_street
  - debug: null           # fast_dev_run | overfit

task_name: train          # names the run folder under logs/
tags: [dev]               # free-form tags, passed to loggers that support them
seed: 42                  # seeds python, numpy and torch (workers too); null for none
train: true               # fit the model (skipped for matchers with nothing to train)
test: true                # test after fitting, with the best checkpoint
ckpt_path: null           # a checkpoint to resume from, or `last` for the newest last.ckpt
init_from: null           # start from these matcher weights (checkpoint / exported folder / zoo name), new optimizer; ignored when ckpt_path resumes
optimized_metric: test/auc@10  # the value main() returns to sweepers (Optuna etc.)
