# 4Seasons (TUM) stereo recordings read as published, labelled with the paper's pipeline
# (c = 10, s = 37). Layout and optional inputs (OKVIS2, dense depth, masks): docs/datasets.md.
#   python train.py model=dynamicglue data=tum4seasons data.root=/data/4seasons
# Without masks/ folders nothing is excluded as moving: a loud warning, and pairs.json records
# masks: false.
_target_: datamodules.tum4seasons.TUM4SeasonsDataModule
root: null                      # folder with recording_<date>/ folders and calibration/
cache_dir: ${paths.cache_dir}   # labels land in <cache_dir>/tum4seasons/
features: ${features}           # the extractor config (conf/features/<name>.yaml)
descriptor_dim: ${features.descriptor_dim}  # descriptor size; the models' input_dim follows it
train_sequences: null           # recording dates (or fnmatch patterns); null = all not val/test
# The paper's six val/test recordings: the first three validate, the last three test.
val_sequences: [2021-05-10_19-15-19, 2021-01-07_13-12-23, 2020-04-07_11-33-45]
test_sequences: [2020-06-12_10-10-57, 2021-05-10_18-32-32, 2021-01-07_10-49-45]
poses: vio                      # vio (result.txt) | gnss (GNSSPoses.txt) | okvis2 (okvis2/)
pose_tolerance: 0.002           # largest |t_image - t_pose| of a matched pose, seconds
pair_selection: depth           # depth (co-visible keypoints) | landmarks (okvis2/final_map.g2o)
depth: sgbm                     # sgbm | file (depth/<frame_id>.png|npy) | keyframes (KeyFrameData)
depth_scale: 1000.0             # 16-bit depth PNG units per metre
max_frames: null                # keep the first N frames of each recording (null = all)
frame_step: 1                   # keep every n-th frame (30 Hz recordings)
stride: 37                      # s: frames between candidate second images of a temporal pair
min_covisible: 10               # c: co-visible points a temporal pair needs
max_dt: null                    # largest t1 - t0 of a temporal pair, seconds (null: no bound)
max_temporal_pairs: null        # cap on temporal pairs per recording (evenly spread), null = all
stereo_fraction: 0.25           # share of stereo pairs (dt = 0); 0 none, 1 stereo only
match_px: 3.0                   # a projection this close to a keypoint makes a match, pixels
unmatchable_px: 50.0            # no keypoint this close to the projection: non-matchable, pixels
interpolation: nearest          # depth lookup at keypoints: nearest | bilinear
label_workers: 0                # processes for labelling (0 = in the main process)
batch_size: 8                   # pairs per batch
num_workers: 0                  # DataLoader worker processes
pin_memory: false               # pin batches in memory (GPU training)
seed: 0                         # seeds the training shuffle
