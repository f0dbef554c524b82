# @package _global_
# Train on one batch over and over: the loss must fall towards zero.
trainer:
  overfit_batches: 1
  max_epochs: 100
  check_val_every_n_epoch: 10
test: false
