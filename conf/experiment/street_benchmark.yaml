# @package _global_
# A serious comparison on rendered street sequences (models' input_dim follows the features):
#   python train.py experiment=street_benchmark
#   python train.py experiment=street_benchmark model=mnn
# Expected runtime on 2 CPU cores: an estimate from parts measured on the default data, not
# timed end to end (docs/street.md): data generation once ~1 h (960 stereo frames, ~2900
# pairs at 1024 keypoints; ~3 GB of labels in paths.cache_dir, reused by later runs), then
# ~40-60 min per DynamicGlue epoch (~240 steps), ~4-5 h for 5 epochs; mnn only tests (minutes).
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
  max_epochs: 5               # ~40-60 min per epoch on 2 CPU cores (estimate)
