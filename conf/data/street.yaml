# Rendered stereo street sequences (dg_plugin.sim) with pseudo-labels (dg_plugin.labels).
# The first run renders, extracts features and labels into paths.cache_dir: this default
# (23 sequences x 20 frames at 640x320, 1288 pairs: 1120 train / 56 val / 112 test) took 190 s
# on 2 idle CPU cores; later runs reuse the cache. The whole `make train` (data, 3 epochs of
# 140 steps, test) took 10 min there (README "Results").
# The default data of train.py / `make train`. Features follow the `features` group: SIFT (the
# default) gives 128-d descriptors; the models' input_dim reads `descriptor_dim` below.
# `python make_labels.py data=street` also writes a label-quality report (GT vs SGBM depth).
_target_: datamodules.street.StreetDataModule
cache_dir: ${paths.cache_dir}   # rendered sequences, features and labels are cached here
features: ${features}           # the extractor config (conf/features/<name>.yaml)
descriptor_dim: ${features.descriptor_dim}  # descriptor size; the models' input_dim follows it
num_train_sequences: 20         # training sequences (scene seeds seed + i)
num_val_sequences: 1            # validation sequences (seeds seed + 100000 + i)
num_test_sequences: 2           # test sequences (seeds seed + 200000 + i)
num_frames: 20                  # frames per sequence
image_size: [640, 320]          # (W, H) pixels; rendering costs ~0.4 s per stereo frame here
fps: 10.0                       # frame rate, Hz
seed: 0                         # base scene seed, also seeds the training shuffle
scene: {}                       # other StreetConfig fields, e.g. {num_moving_cars: 12}
stride: 2                       # s: frames between candidate second images of a temporal pair
min_covisible: 10               # c: co-visible points a temporal pair needs
max_dt: 0.6                     # largest t1 - t0 of a temporal pair, seconds (null: no bound)
max_temporal_pairs: null        # cap on temporal pairs per sequence (evenly spread), null = all
stereo_fraction: 0.25           # share of stereo pairs (dt = 0); 0 none, 1 stereo only
depth: sgbm                     # depth of the training labels: sgbm | gt (renderer truth)
match_px: 3.0                   # a projection this close to a keypoint makes a match, pixels
unmatchable_px: 50.0            # no keypoint this close to the projection: non-matchable, pixels
interpolation: nearest          # depth lookup at keypoints: nearest | bilinear
moving:                         # the Chamfer test of moving instances (dg_plugin.labels.MovingConfig)
  threshold: 0.3                # metres (paper: 5 for pairs seconds apart; sweep in docs/street.md)
  percentile: 75.0              # statistic of the nearest-neighbour distances; null = mean (paper)
  covisible: true               # only points the static hypothesis puts in view of the other frame
  max_depth: 20.0               # undecided beyond this median depth, metres; null = any range
  epipolar_px: null             # epipolar test of undecided instances (their own keypoints), px; null = off (release recipe: 5)
  mask_px: null                 # mask test of instances still undecided (their tracker masks), px; null = off (release recipe: 2)
train_moving: pipeline          # moving keypoints the training labels refuse: pipeline (the tests above) | gt (renderer truth)
label_workers: 0                # processes for labelling (0 = in the main process)
batch_size: 8                   # pairs per batch
num_workers: 0                  # DataLoader worker processes
pin_memory: false               # pin batches in memory (GPU training)
