# @package _global_
# A serious comparison on rendered street sequences. SIFT descriptors are 128-d, so learned
# matchers need `model.matcher_conf.input_dim=128` (baselines such as mnn take no input_dim):
#   python train.py experiment=street_benchmark model=dynamicglue model.matcher_conf.input_dim=128
#   python train.py experiment=street_benchmark model=mnn
# Expected runtime on 2 CPU cores:
# data generation once, ~15 min (34 sequences x 40 frames at 640x320: ~9 min rendering at
# ~0.4 s per stereo frame, the rest SIFT, SGBM and labels; cached in paths.cache_dir for
# later runs), then ~30-40 min of DynamicGlue training (10 epochs); MNN tests in ~1 min.
defaults:
  - override /data: street
  - override /features: sift

tags: [street, benchmark]

data:
  num_train_sequences: 24     # ~2900 training pairs
  num_val_sequences: 4        # validation sequences (seeds disjoint from train and test)
  num_test_sequences: 6       # test sequences, moving flags from the renderer's truth
  num_frames: 40              # frames per sequence (4 s at 10 Hz)
  max_dt: 1.5                 # temporal pairs up to 1.5 s apart
  stereo_fraction: 0.25       # a quarter of the pairs are stereo (dt = 0)
  label_workers: 2            # label in two processes

trainer:
  max_epochs: 10              # ~3 min per epoch on 2 CPU cores
