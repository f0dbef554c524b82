model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch_{epoch:03d}"
  monitor: val/loss             # metric that selects the best checkpoint
  mode: min
  save_last: true               # also keep last.ckpt (for resuming)
  save_top_k: 1
  auto_insert_metric_name: false
matching_metrics:
  _target_: callbacks.matching_metrics.MatchingMetrics
  ransac_px: 1.0                # RANSAC threshold of the essential matrix, in pixels
  output_dir: ${paths.output_dir}  # where metrics.json is written after test
  model_name: ${hydra:runtime.choices.model}
  data_name: ${hydra:runtime.choices.data}
preemption:
  _target_: callbacks.preemption.PreemptionCheckpoint
  dirpath: ${paths.output_dir}/checkpoints  # on SIGTERM, a checkpoint is saved here as last.ckpt
