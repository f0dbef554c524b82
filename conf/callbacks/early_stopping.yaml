# The default callbacks plus early stopping: `python train.py callbacks=early_stopping`.
defaults:
  - default

early_stopping:
  _target_: lightning.pytorch.callbacks.EarlyStopping
  monitor: val/auc@20           # stop when this stops improving (val/h_auc@5 on homography data; val/loss with mode=min without metrics)
  mode: max
  patience: 3                   # validation epochs without improvement before stopping
  min_delta: 0.0                # smallest change that counts as an improvement
