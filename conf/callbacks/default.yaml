# Callbacks of train.py: checkpoints, metrics, match pictures, pre-emption, progress bar.
model_checkpoint:
  _target_: callbacks.checkpoint.MatchingCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch_{epoch:03d}"
  monitor: val/auc@20           # metric that selects the best checkpoint (logged by matching_metrics)
  mode: max
  homography_monitor: val/h_auc@5  # monitored instead when validation logs it and no pose AUC (data=homography)
  homography_mode: max
  fallback_monitor: val/loss    # monitored when validation logs neither (e.g. no matching_metrics callback)
  fallback_mode: min
  save_last: true               # also keep last.ckpt (for resuming)
  save_top_k: 1
  auto_insert_metric_name: false
matching_metrics:
  _target_: callbacks.matching_metrics.MatchingMetrics
  ransac_px: 1.0                # RANSAC threshold of the essential matrix, in pixels
  homography_ransac_px: 3.0     # RANSAC threshold of the homography (homography pairs), in pixels
  output_dir: ${paths.output_dir}  # where metrics.json and test_pairs.csv are written after test
  model_name: ${hydra:runtime.choices.model}
  data_name: ${hydra:runtime.choices.data}
match_visualizer:
  _target_: callbacks.match_visualizer.MatchVisualizer
  output_dir: ${paths.output_dir}/matches  # PNGs: val/epoch_<e>_pair_<i>.png, test/pair_<i>.png
  num_val_pairs: 2              # first validation pairs drawn every epoch (0: none)
  num_test_pairs: 4             # first test pairs drawn (0: none)
preemption:
  _target_: callbacks.preemption.PreemptionCheckpoint
  dirpath: ${paths.output_dir}/checkpoints  # on SIGTERM, a checkpoint is saved here as last.ckpt
rich_progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
