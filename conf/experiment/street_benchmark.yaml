# @package _global_
# A serious comparison on rendered street sequences. SIFT descriptors are 128-d, so learned
# matchers need `model.matcher_conf.input_dim=128` (baselines such as mnn take no input_dim):
#   python train.py experiment=street_benchmark model.matcher_conf.input_dim=128
#   python train.py experiment=street_benchmark model=mnn
# Expected runtime on 2 CPU cores (extrapolated from the measured default, not timed end to
# end): data generation once ~15 min (24 sequences x 40 frames at 640x320, ~0.4 s rendering per
# stereo frame; ~2900 pairs at ~0.2 s each over 2 label workers; ~3 GB of labels in
# paths.cache_dir, reused by later runs), then ~40-60 min of DynamicGlue training (5 epochs of
# ~240 steps at 1024 keypoints); mnn only tests, a few minutes.
defaults:
  - override /data: street
  - override /features: sift

tags: [street, benchmark]

features:
  max_keypoints: 1024         # SIFT keypoints per image

data:
  num_train_sequences: 16     # ~1900 training pairs
  num_val_sequences: 3        # validation sequences (seeds disjoint from train and test)
  num_test_sequences: 5       # test sequences, moving flags from the renderer's truth
  num_frames: 40              # frames per sequence (4 s at 10 Hz)
  max_dt: 1.0                 # temporal pairs up to 1 s apart
  max_temporal_pairs: 90      # per sequence, evenly spread over the candidates
  stereo_fraction: 0.25       # a quarter of the pairs are stereo (dt = 0)
  label_workers: 2            # label in two processes

trainer:
  max_epochs: 5               # ~10 min per epoch on 2 CPU cores
