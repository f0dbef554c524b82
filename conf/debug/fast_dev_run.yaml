# @package _global_
# One train, val and test batch, no checkpoints or loggers: checks that the loop runs.
trainer:
  fast_dev_run: true
logger: null
