# Waymo Open Perception (evaluation data of the paper): segments converted with
# `dg-waymo-convert <segments>.tfrecord --out <root>/validation` (needs
# waymo-open-dataset, not a dependency). Front camera, LiDAR depth, moving flags from 3D boxes.
#   python train.py data=waymo data.root=/data/waymo_dg train=false ckpt_path=<ckpt>
_target_: datamodules.waymo.WaymoDataModule
root: null                      # folder of converted segments (e.g. training/, validation/)
cache_dir: ${paths.cache_dir}   # labels land in <cache_dir>/waymo/
features: ${features}           # the extractor config (conf/features/<name>.yaml)
descriptor_dim: ${features.descriptor_dim}  # descriptor size; the models' input_dim follows it
train_sequences: null           # segment paths (or fnmatch patterns); null = all not val/test
val_sequences: [validation/*]   # validation segments
test_sequences: [validation/*]  # test segments (the paper evaluates on Waymo)
max_frames: null                # keep the first N frames of each segment (null = all)
frame_step: 1                   # keep every n-th frame (10 Hz segments)
stride: 5                       # s: frames between candidate second images of a temporal pair
min_covisible: 10               # c: co-visible points a temporal pair needs
max_dt: null                    # largest t1 - t0 of a temporal pair, seconds (null: no bound)
max_temporal_pairs: null        # cap on temporal pairs per segment (evenly spread), null = all
match_px: 3.0                   # a projection this close to a keypoint makes a match, pixels
unmatchable_px: 50.0            # no keypoint this close to the projection: non-matchable, pixels
interpolation: nearest          # depth lookup at keypoints: nearest | bilinear
label_workers: 0                # processes for labelling (0 = in the main process)
batch_size: 8                   # pairs per batch
num_workers: 0                  # DataLoader worker processes
pin_memory: false               # pin batches in memory (GPU training)
seed: 0                         # seeds the training shuffle
