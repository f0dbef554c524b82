# Rendered stereo street sequences (dg_plugin.sim) with pseudo-labels (dg_plugin.labels).
# The first run renders, extracts features and labels into paths.cache_dir (about 4 min on
# 2 CPU cores for this default: 9 sequences x 20 frames at 640x320); later runs reuse the cache.
# Features follow the `features` group: SIFT (the default) gives 128-d descriptors, so
# DynamicGlue needs `model.matcher_conf.input_dim=128` (a projection to descriptor_dim).
_target_: datamodules.street.StreetDataModule
cache_dir: ${paths.cache_dir}   # rendered sequences, features and labels are cached here
features: ${features}           # the extractor config (conf/features/<name>.yaml)
num_train_sequences: 6          # training sequences (scene seeds seed + i)
num_val_sequences: 1            # validation sequences (seeds seed + 100000 + i)
num_test_sequences: 2           # test sequences (seeds seed + 200000 + i)
num_frames: 20                  # frames per sequence
image_size: [640, 320]          # (W, H) pixels; rendering costs ~0.4 s per stereo frame here
fps: 10.0                       # frame rate, Hz
seed: 0                         # base scene seed, also seeds the training shuffle
scene: {}                       # other StreetConfig fields, e.g. {num_moving_cars: 12}
stride: 2                       # s: frames between candidate second images of a temporal pair
min_covisible: 10               # c: co-visible points a temporal pair needs
max_dt: 1.0                     # largest t1 - t0 of a temporal pair, seconds (null: no bound)
max_temporal_pairs: null        # cap on temporal pairs per sequence (evenly spread), null = all
stereo_fraction: 0.25           # share of stereo pairs (dt = 0); 0 none, 1 stereo only
depth: sgbm                     # depth of the training labels: sgbm | gt (renderer truth)
match_px: 3.0                   # a projection this close to a keypoint makes a match, pixels
unmatchable_px: 50.0            # no keypoint this close to the projection: non-matchable, pixels
interpolation: nearest          # depth lookup at keypoints: nearest | bilinear
label_workers: 0                # processes for labelling (0 = in the main process)
batch_size: 8                   # pairs per batch
num_workers: 0                  # DataLoader worker processes
pin_memory: false               # pin batches in memory (GPU training)
