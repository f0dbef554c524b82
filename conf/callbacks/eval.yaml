# Callbacks of eval.py: test metrics (metrics.json, test_pairs.csv), match pictures, progress.
matching_metrics:
  _target_: callbacks.matching_metrics.MatchingMetrics
  ransac_px: 1.0                # RANSAC threshold of the essential matrix, in pixels
  homography_ransac_px: 3.0     # RANSAC threshold of the homography (homography pairs), in pixels
  output_dir: ${paths.output_dir}  # where metrics.json and test_pairs.csv are written
  model_name: ${hydra:runtime.choices.model}
  data_name: ${hydra:runtime.choices.data}
match_visualizer:
  _target_: callbacks.match_visualizer.MatchVisualizer
  output_dir: ${paths.output_dir}/matches  # PNGs of the drawn pairs
  num_val_pairs: 0              # first validation pairs drawn every epoch
  num_test_pairs: 4             # first test pairs drawn
rich_progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
